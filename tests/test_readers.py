"""The input readers of gvx-prefilter checked against independent Python readers.

Each test writes (or takes) a file with known voxels and geometry, runs ``gvx-prefilter``, and
reads the store back with ``gvx_client.store.Store``. Axis convention checked here: store voxel
(i, j, k) is file voxel (i, j, k) (NIfTI dim[1..3], the NRRD/MetaImage axes in file order, VDB
index from the active bbox minimum); for DICOM, i runs along the row direction (columns), j down
the rows, k along the slice normal. ``Store.level_array(0)`` is indexed [k, j, i]. Matrices are
compared with nibabel's affine (RAS -> LPS by negating the first two rows), SimpleITK/pynrrd
headers, and pydicom's positions and orientations.
"""

import json
import os
import shutil

import numpy as np
import pytest

from conftest import run, tool
from gvx_client.store import Store

nib = pytest.importorskip("nibabel")
pydicom = pytest.importorskip("pydicom")

LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def prefilter(src, out, *extra):
    r = run([tool("gvx-prefilter"), src, "-o", out, "--brick", "8", "--quiet", *extra], check=False)
    assert r.returncode == 0, r.stderr
    return Store(str(out))


def as_kji(arr_ijk):
    return np.ascontiguousarray(np.asarray(arr_ijk).transpose(2, 1, 0))


# ------------------------------------------------------------------ NIfTI


def oblique_affine(spacing=(0.9, 1.1, 2.5), origin=(-40.0, 12.0, 7.5), angles=(0.3, -0.2, 0.45)):
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    aff = np.eye(4)
    aff[:3, :3] = rz @ ry @ rx @ np.diag(spacing)
    aff[:3, 3] = origin
    return aff


def random_volume(shape, dtype, rng, lo=0, hi=200):
    return rng.integers(lo, hi, size=shape).astype(dtype)


NIFTI_CASES = {
    "qform_only": dict(q=oblique_affine(), s=None),
    "sform_only": dict(q=None, s=oblique_affine(angles=(-0.1, 0.5, 0.2))),
    "both_sform_wins": dict(q=np.diag([2.0, 2.0, 3.0, 1.0]), s=oblique_affine(origin=(5, 6, 7))),
    "qfac_minus_one": dict(q=np.array([[1.5, 0, 0, -10], [0, 1.2, 0, 20], [0, 0, -2.0, 30], [0, 0, 0, 1]]), s=None),
    "oblique_flipped_sform_qform": dict(q=oblique_affine() @ np.diag([1, 1, -1, 1]), s=oblique_affine() @ np.diag([1, 1, -1, 1])),
    "neither": dict(q=None, s=None),
}


@pytest.mark.parametrize("case", sorted(NIFTI_CASES))
@pytest.mark.parametrize("version", [1, 2])
def test_nifti_geometry_matches_nibabel(tmp_path, case, version):
    rng = np.random.default_rng(3)
    data = random_volume((13, 10, 7), np.int16, rng, -300, 900)
    cls = nib.Nifti1Image if version == 1 else nib.Nifti2Image
    img = cls(data, None)
    c = NIFTI_CASES[case]
    if c["q"] is not None:
        img.set_qform(c["q"], code=1)
    else:
        img.set_qform(None, code=0)
    if c["s"] is not None:
        img.set_sform(c["s"], code=2)
    else:
        img.set_sform(None, code=0)
    path = tmp_path / "v.nii"
    nib.save(img, path)
    back = nib.load(path)
    s = prefilter(path, tmp_path / "v.gvx")
    assert s.meta is not None
    assert s.dims == (13, 10, 7)
    np.testing.assert_allclose(s.patient_matrix, LPS @ back.affine, atol=1e-4)
    np.testing.assert_array_equal(s.level_array(0), as_kji(np.asanyarray(back.dataobj)))


@pytest.mark.parametrize("xform", ["none", "qform"])
def test_nifti_zero_pixdim_is_one_mm(tmp_path, xform):
    """pixdim[2] = 0 means 1 mm, as nibabel (and ITK) read it, not a zero-length axis."""
    import struct

    data = np.arange(13 * 10 * 7, dtype=np.int16).reshape(13, 10, 7)
    img = nib.Nifti1Image(data, None)
    img.set_sform(None, code=0)
    img.set_qform(oblique_affine() if xform == "qform" else None, code=1 if xform == "qform" else 0)
    path = tmp_path / "z.nii"
    nib.save(img, path)
    b = bytearray(path.read_bytes())
    b[84:88] = struct.pack("<f", 0.0)  # pixdim[2]
    path.write_bytes(bytes(b))
    back = nib.load(path)
    assert struct.unpack("<f", path.read_bytes()[84:88])[0] == 0  # nibabel fixes its copy on load
    s = prefilter(path, tmp_path / "z.gvx")
    np.testing.assert_allclose(s.patient_matrix, LPS @ back.affine, atol=1e-4)
    assert np.linalg.norm(s.patient_matrix[:3, 1]) == pytest.approx(1.0)
    np.testing.assert_array_equal(s.level_array(0), as_kji(data))


def patch_header(path, version, **fields):
    """Overwrites header fields of a saved NIfTI in place (nibabel refuses to write some of the
    values tested here); offsets and types come from nibabel's header layout."""
    hdr_cls = nib.Nifti1Header if version == 1 else nib.Nifti2Header
    layout = hdr_cls.template_dtype
    b = bytearray(path.read_bytes())
    for name, value in fields.items():
        dt, offset = layout.fields[name][:2]
        b[offset:offset + dt.itemsize] = np.array(value, dt.newbyteorder("<")).tobytes()
    path.write_bytes(bytes(b))


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("bcd", [(0.8, 0.8, 0.0), (0.0, 0.6, 1.2), (0.0, 0.0, 1.0)])
def test_nifti_quaternion_of_length_one_or_more_is_a_half_turn(tmp_path, version, bcd):
    """b^2 + c^2 + d^2 >= 1 leaves a = 0: a 180-degree turn about (b, c, d) normalised, as
    nifti1_io's nifti_quatern_to_mat44 (and so ITK) reads it. The matrix is quadratic in b, c, d,
    so an axis longer than 1 used to scale every voxel axis by its squared length (2.56 for
    (0.8, 0.8, 0))."""
    data = np.arange(5 * 6 * 7, dtype=np.int16).reshape(5, 6, 7)
    cls = nib.Nifti1Image if version == 1 else nib.Nifti2Image
    img = cls(data, None)
    img.set_sform(None, code=0)
    img.set_qform(np.array([[2.0, 0, 0, 10], [0, 3, 0, -20], [0, 0, 4, 30], [0, 0, 0, 1]]), code=1)
    path = tmp_path / "q.nii"
    nib.save(img, path)
    patch_header(path, version, quatern_b=bcd[0], quatern_c=bcd[1], quatern_d=bcd[2])
    u = np.array(bcd, np.float32).astype(float)  # as the header holds them
    u /= np.linalg.norm(u)
    want = np.eye(4)
    want[:3, :3] = (2 * np.outer(u, u) - np.eye(3)) @ np.diag([2.0, 3.0, 4.0])
    want[:3, 3] = [10, -20, 30]
    s = prefilter(path, tmp_path / "q.gvx")
    np.testing.assert_allclose(s.patient_matrix, LPS @ want, atol=1e-5)
    sitk = pytest.importorskip("SimpleITK")
    if version == 1:  # this SimpleITK build's NIfTI-2 support is not relied on
        np.testing.assert_allclose(s.patient_matrix, sitk_matrix(sitk.ReadImage(str(path))), atol=1e-5)


