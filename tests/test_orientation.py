"""Patient orientation end to end: the named views follow the radiological convention, and the
image depends on the anatomy in patient space (LPS mm), not on how the scan stored its voxels
(axis order, flips, anisotropic spacing).

The volume holds three bright balls with distinct values at known patient positions: R on the
patient's right (LPS x < 0), S superior (z > 0) and A anterior (y < 0). gvx-snap renders MIP
with a window that maps each value to its own grey level, so each ball can be found in the
image by its grey level."""

import json

import numpy as np
import pytest
from PIL import Image

from conftest import psnr, run, tool

DIMS = (40, 36, 44)            # x, y, z of the reference layout
SPACING = (0.8, 1.0, 1.25)     # mm, anisotropic
ORIGIN = (-15.6, -17.5, 20.0)  # LPS mm of voxel (0, 0, 0)
# name: (value, position relative to the centre as fractions of the extent along x, y, z)
BALLS = {"R": (3000, (-0.3, 0.0, -0.2)), "S": (2000, (0.25, 0.15, 0.35)),
         "A": (1000, (0.25, -0.35, 0.0))}
RADIUS_MM = 5.0
WINDOW = ["--window", "4000", "--level", "976"]  # stored 0..4000 (HU = stored - 1024) -> grey


def extent():
    return np.array([(d - 1) * s for d, s in zip(DIMS, SPACING)])


def centre():
    return np.array(ORIGIN) + extent() / 2


def reference_layout():
    """The volume [z, y, x] in the reference layout (identity direction)."""
    idx = np.meshgrid(*(np.arange(d) for d in DIMS[::-1]), indexing="ij")  # z, y, x
    p = [ORIGIN[a] + SPACING[a] * idx[2 - a] for a in range(3)]  # x, y, z in mm
    vol = np.full(idx[0].shape, 40.0)
    for value, frac in BALLS.values():
        c = centre() + np.array(frac) * extent()
        inside = sum((p[a] - c[a]) ** 2 for a in range(3)) <= RADIUS_MM ** 2
        vol[inside] = value
    return vol.astype(np.uint16)


def layouts():
    """The same anatomy stored three ways: (array [slowest .. fastest], dims, spacing, origin,
    direction row-major with columns = voxel axes in LPS)."""
    a = reference_layout()
    nx, ny, nz = DIMS
    sx, sy, sz = SPACING
    ident = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    out = {"reference": (a, DIMS, SPACING, ORIGIN, ident)}
    # Voxel x and z run the other way (right-to-left, superior-to-inferior).
    flipped_origin = (ORIGIN[0] + sx * (nx - 1), ORIGIN[1], ORIGIN[2] + sz * (nz - 1))
    out["flipped"] = (a[::-1, :, ::-1], DIMS, SPACING, flipped_origin, [-1, 0, 0, 0, 1, 0, 0, 0, -1])
    # Voxel axes 0, 1, 2 along LPS y, z, x (the array is [x, z, y]).
    out["permuted"] = (a.transpose(2, 0, 1), (ny, nz, nx), (sy, sz, sx), ORIGIN,
                       [0, 0, 1, 1, 0, 0, 0, 1, 0])
    return out


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    work = tmp_path_factory.mktemp("orient")
    paths = {}
    for name, (arr, dims, spacing, origin, direction) in layouts().items():
        assert arr.shape == tuple(dims[::-1])
        raw = work / f"{name}.raw"
        np.ascontiguousarray(arr).astype("<u2").tofile(raw)
        (work / f"{name}.raw.json").write_text(json.dumps({
            "dims": list(dims), "dtype": "uint16", "spacing": list(spacing), "origin": list(origin),
            "direction": direction, "modality": "CT", "rescale": {"slope": 1, "intercept": -1024}}))
        paths[name] = work / f"{name}.gvx"
        run([tool("gvx-prefilter"), raw, "-o", paths[name], "--brick", 16, "--quiet"])
    return paths


def snap(store, out, *args, size="120x100"):
    run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", size, "--quality", "4",
         *args])
    return np.asarray(Image.open(out).convert("RGB")).astype(np.float64)


def ball_centroids(img):
    """Image (x, y) centroid of each ball, found by the grey level its value maps to."""
    grey = img[..., 0]
    out = {}
    for name, (value, _) in BALLS.items():
        want = 255 * value / 4000
        ys, xs = np.nonzero(np.abs(grey - want) <= 3)
        assert len(xs) >= 4, f"ball {name} not found"
        out[name] = (xs.mean() / img.shape[1], ys.mean() / img.shape[0])  # 0..1, y down
    return out


# view: ball -> (expected side along x: "left"/"right" of the image or None, along y: "top"/
# "bottom" or None). The anterior view is the radiological convention (the patient's
# right on the image's left, superior at the top); the inferior view is the axial display
# (seen from the feet: right on the left, anterior at the top).
CONVENTIONS = {
    "anterior": {"R": ("left", "bottom"), "S": (None, "top"), "A": ("right", None)},
    "posterior": {"R": ("right", "bottom"), "S": (None, "top"), "A": ("left", None)},
    "inferior": {"R": ("left", None), "A": (None, "top"), "S": ("right", None)},
    "superior": {"R": ("right", None), "A": (None, "top"), "S": ("left", None)},
    "left": {"A": ("left", None), "S": (None, "top"), "R": (None, "bottom")},
    "right": {"A": ("right", None), "S": (None, "top"), "R": (None, "bottom")},
}


