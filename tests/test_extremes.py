"""MIP and MinIP at coarse levels through the real processes (gvx-prefilter, gvx-brickstore,
gvx-render --device cpu): a one-voxel-thin bright vessel in a dark 64^3 volume (and a dark line
in a bright one) rendered so small that the level of detail is level 2 keeps its true value
within 1/255 of the window when the store has the max/min pyramids, and falls far below it
from a ``--no-extremes`` store (which proves the test can tell them apart). One session that
goes DVR -> MIP -> DVR -> MinIP -> slab MIP renders each view as ``gvx-snap`` (the core without
any service, a fresh renderer) does. Every process is killed at the end of its test."""

import json
import shutil

import numpy as np
import pytest
from PIL import Image

from conftest import Proc, phantom_store, run, tool
from gvx_client import render

DIMS = 64
WINDOW = 5000.0  # window width (level 2500): 1/255 of it is ~19.6 stored units
VESSEL_YZ = (29, 37)  # the line runs along x at y = 29, z = 37


def line_volume(background, line):
    v = np.full((DIMS, DIMS, DIMS), background, dtype=np.uint16)  # [z, y, x]
    v[VESSEL_YZ[1], VESSEL_YZ[0], :] = line
    return v


def write_store(work, root, name, vol, *extra):
    raw = work / f"{name}.raw"
    vol.astype("<u2").tofile(raw)
    (work / f"{name}.raw.json").write_text(json.dumps(
        {"dims": [DIMS] * 3, "dtype": "uint16", "spacing": [1, 1, 1], "origin": [0, 0, 0]}))
    out = root / f"{name}.gvx"
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", 8, "--quiet", *extra])
    return out


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    work = tmp_path_factory.mktemp("extremes")
    root = work / "root"
    root.mkdir()
    bright, dark = line_volume(1000, 4000), line_volume(3000, 200)
    write_store(work, root, "vessel", bright)
    write_store(work, root, "vessel_mean", bright, "--no-extremes")
    write_store(work, root, "dark", dark)
    write_store(work, root, "dark_mean", dark, "--no-extremes")
    # A phantom for the session test (brick 16: three levels).
    phantom_store(work, "ph", (48, 40, 56), out=root / "ph.gvx")
    return root


@pytest.fixture
def node(stores, tmp_path):
    bs = Proc([tool("gvx-brickstore"), "--root", stores, "--listen", "127.0.0.1:0"],
              tmp_path / "bs.log")
    rn = None
    try:
        rn = Proc([tool("gvx-render"), "--brickstore", bs.addr, "--device", "cpu",
                   "--listen", "127.0.0.1:0"], tmp_path / "rn.log")
        rc = render.connect(rn.addr, timeout=60)
        yield rc
        rc.close()
    finally:
        if rn:
            rn.stop()
        bs.stop()


def coarse_view(mode):
    """Orthographic along +z, 16 x 16 pixels over the 64 mm volume: 4 mm per pixel, so the LOD
    is level 2 (of 0..3); pixel centres sit on level-2 voxel centres."""
    c = (DIMS - 1) / 2
    return render.make_view(size=(16, 16), camera=[c, c, c - 100, c, c, c, 0, 1, 0],
                            ortho_height=DIMS, mode=mode, quality=1.0, window=WINDOW,
                            level=WINDOW / 2)


@pytest.mark.parametrize("mode,vid,truth,mean_bound", [
    ("mip", "vessel", 4000, lambda v: v < 1400),     # mean at level 2: 1000 + 3000 / 16
    ("minip", "dark", 200, lambda v: v > 2600),      # 3000 - 2800 / 16
])
def test_thin_line_keeps_its_value_at_level_2(node, mode, vid, truth, mean_bound):
    rc = node
    pick = np.nanmax if mode == "mip" else np.nanmin
    values, _ = rc.render_image(vid, coarse_view(mode), pixel_format="float32")
    assert values.shape == (16, 16)
    got = pick(values)
    assert abs(got - truth) <= WINDOW / 255, got
    # The windowed grey pixel: the true value's grey within one level.
    gray, _ = rc.render_image(vid, coarse_view(mode), pixel_format="gray8")
    g = gray[..., 0] if gray.ndim == 3 else gray
    g = int(g.max()) if mode == "mip" else int(g.min())
    assert abs(g - truth / WINDOW * 255) <= 1.0, g
    # It is the line's row that has it: row j covers voxels y = 60 - 4j .. 63 - 4j (up = +y).
    row = (DIMS - 1 - VESSEL_YZ[0]) // 4
    assert abs(pick(values[row]) - truth) <= WINDOW / 255
    others = np.delete(values, row, axis=0)
    assert abs(pick(others) - truth) > WINDOW / 10  # the background elsewhere
    # The same store without extremes: the line is averaged away at level 2.
    mean, _ = rc.render_image(vid + "_mean", coarse_view(mode), pixel_format="float32")
    assert mean_bound(pick(mean)), pick(mean)