@pytest.mark.parametrize("form", ["qform", "sform", "neither"])
@pytest.mark.parametrize("unit,to_mm", [("meter", 1000.0), ("mm", 1.0), ("micron", 0.001),
                                        ("unknown", 1.0)])
def test_nifti_spatial_unit_is_converted_to_mm(tmp_path, form, unit, to_mm):
    """xyzt_units gives the unit of pixdim, the qform offsets and the sform (NIfTI-1 header
    notes); the store is in mm, so metres and microns are converted, as ITK does. They were
    taken as mm: a 2 mm scan written in metres became 1000 times too small."""
    data = np.arange(5 * 6 * 7, dtype=np.int16).reshape(5, 6, 7)
    aff = oblique_affine(spacing=(0.002, 0.003, 0.004), origin=(0.01, -0.02, 0.03))
    img = nib.Nifti1Image(data, None)
    img.set_qform(aff if form == "qform" else None, code=1 if form == "qform" else 0)
    img.set_sform(aff if form == "sform" else None, code=1 if form == "sform" else 0)
    if form == "neither":
        img.header.set_zooms((0.002, 0.003, 0.004))
    img.header.set_xyzt_units(xyz=unit, t="sec")
    path = tmp_path / "u.nii"
    nib.save(img, path)
    back = nib.load(path)  # nibabel's affine is in the file's unit
    want = LPS @ back.affine
    want[:3, :] *= to_mm
    s = prefilter(path, tmp_path / "u.gvx")
    np.testing.assert_allclose(s.patient_matrix, want, rtol=1e-6, atol=1e-9)
    if form == "qform":
        sitk = pytest.importorskip("SimpleITK")
        np.testing.assert_allclose(s.patient_matrix, sitk_matrix(sitk.ReadImage(str(path))),
                                   rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("dtype,expect", [(np.uint8, np.uint8), (np.int16, np.int16), (np.uint16, np.uint16),
                                           (np.float32, np.float32), (np.int8, np.int16), (np.int32, np.int16),
                                           (np.uint32, np.uint16), (np.float64, np.float32)])
def test_nifti_types(tmp_path, dtype, expect):
    rng = np.random.default_rng(4)
    lo = -100 if np.issubdtype(dtype, np.signedinteger) or np.issubdtype(dtype, np.floating) else 0
    data = rng.integers(lo, 120, size=(9, 8, 6)).astype(dtype)
    if dtype == np.uint32:
        data = data + np.uint32(40000)  # beyond int16, inside uint16
    if np.issubdtype(dtype, np.floating):
        data = data * dtype(0.25)
    img = nib.Nifti1Image(data, oblique_affine())
    img.header.set_data_dtype(dtype)
    path = tmp_path / "t.nii"
    nib.save(img, path)
    s = prefilter(path, tmp_path / "t.gvx")
    assert s.dtype == np.dtype(expect)
    np.testing.assert_array_equal(s.level_array(0), as_kji(data).astype(expect))


@pytest.mark.parametrize("dtype,vals,slope,inter,expect", [
    (np.int16, [-3000, 3000], 2, -5, np.int16),      # type range beyond int16: scanned, fits
    (np.uint16, [0, 4000], 1, -1024, np.int16),      # CT kept as HU + 1024
    (np.uint16, [0, 65535], 1, -1024, np.float32),   # fits neither 16-bit type
    (np.int32, [-2**24, 2**24], 1, 0, np.float32),   # +-2^24: still exact in float32
    (np.uint8, [0, 255], 2, 0, np.int16),
    (np.uint8, [3, 200], -1, 255, np.uint8),
    (np.int8, [-128, 127], 1, 128, np.uint8),
    (np.uint32, [0, 70000], 1, 0, np.float32),
])
def test_nifti_integer_scaling_takes_the_smallest_type_of_the_range(tmp_path, dtype, vals, slope,
                                                                    inter, expect):
    """An integer slope and intercept keep integers: the store type is the smallest that holds
    the scaled range of the values (the type table of docs/input-formats.md), and every value
    equals nibabel's scaled one exactly."""
    data = np.zeros((4, 3, 2), dtype)
    data.flat[:2] = vals
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_data_dtype(dtype)
    img.header.set_slope_inter(slope, inter)
    nib.save(img, tmp_path / "t.nii")
    s = prefilter(tmp_path / "t.nii", tmp_path / "t.gvx")
    assert s.dtype == np.dtype(expect)
    want = as_kji(nib.load(tmp_path / "t.nii").get_fdata())
    np.testing.assert_array_equal(s.level_array(0).astype(np.float64), want)


def test_nifti_gz_and_scaling(tmp_path):
    rng = np.random.default_rng(5)
    data = rng.integers(0, 1000, size=(11, 9, 8)).astype(np.int16)
    img = nib.Nifti1Image(data, oblique_affine())
    img.header.set_slope_inter(0.5, -20.0)
    path = tmp_path / "s.nii.gz"
    nib.save(img, path)
    back = nib.load(path)
    s = prefilter(path, tmp_path / "s.gvx")
    assert s.dtype == np.float32
    np.testing.assert_allclose(s.level_array(0), as_kji(back.get_fdata()), rtol=1e-6)
    np.testing.assert_allclose(s.patient_matrix, LPS @ back.affine, atol=1e-4)


def test_nifti_gz_of_several_gzip_members(tmp_path):
    """A .nii.gz made of concatenated gzip members (cat a.gz b.gz, bgzip) is one file to
    nibabel and to zlib's gzread; trailing bytes that start no member are ignored, and a
    truncated later member is still refused."""
    import gzip

    data = np.arange(8 * 9 * 10, dtype=np.int16).reshape(8, 9, 10)
    nib.save(nib.Nifti1Image(data, np.diag([0.5, 0.6, 0.7, 1.0])), tmp_path / "m.nii")
    raw = (tmp_path / "m.nii").read_bytes()
    parts = gzip.compress(raw[:1000]) + gzip.compress(raw[1000:])
    (tmp_path / "m.nii.gz").write_bytes(parts + b"\0" * 7)
    np.testing.assert_array_equal(np.asanyarray(nib.load(tmp_path / "m.nii.gz").dataobj), data)
    s = prefilter(tmp_path / "m.nii.gz", tmp_path / "m.gvx")
    np.testing.assert_array_equal(s.level_array(0), as_kji(data))
    (tmp_path / "t.nii.gz").write_bytes(parts[:-30])
    r = run([tool("gvx-prefilter"), tmp_path / "t.nii.gz", "-o", tmp_path / "t.gvx", "--quiet"],
            check=False, timeout=60)
    assert r.returncode != 0 and "truncated" in r.stderr, r.stderr
    assert not (tmp_path / "t.gvx").exists()


def test_nilearn_mni152_template(tmp_path, monkeypatch):
    monkeypatch.setenv("NILEARN_DATA", str(tmp_path / "nilearn"))
    datasets = pytest.importorskip("nilearn.datasets")
    tpl = datasets.load_mni152_template()
    path = tmp_path / "mni.nii.gz"
    nib.save(tpl, path)  # the packaged template, as NIfTI on disk
    back = nib.load(path)
    s = prefilter(path, tmp_path / "mni.gvx")
    np.testing.assert_allclose(s.patient_matrix, LPS @ back.affine, atol=1e-4)
    want = np.asanyarray(back.dataobj)
    got = s.level_array(0)
    assert got.shape == want.shape[::-1]
    np.testing.assert_allclose(got, as_kji(back.get_fdata()).astype(got.dtype), rtol=1e-6)
    # MNI: voxel (0,0,0) lies right-posterior-inferior, i.e. L < 0 ... in LPS, L = -x(RAS).
    assert np.sign(s.patient_matrix[0, 3]) == -np.sign(back.affine[0, 3])


# ------------------------------------------------------------------ NRRD / MetaImage


def test_nrrd_ras_oblique(tmp_path):
    nrrd = pytest.importorskip("nrrd")
    rng = np.random.default_rng(6)
    data = random_volume((12, 9, 5), np.uint16, rng, 0, 4000)
    aff = oblique_affine()
    header = {"space": "right-anterior-superior", "space directions": aff[:3, :3].T,
              "space origin": aff[:3, 3], "encoding": "raw"}
    path = tmp_path / "v.nrrd"
    nrrd.write(str(path), data, header)  # pynrrd writes axis 0 fastest (Fortran order)
    s = prefilter(path, tmp_path / "v.gvx")
    np.testing.assert_allclose(s.patient_matrix, LPS @ aff, atol=1e-9)
    np.testing.assert_array_equal(s.level_array(0), as_kji(data))


def test_nrrd_detached_header(tmp_path):
    rng = np.random.default_rng(7)
    data = random_volume((10, 8, 6), np.float32, rng, -5, 5) * np.float32(0.1)
    as_kji(data).tofile(tmp_path / "v.raw")
    (tmp_path / "v.nhdr").write_text(
        "NRRD0004\ntype: float\ndimension: 3\nspace: left-posterior-superior\nsizes: 10 8 6\n"
        "space directions: (0.5,0,0) (0,0.6,0) (0,0,1.7)\nspace origin: (1,2,3)\nendian: little\n"
        "encoding: raw\ndata file: v.raw\n\n")
    s = prefilter(tmp_path / "v.nhdr", tmp_path / "v.gvx")
    want = np.array([[0.5, 0, 0, 1], [0, 0.6, 0, 2], [0, 0, 1.7, 3], [0, 0, 0, 1]])
    np.testing.assert_allclose(s.patient_matrix, want)
    np.testing.assert_array_equal(s.level_array(0), as_kji(data))


def sitk_matrix(img):
    m = np.eye(4)
    m[:3, :3] = np.array(img.GetDirection()).reshape(3, 3) @ np.diag(img.GetSpacing())
    m[:3, 3] = img.GetOrigin()  # ITK world is LPS
    return m


NRRD_SPACES = {
    "RAS": ("right-anterior-superior", "(0.5,0.1,0) (0,0.6,0) (0,0,1.7)"),
    "LAS": ("left-anterior-superior", "(0.5,0.1,0) (0,0.6,0) (0,0,1.7)"),
    "LPS": ("LPS", "(-0.5,0,0) (0,-0.6,0) (0,0,-1.7)"),
    "RAS_permuted": ("RAS", "(0,0.5,0) (0,0,0.6) (1.7,0,0)"),
}


@pytest.mark.parametrize("space", sorted(NRRD_SPACES))
@pytest.mark.parametrize("sizes", [(12, 11, 5), (9, 30, 20)])
def test_nrrd_spaces_match_simpleitk(tmp_path, space, sizes):
    """Voxels and matrix agree with SimpleITK in every space (VTK's NRRD reader flipped rows for
    LAS) and with a first axis of at most 9 samples (VTK took it for vector components)."""
    sitk = pytest.importorskip("SimpleITK")
    rng = np.random.default_rng(12)
    kji = rng.integers(0, 3000, size=sizes[::-1]).astype(np.int16)
    name, dirs = NRRD_SPACES[space]
    path = tmp_path / "v.nrrd"
    path.write_bytes(
        f"NRRD0004\ntype: short\ndimension: 3\nsizes: {sizes[0]} {sizes[1]} {sizes[2]}\n"
        f"kinds: domain domain domain\nendian: little\nencoding: raw\nspace: {name}\n"
        f"space directions: {dirs}\nspace origin: (1,2,3)\n\n".encode() + kji.tobytes())
    img = sitk.ReadImage(str(path))
    np.testing.assert_array_equal(sitk.GetArrayFromImage(img), kji)
    s = prefilter(path, tmp_path / "v.gvx")
    np.testing.assert_allclose(s.patient_matrix, sitk_matrix(img), atol=1e-9)
    np.testing.assert_array_equal(s.level_array(0), kji)


@pytest.mark.parametrize("centers", [None, "cell cell cell", "node node node", "cell node ???"])
@pytest.mark.parametrize("spacings", ["0.5 0.6 1.7", "-0.5 0.6 1.7"])
def test_nrrd_spacings_with_axis_mins_match_simpleitk(tmp_path, centers, spacings):
    """Without space directions, 'axis mins' places the first sample as teem and ITK read it:
    at the axis min for a node-centred axis, half a spacing past it for a cell-centred one (the
    default). GVX left the origin at 0."""
    sitk = pytest.importorskip("SimpleITK")
    kji = np.random.default_rng(27).integers(0, 3000, size=(5, 7, 6)).astype(np.int16)
    lines = f"spacings: {spacings}\naxis mins: 10 20 30\n"
    if centers:
        lines += f"centers: {centers}\n"
    path = tmp_path / "v.nrrd"
    path.write_bytes(("NRRD0004\ntype: short\ndimension: 3\nsizes: 6 7 5\nendian: little\n"
                      "encoding: raw\n" + lines + "\n").encode() + kji.tobytes())
    s = prefilter(path, tmp_path / "v.gvx")
    np.testing.assert_allclose(s.patient_matrix, sitk_matrix(sitk.ReadImage(str(path))), atol=1e-9)
    np.testing.assert_array_equal(s.level_array(0), kji)


@pytest.mark.parametrize("skip", ["100", "-1"])
def test_nrrd_byte_skip(tmp_path, skip):
    """byte skip N skips N bytes of the data file; -1 takes its last sizes x type bytes."""
    sitk = pytest.importorskip("SimpleITK")
    rng = np.random.default_rng(13)
    kji = rng.integers(0, 3000, size=(5, 11, 12)).astype(np.int16)
    (tmp_path / "d.raw").write_bytes(b"X" * 100 + kji.astype("<i2").tobytes())
    (tmp_path / "v.nhdr").write_text(
        "NRRD0004\ntype: short\ndimension: 3\nsizes: 12 11 5\nencoding: raw\nendian: little\n"
        f"byte skip: {skip}\ndata file: d.raw\n\n")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "v.nhdr"))), kji)
    s = prefilter(tmp_path / "v.nhdr", tmp_path / "v.gvx")
    np.testing.assert_array_equal(s.level_array(0), kji)