@pytest.mark.parametrize("view", sorted(CONVENTIONS))
def test_named_views_follow_the_radiological_convention(stores, tmp_path, view):
    img = snap(stores["reference"], tmp_path / "v.png", "--view", view, "--mode", "mip", *WINDOW)
    where = ball_centroids(img)
    for ball, (side_x, side_y) in CONVENTIONS[view].items():
        x, y = where[ball]
        if side_x:
            assert (x < 0.48) if side_x == "left" else (x > 0.52), (view, ball, x)
        if side_y:
            assert (y < 0.48) if side_y == "top" else (y > 0.52), (view, ball, y)


@pytest.mark.parametrize("opts", [
    ["--view", "anterior", "--mode", "mip", *WINDOW],
    ["--view", "left", "--mode", "minip", "--window", "4000", "--level", "976"],
    ["--camera", "OBLIQUE", "--mode", "dvr", "--preset", "ct-bone"],
    ["--camera", "OBLIQUE", "--ortho", "--mode", "iso", "--iso", "500"],
    ["--camera", "OBLIQUE", "--mode", "mip", *WINDOW, "--clip-box", "BOX", "--clip-plane", "PLANE"],
    ["--camera", "OBLIQUE", "--mode", "dvr", "--preset", "ct-bone", "--near", "85", "--far", "100"],
], ids=["mip-anterior", "minip-left", "dvr-oblique", "iso-oblique-ortho", "mip-clipped",
        "dvr-near-far"])
def test_storage_layout_does_not_change_the_image(stores, tmp_path, opts):
    """Flipped and permuted voxel axes with the matching direction matrices render the same
    image as the reference layout: the render works in patient space, clipping (patient mm)
    included."""
    c = centre()
    eye = c + 90 * np.array([0.5, -0.7, 0.45]) / np.linalg.norm([0.5, -0.7, 0.45])
    cam = ",".join(f"{v:.6f}" for v in [*eye, *c, 0, 0, 1])
    n = np.array([0.3, -0.2, 1.0])
    box = [*(c - [12, 9, 20]), *(c + [8, 14, 11])]
    values = {"OBLIQUE": cam, "BOX": ",".join(f"{v:.6f}" for v in box),
              "PLANE": ",".join(f"{v:.6f}" for v in [*n, n @ c - 6])}
    opts = [values.get(o, o) for o in opts]
    ref = snap(stores["reference"], tmp_path / "ref.png", *opts)
    assert ref.max() > 0 and ref.std() > 1
    for name in ("flipped", "permuted"):
        got = snap(stores[name], tmp_path / f"{name}.png", *opts)
        assert psnr(got, ref) >= 40.0, (name, psnr(got, ref))


def camera_rays(eye, center, up, fov_deg, width, height):
    """Unit ray directions through the pixel centres, as the marcher's GenerateRay makes them
    (perspective): [h, w, 3]."""
    f = np.asarray(center, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    t = np.tan(np.radians(fov_deg) / 2)
    px = 2 * (np.arange(width) + 0.5) / width - 1
    py = 1 - 2 * (np.arange(height) + 0.5) / height
    d = (f[None, None, :] + r[None, None, :] * (px[None, :, None] * t * width / height)
         + u[None, None, :] * (py[:, None, None] * t))
    return d / np.linalg.norm(d, axis=2, keepdims=True)


@pytest.mark.parametrize("layout", ["reference", "permuted"])
@pytest.mark.parametrize("mode", ["iso", "dvr"])
def test_depth_is_the_distance_to_the_surface_in_mm(stores, tmp_path, layout, mode):
    """The depth output (mm from the eye) of an oblique perspective view against the analytic
    distance to ball R's sphere along each pixel's ray, on the anisotropic grid: within one
    voxel's largest side for the interpolated iso surface, and within two for DVR's first
    sample at opacity 0.5 (the ball's edge is one voxel of trilinear blur)."""
    w, h = 96, 80
    c = centre()
    ball = c + np.array(BALLS["R"][1]) * extent()
    eye = ball + 60 * np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    cam = ",".join(f"{v:.6f}" for v in [*eye, *ball, 0, 0, 1])
    depth_file = tmp_path / "depth.raw"
    extra = ["--iso", "500"] if mode == "iso" else ["--preset", "ct-bone"]
    snap(stores[layout], tmp_path / "d.png", "--camera", cam, "--mode", mode, *extra,
         "--depth", depth_file, size=f"{w}x{h}")
    depth = np.fromfile(depth_file, "<f4").reshape(h, w)
    d = camera_rays(eye, ball, [0, 0, 1], 30.0, w, h)
    # Ray-sphere: |eye + t d - ball| = r, the nearer root.
    oc = eye - ball
    b = d @ oc
    disc = b ** 2 - (oc @ oc - RADIUS_MM ** 2)
    core = disc > (0.6 * RADIUS_MM) ** 2  # rays through the ball's middle, not grazing it
    assert core.sum() > 50
    t_surface = -b[core] - np.sqrt(disc[core])
    got = depth[core]
    assert np.isfinite(got).all()
    err = np.abs(got - t_surface)
    tol = (1.0 if mode == "iso" else 2.0) * max(SPACING)
    assert err.max() <= tol, (mode, err.max(), tol)
    assert np.median(err) <= 0.5 * max(SPACING), (mode, np.median(err))
    # Rays that pass every ball by more than a voxel see nothing: +inf.
    miss = np.ones((h, w), bool)
    for _, frac in BALLS.values():
        ob = eye - (c + np.array(frac) * extent())
        bb = d @ ob
        miss &= (bb ** 2 - (ob @ ob - (RADIUS_MM + 2 * max(SPACING)) ** 2) < 0) | (bb > 0)
    assert miss.sum() > 100
    assert np.isinf(depth[miss]).all()