def snap(stores, vid, out, args):
    run([tool("gvx-snap"), stores / f"{vid}.gvx", "-o", out, "--device", "cpu", *args])
    return np.asarray(Image.open(out).convert("RGB")).astype(np.float64)


def test_one_session_through_dvr_mip_dvr_minip_slab(node, stores, tmp_path):
    """The node's renderer switches pyramids as the session's mode changes; each converged
    frame equals gvx-snap's fresh render of the same view to within 1/255 RMS."""
    rc = node
    steps = [("dvr", [], {}), ("mip", ["--mode", "mip"], {"mode": "mip"}),
             ("dvr", [], {}), ("minip", ["--mode", "minip"], {"mode": "minip"}),
             ("slab", ["--mode", "slice", "--slab", "40", "--slab-mode", "mip"],
              {"mode": "slice", "slab": 40.0, "slab_mode": "mip"}),
             ("dvr", [], {}), ("mip", ["--mode", "mip"], {"mode": "mip"})]
    for quality in (0.25, 0.03):  # coarse levels; the root level
        with rc.open_session("ph") as s:
            for k, (name, snap_args, kw) in enumerate(steps):
                s.set_view(size=(48, 48), view="anterior", quality=quality, delivery="full", **kw)
                frames = []
                for f in s.frames(timeout=60):
                    frames.append(f)
                    if f.converged:
                        break
                assert frames[-1].converged, (name, quality)
                want = snap(stores, "ph", tmp_path / f"{k}.png",
                            ["--size", "48x48", "--view", "anterior", "--quality", str(quality),
                             *snap_args])
                got = frames[-1].rgba[:, :, :3].astype(np.float64)
                rms = float(np.sqrt(np.mean((got - want) ** 2)))
                assert rms <= 1.0, (name, quality, rms)
    # MIP at the coarse level really uses another pyramid than the mean: brighter.
    a = snap(stores, "ph", tmp_path / "x.png", ["--size", "48x48", "--quality", "0.25",
                                                "--mode", "mip"])
    b = snap(stores, "ph", tmp_path / "m.png", ["--size", "48x48", "--quality", "0.25",
                                                "--mode", "mip", "--no-extremes"])
    assert a.mean() > b.mean() + 1


def test_two_sessions_on_one_volume_in_different_pyramids(node, stores, tmp_path):
    """A DVR session and a MIP session on the same volume share the node's renderer, which
    switches pyramids between their frames: both converge, each to gvx-snap's image."""
    import threading

    rc = node
    views = {"dvr": ({}, []), "mip": ({"mode": "mip"}, ["--mode", "mip"])}
    results, errors = {}, []

    def drive(name):
        try:
            kw, _ = views[name]
            with rc.open_session("ph") as s:
                s.set_view(size=(48, 48), view="anterior", quality=0.25, delivery="full", **kw)
                for f in s.frames(timeout=60):
                    if f.converged:
                        results[name] = f.rgba[:, :, :3].astype(np.float64)
                        break
        except Exception as e:  # reported below
            errors.append(e)

    threads = [threading.Thread(target=drive, args=(n,)) for n in views]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors and set(results) == set(views)
    for name, (_, args) in views.items():
        want = snap(stores, "ph", tmp_path / f"{name}.png",
                    ["--size", "48x48", "--quality", "0.25", *args])
        rms = float(np.sqrt(np.mean((results[name] - want) ** 2)))
        assert rms <= 1.0, (name, rms)