@pytest.mark.parametrize("compress", [False, True])
def test_metaimage_matches_simpleitk(tmp_path, compress):
    sitk = pytest.importorskip("SimpleITK")
    rng = np.random.default_rng(8)
    kji = rng.integers(-1000, 2000, size=(6, 9, 11)).astype(np.int16)
    img = sitk.GetImageFromArray(kji)
    img.SetSpacing((0.7, 0.8, 2.0))
    img.SetOrigin((-12.0, 30.0, 44.0))
    rot = oblique_affine(spacing=(1, 1, 1))[:3, :3]
    img.SetDirection(tuple(rot.flatten()))
    path = tmp_path / "v.mha"
    sitk.WriteImage(img, str(path), compress)
    s = prefilter(path, tmp_path / "v.gvx")
    want = np.eye(4)
    want[:3, :3] = np.array(img.GetDirection()).reshape(3, 3) @ np.diag(img.GetSpacing())
    want[:3, 3] = img.GetOrigin()  # ITK world is LPS
    np.testing.assert_allclose(s.patient_matrix, want, atol=1e-9)
    np.testing.assert_array_equal(s.level_array(0), kji)


@pytest.mark.parametrize("keys", [("Position", "Origin"), ("Origin", "Position"),
                                  ("Offset", "Origin"), ("Origin", "Offset"),
                                  ("Position", "Offset"), ("Origin", "Position", "Offset")])
def test_metaimage_origin_synonyms_take_metaio_precedence(tmp_path, keys):
    """Origin, Offset and Position are synonyms; MetaIO reads them in turn, each overwriting the
    last, so Origin wins over Offset, and Offset over Position, whatever their order in the
    header. GVX took the first of Offset, Position, Origin: with Origin beside another, a
    different voxel (0, 0, 0) position than ITK's."""
    sitk = pytest.importorskip("SimpleITK")
    kji = np.arange(5 * 6 * 7, dtype=np.uint8).reshape(5, 6, 7)
    kji.tofile(tmp_path / "v.raw")
    values = {"Origin": "7 8 9", "Offset": "1 2 3", "Position": "4 5 6"}
    lines = "".join(f"{k} = {values[k]}\n" for k in keys)
    (tmp_path / "v.mhd").write_text(
        "ObjectType = Image\nNDims = 3\nDimSize = 7 6 5\nElementType = MET_UCHAR\n" + lines +
        "ElementDataFile = v.raw\n")
    want = next(values[k] for k in ("Origin", "Offset", "Position") if k in keys)
    s = prefilter(tmp_path / "v.mhd", tmp_path / "v.gvx")
    np.testing.assert_allclose(s.patient_matrix[:3, 3], [float(v) for v in want.split()])
    np.testing.assert_allclose(s.patient_matrix, sitk_matrix(sitk.ReadImage(str(tmp_path / "v.mhd"))))


@pytest.mark.parametrize("lines,big", [
    (["BinaryDataByteOrderMSB = T"], True), (["BinaryDataByteOrderMSB = t"], True),
    (["BinaryDataByteOrderMSB = 1"], True), (["ElementByteOrderMSB = 1"], True),
    (["BinaryDataByteOrderMSB = TRUE"], True), (["BinaryDataByteOrderMSB = 0"], False),
    (["BinaryDataByteOrderMSB = yes"], False),
    (["BinaryDataByteOrderMSB = True", "ElementByteOrderMSB = False"], True),
    (["ElementByteOrderMSB = False", "BinaryDataByteOrderMSB = True"], True),
    (["ElementByteOrderMSB = True", "BinaryDataByteOrderMSB = False"], False)])
def test_metaimage_byte_order_as_metaio_reads_it(tmp_path, lines, big):
    """MetaIO takes a boolean field as true when its value starts with T, t or 1, and
    BinaryDataByteOrderMSB over its synonym ElementByteOrderMSB. GVX took only 'true' (any case)
    as true, and the later of the two keys: a big-endian file marked 'T' or '1' was read
    little-endian, every voxel byte-swapped."""
    sitk = pytest.importorskip("SimpleITK")
    kji = np.random.default_rng(23).integers(-2000, 3000, size=(5, 7, 6)).astype(np.int16)
    kji.astype(">i2" if big else "<i2").tofile(tmp_path / "v.raw")
    (tmp_path / "v.mhd").write_text("ObjectType = Image\nNDims = 3\nDimSize = 6 7 5\n"
                                    "ElementType = MET_SHORT\n" + "".join(f"{l}\n" for l in lines) +
                                    "ElementDataFile = v.raw\n")
    np.testing.assert_array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "v.mhd"))), kji)
    s = prefilter(tmp_path / "v.mhd", tmp_path / "v.gvx")
    np.testing.assert_array_equal(s.level_array(0), kji)


def test_metaimage_compressed_flag_as_metaio_reads_it(tmp_path):
    """CompressedData = T is compressed to MetaIO (first letter T, t or 1), as True is."""
    import zlib

    sitk = pytest.importorskip("SimpleITK")
    kji = np.random.default_rng(24).integers(-2000, 3000, size=(5, 7, 6)).astype(np.int16)
    packed = zlib.compress(kji.astype("<i2").tobytes())
    (tmp_path / "v.mha").write_bytes(
        "ObjectType = Image\nNDims = 3\nDimSize = 6 7 5\nElementType = MET_SHORT\n"
        f"CompressedData = T\nCompressedDataSize = {len(packed)}\nElementDataFile = LOCAL\n"
        .encode() + packed)
    np.testing.assert_array_equal(sitk.GetArrayFromImage(sitk.ReadImage(str(tmp_path / "v.mha"))), kji)
    s = prefilter(tmp_path / "v.mha", tmp_path / "v.gvx")
    np.testing.assert_array_equal(s.level_array(0), kji)


def test_metaimage_detached_mhd(tmp_path):
    rng = np.random.default_rng(9)
    kji = rng.integers(0, 255, size=(5, 7, 9)).astype(np.uint8)
    kji.tofile(tmp_path / "v.raw")
    (tmp_path / "v.mhd").write_text(
        "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
        "TransformMatrix = 0 1 0 -1 0 0 0 0 1\nOffset = 5 6 7\nElementSpacing = 1.5 2 3\n"
        "DimSize = 9 7 5\nElementType = MET_UCHAR\nElementDataFile = v.raw\n")
    s = prefilter(tmp_path / "v.mhd", tmp_path / "v.gvx")
    # Axis i points along (0, 1, 0) (1.5 mm), axis j along (-1, 0, 0) (2 mm).
    want = np.array([[0, -2, 0, 5], [1.5, 0, 0, 6], [0, 0, 3, 7], [0, 0, 0, 1]])
    np.testing.assert_allclose(s.patient_matrix, want)
    np.testing.assert_array_equal(s.level_array(0), kji)


# ------------------------------------------------------------------ DICOM


def dicom_dataset(sop_class_uid):
    """A new pydicom Dataset with its file meta (explicit VR little endian) and a fresh SOP
    instance UID of class ``sop_class_uid``."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class_uid
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = meta.MediaStorageSOPClassUID
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    return ds


def write_series(folder, positions, iop, pixels, *, slope=1.0, intercept=0.0, series_number=3,
                 series_uid=None, description="CHEST 1.0 B31f", modality="CT", spacing=(0.7, 0.6),
                 compress=False, name="Doe^Jane", pid="PID-12345", window=(40, 400), signed=True):
    """Writes one synthetic DICOM slice per position (pixels[k] is rows x cols)."""
    from pydicom.uid import RLELossless, generate_uid

    os.makedirs(folder, exist_ok=True)
    study_uid = "1.2.826.0.1.3680043.8.498.1"
    series_uid = series_uid or generate_uid()
    paths = []
    for k, (pos, px) in enumerate(zip(positions, pixels)):
        ds = dicom_dataset("1.2.840.10008.5.1.4.1.1.2")
        ds.PatientName = name
        ds.PatientID = pid
        ds.StudyInstanceUID = study_uid
        ds.SeriesInstanceUID = series_uid
        ds.StudyDescription = "CT THORAX"
        ds.SeriesDescription = description
        ds.SeriesNumber = series_number
        ds.InstanceNumber = k + 1
        ds.Modality = modality
        ds.ImagePositionPatient = [float(v) for v in pos]
        ds.ImageOrientationPatient = [float(v) for v in iop]
        ds.PixelSpacing = [spacing[0], spacing[1]]
        ds.SliceThickness = 99.0  # deliberately wrong: spacing must come from positions
        ds.Rows, ds.Columns = px.shape
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated = 16
        ds.BitsStored = 12 if not signed else 16
        ds.HighBit = ds.BitsStored - 1
        ds.PixelRepresentation = 1 if signed else 0
        ds.RescaleSlope = slope
        ds.RescaleIntercept = intercept
        if window:
            ds.WindowCenter, ds.WindowWidth = window
        ds.PixelData = px.astype(np.int16 if signed else np.uint16).tobytes()
        if compress:
            ds.compress(RLELossless, px.astype(np.int16 if signed else np.uint16))
        p = os.path.join(folder, f"img{k:03d}.dcm")
        ds.save_as(p, enforce_file_format=True)
        paths.append(p)
    return paths


def series_geometry(n=6, step=(0, 0, 2.5), origin=(-100, -80, 40), iop=(1, 0, 0, 0, 1, 0)):
    return [np.array(origin) + k * np.array(step) for k in range(n)], iop


def series_without_pixel_spacing(folder):
    """An 8-slice axial series of 24x20 pixels, 2 mm apart, none with PixelSpacing (gvx-prefilter
    stores it with 1 mm pixels and a note saying so); its paths."""
    pos, iop = series_geometry(8, step=(0, 0, 2.0))
    paths = write_series(folder, pos, iop, [np.full((24, 20), 40 * k, np.int16) for k in range(8)])
    for p in paths:
        ds = pydicom.dcmread(p)
        del ds.PixelSpacing
        ds.save_as(p)
    return paths


def expected_from_pydicom(paths):
    dss = [pydicom.dcmread(p) for p in paths]
    row = np.array(dss[0].ImageOrientationPatient[:3], float)
    col = np.array(dss[0].ImageOrientationPatient[3:], float)
    nrm = np.cross(row, col)
    dss.sort(key=lambda d: float(np.dot(nrm, np.array(d.ImagePositionPatient, float))))
    p0 = np.array(dss[0].ImagePositionPatient, float)
    p1 = np.array(dss[-1].ImagePositionPatient, float)
    step = (p1 - p0) / (len(dss) - 1)
    dy, dx = (float(v) for v in dss[0].PixelSpacing)
    m = np.eye(4)
    m[:3, 0] = row * dx
    m[:3, 1] = col * dy
    m[:3, 2] = step
    m[:3, 3] = p0
    vol = np.stack([d.pixel_array * float(d.RescaleSlope) + float(d.RescaleIntercept) for d in dss])
    return m, vol


@pytest.mark.parametrize("kind", ["axial", "oblique", "reversed_order", "compressed", "fractional_slope"])
def test_dicom_series_geometry(tmp_path, kind):
    rng = np.random.default_rng(10)
    n, rows, cols = 7, 12, 10
    if kind == "oblique":
        r = oblique_affine(spacing=(1, 1, 1))[:3, :3]
        iop = list(r[:, 0]) + list(r[:, 1])
        nrm = np.cross(r[:, 0], r[:, 1])
        positions = [np.array([10.0, -5.0, 3.0]) + k * 1.25 * nrm for k in range(n)]
    elif kind == "reversed_order":
        positions, iop = series_geometry(n, step=(0, 0, -3.0))
    else:
        positions, iop = series_geometry(n)
    px = rng.integers(-1000, 1500, size=(n, rows, cols))
    slope, inter = (0.25, -10.5) if kind == "fractional_slope" else (1.0, -1024.0)
    paths = write_series(tmp_path / "dcm", positions, iop, list(px), slope=slope, intercept=inter,
                         compress=kind == "compressed", signed=True)
    s = prefilter(tmp_path / "dcm", tmp_path / "d.gvx")
    want_m, want_v = expected_from_pydicom(paths)
    np.testing.assert_allclose(s.patient_matrix, want_m, atol=1e-4)
    assert s.dims == (cols, rows, n)
    got = s.level_array(0)
    if kind == "fractional_slope":
        assert s.dtype == np.float32
        np.testing.assert_allclose(got, want_v, rtol=1e-6)
    else:
        assert s.dtype == np.int16 or s.dtype == np.float32
        np.testing.assert_array_equal(got, want_v)
    assert (s.window_center, s.window_width) == (40.0, 400.0)
    assert s.meta["modality"] == "CT"
    raw = open(tmp_path / "d.gvx", "rb").read()
    assert b"Doe" not in raw and b"PID-12345" not in raw


@pytest.mark.parametrize("decimals", [2, 3])
def test_dicom_oblique_positions_written_to_few_decimals(tmp_path, decimals):
    """An oblique series whose ImagePositionPatient is written to 2 or 3 decimals (as some
    scanners and converters write DS values) is read: each position is off its true place by up
    to half the last digit per coordinate, so along an oblique normal the gaps between slices
    vary by about 0.002 mm (3 decimals) or 0.02 mm (2), and the positions wander sideways as
    much. Each gap was held to 0.001 of the median and each step to 0.001 mm sideways, so such a
    series was refused as 'varying slice spacing' or 'tilted gantry'. Now each slice must lie
    within 0.02 mm of its place on the stack (and sideways of the first slice's normal)."""
    r = oblique_affine(spacing=(1, 1, 1), angles=(0.31, -0.17, 0.23))[:3, :3]
    iop = [round(float(v), 6) for v in list(r[:, 0]) + list(r[:, 1])]
    nrm = np.cross(r[:, 0], r[:, 1])
    rng = np.random.default_rng(26)
    for trial in range(4):
        o = rng.uniform(-150, 150, 3)
        positions = [np.round(o + k * 1.25 * nrm, decimals) for k in range(40)]
        folder = tmp_path / f"dcm{trial}"
        paths = write_series(folder, positions, iop, [np.full((4, 3), k) for k in range(40)])
        s = prefilter(folder, tmp_path / f"o{trial}.gvx")
        want_m, want_v = expected_from_pydicom(paths)
        np.testing.assert_allclose(s.patient_matrix, want_m, atol=1e-3)
        np.testing.assert_array_equal(s.level_array(0), want_v)


def test_dicom_ct_hu_int16_from_12bit(tmp_path):
    rng = np.random.default_rng(11)
    positions, iop = series_geometry(5)
    px = rng.integers(0, 4095, size=(5, 8, 9))
    paths = write_series(tmp_path / "dcm", positions, iop, list(px), slope=1, intercept=-1024, signed=False)
    s = prefilter(tmp_path / "dcm", tmp_path / "d.gvx")
    assert s.dtype == np.int16
    m, v = expected_from_pydicom(paths)
    np.testing.assert_array_equal(s.level_array(0), v)
    np.testing.assert_allclose(s.patient_matrix, m, atol=1e-6)


@pytest.mark.parametrize("signed", [False, True])
def test_dicom_bits_above_bits_stored_are_not_values(tmp_path, signed):
    """BitsStored 12 of 16: the store type comes from the 12-bit range (int16 for unsigned pixels
    minus 1024), and pixels with bits set above bit 11 are read as pydicom reads them (masked,
    or sign-extended from bit 11), so they stay inside that range instead of wrapping."""
    positions, iop = series_geometry(3)
    px = [np.full((4, 5), 100, np.int64) for _ in range(3)]
    px[1][0, :4] = [-5, 0x0FFB, 2047, -2048] if signed else [0xFFFF, 0x1000, 4095, 0xF064]
    paths = write_series(tmp_path / "dcm", positions, iop, px, slope=1, intercept=-1024,
                         signed=signed)
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.BitsStored, ds.HighBit = 12, 11
        ds.save_as(p)
    s = prefilter(tmp_path / "dcm", tmp_path / "d.gvx")
    assert s.dtype == np.int16
    _, want = expected_from_pydicom(paths)
    np.testing.assert_array_equal(s.level_array(0), want)
    assert want.min() >= (-2048 if signed else 0) - 1024 and want.max() <= (2047 if signed else 4095) - 1024


def test_dicom_phi_only_with_keep_phi(tmp_path):
    positions, iop = series_geometry(4)
    px = np.arange(4 * 6 * 5).reshape(4, 6, 5)
    write_series(tmp_path / "dcm", positions, iop, list(px), description="Doe liver")
    s = prefilter(tmp_path / "dcm", tmp_path / "a.gvx")
    raw = open(tmp_path / "a.gvx", "rb").read()
    assert b"Doe" not in raw and b"Jane" not in raw and b"PID-12345" not in raw
    assert b"liver" in raw  # the rest of the description survives
    prefilter(tmp_path / "dcm", tmp_path / "b.gvx", "--keep-phi")
    raw = open(tmp_path / "b.gvx", "rb").read()
    assert b"PID-12345" in raw


def test_dicom_deidentify_name_inside_replacement_text(tmp_path):
    """A name part that occurs in "[removed]" itself (first name "Ed") must not loop forever."""
    positions, iop = series_geometry(4)
    write_series(tmp_path / "dcm", positions, iop, [np.full((6, 5), 3)] * 4, name="Smith^Ed",
                 pid="P77", description="CT contrast enhanced Ed")
    r = run([tool("gvx-prefilter"), tmp_path / "dcm", "-o", tmp_path / "e.gvx", "--quiet"],
            check=False, timeout=60)
    assert r.returncode == 0, r.stderr
    desc = Store(str(tmp_path / "e.gvx")).meta["description"]
    assert "ed" not in desc.replace("[removed]", "").lower(), desc
    assert desc.startswith("CT THORAX / CT contrast"), desc


@pytest.mark.parametrize("name", ["DOE, JANE", "DOE,JANE", "Doe^Jane", "Jane Doe"])
def test_dicom_deidentify_hand_typed_names_dates_and_other_ids(tmp_path, name):
    """Names typed as "LAST, FIRST" (no ^), the birth date in the spellings people type it,
    other patient IDs and the accession number are all removed from the descriptions."""
    positions, iop = series_geometry(4)
    paths = write_series(tmp_path / "dcm", positions, iop, [np.full((6, 5), 3)] * 4, name=name,
                         pid="P79", description="Jane DOE liver 19700131 1970-01-31 "
                         "31.01.1970 998877 A-4411 P79")
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.PatientBirthDate = "19700131"
        ds.OtherPatientIDs = ["998877", "X12"]
        ds.AccessionNumber = "A-4411"
        ds.save_as(p)
    s = prefilter(tmp_path / "dcm", tmp_path / "g.gvx")
    raw = open(tmp_path / "g.gvx", "rb").read()
    for word in (b"Jane", b"JANE", b"DOE", b"Doe", b"19700131", b"31.01.1970", b"1970-01-31",
                 b"998877", b"A-4411", b"P79"):
        assert word not in raw, word
    desc = s.meta["description"]
    assert desc == "CT THORAX / [removed] [removed] liver" + " [removed]" * 6, desc


@pytest.mark.parametrize("charset", ["ISO_IR 192", "ISO_IR 100"])
def test_dicom_deidentify_non_ascii_name(tmp_path, charset):
    """MÜLLER^JÖRG is removed from "Müller knee (jörg)" whatever the case of its non-ASCII
    letters, with the text stored as UTF-8 or as Latin-1 (vtk-dicom converts both)."""
    positions, iop = series_geometry(4)
    paths = write_series(tmp_path / "dcm", positions, iop, [np.full((6, 5), 3)] * 4,
                         name="MÜLLER^JÖRG", pid="P78", description="Müller knee (jörg)")
    for p in paths:
        ds = pydicom.dcmread(p)
        ds.SpecificCharacterSet = charset
        ds.save_as(p)
    assert pydicom.dcmread(paths[0]).SeriesDescription == "Müller knee (jörg)"
    s = prefilter(tmp_path / "dcm", tmp_path / "f.gvx")
    raw = open(tmp_path / "f.gvx", "rb").read()
    for word in ("Müller", "müller", "MÜLLER", "jörg", "JÖRG"):
        for enc in ("utf-8", "latin-1"):
            assert word.encode(enc) not in raw, (word, enc)
    assert s.meta["description"] == "CT THORAX / [removed] knee ([removed])"


def test_dicom_select_series_by_file(tmp_path):
    positions, iop = series_geometry(4)
    a = write_series(tmp_path / "dcm", positions, iop, [np.full((6, 5), 7)] * 4, series_number=1)
    for p in a:
        os.rename(p, p.replace("img", "a_img"))
    write_series(tmp_path / "dcm", positions, iop, [np.full((6, 5), 9)] * 4, series_number=2)
    s = prefilter(tmp_path / "dcm" / "a_img000.dcm", tmp_path / "s.gvx")
    assert (s.level_array(0) == 7).all()


UNCOMPRESSED = {"MR_small_RLE.dcm": "MR_small.dcm", "MR_small_jpeg_ls_lossless.dcm": "MR_small.dcm",
                "emri_small_RLE.dcm": "emri_small.dcm",
                "emri_small_jpeg_2k_lossless.dcm": "emri_small.dcm"}


def pydicom_sample(name):
    from pydicom.data import get_testdata_file

    p = get_testdata_file(name)
    if p is None:
        pytest.skip(f"{name} not in pydicom-data")
    return p


@pytest.mark.parametrize("name", ["CT_small.dcm", "MR_small.dcm", "MR_small_RLE.dcm",
                                  "MR_small_jpeg_ls_lossless.dcm"])
def test_pydicom_single_slices(tmp_path, name):
    src = pydicom_sample(name)
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(src, folder / name)
    s = prefilter(folder, tmp_path / "o.gvx")
    # Compressed samples are compared with their uncompressed twin (lossless, same pixels), so
    # pydicom needs no JPEG plugin.
    ds = pydicom.dcmread(pydicom_sample(UNCOMPRESSED.get(name, name)))
    want = ds.pixel_array * float(ds.get("RescaleSlope", 1)) + float(ds.get("RescaleIntercept", 0))
    np.testing.assert_array_equal(s.level_array(0)[0], want)
    row = np.array(ds.ImageOrientationPatient[:3], float)
    col = np.array(ds.ImageOrientationPatient[3:], float)
    dy, dx = (float(v) for v in ds.PixelSpacing)
    np.testing.assert_allclose(s.patient_matrix[:3, 0], row * dx, atol=1e-5)
    np.testing.assert_allclose(s.patient_matrix[:3, 1], col * dy, atol=1e-5)
    np.testing.assert_allclose(s.patient_matrix[:3, 3], np.array(ds.ImagePositionPatient, float), atol=1e-4)
    if "WindowCenter" in ds:
        wc = ds.WindowCenter[0] if ds["WindowCenter"].VM > 1 else ds.WindowCenter
        assert s.window_center == pytest.approx(float(wc))
    raw = open(tmp_path / "o.gvx", "rb").read()
    assert str(ds.PatientName).encode() not in raw or not str(ds.PatientName)


@pytest.mark.parametrize("name", ["emri_small.dcm", "emri_small_RLE.dcm", "emri_small_jpeg_2k_lossless.dcm"])
def test_pydicom_multiframe(tmp_path, name):
    src = pydicom_sample(name)
    s = prefilter(src, tmp_path / "o.gvx")
    ds = pydicom.dcmread(pydicom_sample(UNCOMPRESSED.get(name, name)))
    want = ds.pixel_array
    assert s.dims == (ds.Columns, ds.Rows, int(ds.NumberOfFrames))
    np.testing.assert_array_equal(s.level_array(0), want)
    # No per-frame positions: frames stack along the normal at SpacingBetweenSlices.
    assert np.linalg.norm(s.patient_matrix[:3, 2]) == pytest.approx(float(ds.SpacingBetweenSlices))


def write_enhanced_multiframe(path, pixels, *, sbs, where, iop=(1, 0, 0, 0, 1, 0), spacing=(0.7, 0.6)):
    """One Enhanced CT file of len(pixels) frames (each rows x cols) with no plane positions;
    PixelSpacing and SpacingBetweenSlices in the PixelMeasuresSequence of the shared functional
    groups (where="shared") or of every frame's (where="per_frame")."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    from pydicom.uid import generate_uid

    ds = dicom_dataset("1.2.840.10008.5.1.4.1.1.2.1")  # Enhanced CT Image Storage
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 5
    ds.Modality = "CT"
    ds.NumberOfFrames = len(pixels)
    ds.Rows, ds.Columns = pixels[0].shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1

    def groups():
        measures = Dataset()
        measures.PixelSpacing = list(spacing)
        measures.SliceThickness = 99.0  # deliberately wrong: never the slice step
        measures.SpacingBetweenSlices = sbs
        orient = Dataset()
        orient.ImageOrientationPatient = [float(v) for v in iop]
        g = Dataset()
        g.PixelMeasuresSequence = Sequence([measures])
        g.PlaneOrientationSequence = Sequence([orient])
        return g

    if where == "shared":
        ds.SharedFunctionalGroupsSequence = Sequence([groups()])
        ds.PerFrameFunctionalGroupsSequence = Sequence([Dataset() for _ in pixels])
    else:
        ds.SharedFunctionalGroupsSequence = Sequence([Dataset()])
        ds.PerFrameFunctionalGroupsSequence = Sequence([groups() for _ in pixels])
    ds.PixelData = np.stack(pixels).astype("<i2").tobytes()
    ds.save_as(path, enforce_file_format=True)


@pytest.mark.parametrize("where", ["shared", "per_frame"])
def test_enhanced_multiframe_spacing_between_slices_in_pixel_measures(tmp_path, where):
    """An enhanced multi-frame file without plane positions stacks its frames at the
    SpacingBetweenSlices of its PixelMeasuresSequence (shared or per-frame functional groups),
    as pydicom reads it, with no note that 1 mm was assumed."""
    px = np.random.default_rng(31).integers(-1000, 1500, size=(5, 12, 10))
    r = oblique_affine(spacing=(1, 1, 1))[:3, :3]
    iop = list(r[:, 0]) + list(r[:, 1])
    (tmp_path / "in").mkdir()
    write_enhanced_multiframe(tmp_path / "in" / "mf.dcm", list(px), sbs=2.75, where=where, iop=iop)
    s = prefilter(tmp_path / "in" / "mf.dcm", tmp_path / "mf.gvx")
    ds = pydicom.dcmread(tmp_path / "in" / "mf.dcm")
    groups = (ds.SharedFunctionalGroupsSequence[0] if where == "shared"
              else ds.PerFrameFunctionalGroupsSequence[0])
    sbs = float(groups.PixelMeasuresSequence[0].SpacingBetweenSlices)
    dy, dx = (float(v) for v in groups.PixelMeasuresSequence[0].PixelSpacing)
    assert s.dims == (10, 12, 5)
    np.testing.assert_array_equal(s.level_array(0), ds.pixel_array)
    np.testing.assert_allclose(s.patient_matrix[:3, 0], r[:, 0] * dx, atol=1e-6)
    np.testing.assert_allclose(s.patient_matrix[:3, 1], r[:, 1] * dy, atol=1e-6)
    np.testing.assert_allclose(s.patient_matrix[:3, 2], np.cross(r[:, 0], r[:, 1]) * sbs, atol=1e-6)
    assert not any("SpacingBetweenSlices" in n for n in s.meta.get("notes", []))


# ------------------------------------------------------------------ OpenVDB


def vdb_expected():
    vals = {}
    for x in range(-4, 6):
        for y in range(2, 9):
            for z in range(5, 12):
                if (x + 2 * y + 3 * z) % 3 == 0:
                    vals[(x, y, z)] = 0.25 * x + 0.5 * y - 0.125 * z
    return vals


@pytest.mark.parametrize("grid", ["density", "dens64"])
def test_openvdb_grid(tmp_path, grid):
    """Grids written by gvx-vdb-testgen (see vdb_testgen.cc): active bbox, background, transform."""
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    s = prefilter(tmp_path / "g.vdb", tmp_path / "g.gvx", "--vdb-grid", grid)
    assert s.meta["description"] == grid
    vals = vdb_expected()
    coords = np.array(list(vals))
    lo, hi = coords.min(axis=0), coords.max(axis=0)
    assert s.dims == tuple(int(v) for v in hi - lo + 1)
    want = np.full(tuple((hi - lo + 1)[::-1]), -3.0, np.float32)
    for (x, y, z), v in vals.items():
        want[z - lo[2], y - lo[1], x - lo[0]] = v
    assert s.dtype == np.float32
    np.testing.assert_array_equal(s.level_array(0), want)
    m = np.eye(4)
    m[:3, :3] *= 0.5
    m[:3, 3] = 0.5 * lo + np.array([10, -20, 30])
    np.testing.assert_allclose(s.patient_matrix, m)


@pytest.mark.parametrize("prefix", [0, 16])
def test_metaimage_header_size_minus_one_takes_the_files_last_bytes(tmp_path, prefix):
    """HeaderSize = -1 (MetaIO: the voxels are the data file's last bytes) with any prefix."""
    kji = np.random.default_rng(21).integers(0, 4000, size=(4, 5, 6)).astype(np.int16)
    (tmp_path / "v.raw").write_bytes(b"P" * prefix + kji.astype("<i2").tobytes())
    (tmp_path / "v.mhd").write_text("NDims = 3\nDimSize = 6 5 4\nElementType = MET_SHORT\n"
                                    "HeaderSize = -1\nElementDataFile = v.raw\n")
    s = prefilter(tmp_path / "v.mhd", tmp_path / "v.gvx")
    np.testing.assert_array_equal(s.level_array(0), kji)


@pytest.mark.parametrize("etype,np_type", [("MET_LONG", "<i4"), ("MET_ULONG", "<u4")])
def test_metaimage_long_is_four_bytes(tmp_path, etype, np_type):
    """MET_LONG and MET_ULONG are MetaIO's 4-byte integers (VTK's reader would type them 8-byte):
    values past 16 bits come back exactly, in big-endian files too."""
    kji = np.random.default_rng(22).integers(0, 1_000_000, size=(3, 4, 5)).astype(np_type)
    (tmp_path / "v.raw").write_bytes(kji.astype(np_type.replace("<", ">")).tobytes())
    (tmp_path / "v.mhd").write_text(f"NDims = 3\nDimSize = 5 4 3\nElementType = {etype}\n"
                                    "BinaryDataByteOrderMSB = True\nElementDataFile = v.raw\n")
    s = prefilter(tmp_path / "v.mhd", tmp_path / "v.gvx")
    np.testing.assert_array_equal(s.level_array(0), kji.astype(np.float32))


def test_openvdb_default_grid_is_the_first_float_or_double_by_name(tmp_path):
    """Without --vdb-grid the grid taken is the float or double one whose name sorts first, as
    OpenVDB lists a file's grids: gvx-vdb-testgen writes density, dens64, labels, affine, tiles
    in that order, and "affine" is taken."""
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    s = prefilter(tmp_path / "g.vdb", tmp_path / "g.gvx")
    assert s.meta["description"] == "affine" and s.dims == (5, 4, 4)


def test_openvdb_affine_transform_and_negative_index_bounds(tmp_path):
    """The "affine" grid of gvx-vdb-testgen: every index bound negative, a rotating, shearing,
    non-uniform affine map. The matrix is OpenVDB's world = (x, y, z, 1) * M, transposed, shifted
    to the active bbox minimum; voxels off the active set read as the value they hold (42 where
    set off with it), untouched ones as the background."""
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    s = prefilter(tmp_path / "g.vdb", tmp_path / "g.gvx", "--vdb-grid", "affine")
    lo, hi = np.array([-7, -5, -9]), np.array([-3, -2, -6])
    assert s.dims == tuple(int(v) for v in hi - lo + 1)
    want = np.full(tuple((hi - lo + 1)[::-1]), 1.5, np.float32)
    for x in range(lo[0], hi[0] + 1):
        for y in range(lo[1], hi[1] + 1):
            for z in range(lo[2], hi[2] + 1):
                if (x + y + z) % 2 == 0:
                    want[z - lo[2], y - lo[1], x - lo[0]] = x - 2 * y + 0.5 * z
                elif (x - y) % 3 == 0:
                    want[z - lo[2], y - lo[1], x - lo[0]] = 42.0
    np.testing.assert_array_equal(s.level_array(0), want)
    vdb = np.array([[0.6, 0.3, 0.0, 0.0], [-0.2, 0.9, 0.1, 0.0], [0.05, -0.1, 1.7, 0.0],
                    [-12.0, 7.5, 101.0, 1.0]])
    world = lambda ijk: np.append(ijk, 1.0) @ vdb  # noqa: E731
    m = s.patient_matrix
    for ijk in ([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [4, 3, 3], [2, 1, 3]):
        np.testing.assert_allclose(m @ np.append(ijk, 1.0), world(lo + np.array(ijk)), atol=1e-9)


def test_openvdb_tiles_and_inactive_values(tmp_path):
    """The "tiles" grid: an active 8^3 tile is part of the bbox and reads as its value; an
    inactive tile inside the bbox reads as its own value (7), not the background (0), as
    OpenVDB's accessors and samplers read it; space no node covers reads as the background."""
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    s = prefilter(tmp_path / "g.vdb", tmp_path / "g.gvx", "--vdb-grid", "tiles")
    assert s.dims == (17, 8, 8)
    want = np.zeros((8, 8, 17), np.float32)  # [z + 8, y, x - 8]
    want[:, :, 0:8] = 2.5
    want[:, :, 8:16] = 7.0
    want[7, 7, 16] = 9.0
    np.testing.assert_array_equal(s.level_array(0), want)
    m = np.eye(4)
    m[:3, 3] = [8, 0, -8]
    np.testing.assert_allclose(s.patient_matrix, m)


# ------------------------------------------------------------------ raw


@pytest.mark.parametrize("dtype", ["uint8", "int16", "uint16", "float32"])
@pytest.mark.parametrize("order", ["little", "big"])
def test_raw_sidecar_matches_numpy(tmp_path, dtype, order):
    """Raw voxels with every sidecar key: byte order, a header skip, non-cubic dims, an oblique
    direction (columns are the voxel axes: a transposed matrix would differ), spacing, origin,
    and the copied fields. Level 0 equals numpy's reading of the same bytes; the matrix equals
    direction @ diag(spacing) with the origin as its last column. The sidecar is found as
    scan.json beside scan.raw."""
    rng = np.random.default_rng(41)
    kji = rng.integers(0, 250, size=(5, 7, 9))
    if dtype == "int16":
        kji = kji * 120 - 15000
    elif dtype == "uint16":
        kji = kji * 260 + 7
    kji = kji.astype(dtype)
    if dtype == "float32":
        kji = kji * np.float32(-0.37) + np.float32(1e-3)
    header = bytes(range(37))
    (tmp_path / "scan.raw").write_bytes(header + kji.astype(kji.dtype.newbyteorder("<" if order == "little" else ">")).tobytes())
    direction = oblique_affine(spacing=(1, 1, 1))[:3, :3]
    spacing, origin = [0.8, 1.3, 2.1], [-12.5, 33.0, 7.25]
    (tmp_path / "scan.json").write_text(json.dumps({
        "dims": [9, 7, 5], "dtype": dtype, "spacing": spacing, "origin": origin,
        "direction": [float(v) for v in direction.ravel()], "byte_order": order,
        "header_bytes": len(header), "modality": "MR", "description": "knee T1",
        "rescale": {"slope": 2.5, "intercept": -4}, "window": {"center": 90, "width": 60}}))
    s = prefilter(tmp_path / "scan.raw", tmp_path / "scan.gvx")
    assert s.dims == (9, 7, 5) and s.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(s.level_array(0), kji)
    want = np.eye(4)
    want[:3, :3] = direction @ np.diag(spacing)
    want[:3, 3] = origin
    np.testing.assert_allclose(s.patient_matrix, want, atol=1e-12)
    for ijk in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [8, 6, 4]):  # voxel centres, as documented
        np.testing.assert_allclose(s.patient_matrix @ np.append(ijk, 1.0),
                                   np.append(origin + direction @ (np.array(ijk) * spacing), 1.0))
    assert (s.meta["modality"], s.meta["description"]) == ("MR", "knee T1")
    assert (s.rescale_slope, s.rescale_intercept) == (2.5, -4.0)
    assert (s.window_center, s.window_width) == (90.0, 60.0)
