"""Bad input to the readers: each case must fail with a non-zero exit, a message that names the
file (or folder) and the problem, and leave nothing (no store, no temporary file) behind."""

import json
import os
import stat

import numpy as np
import pytest

from conftest import run, tool
from test_readers import pydicom_sample, series_geometry, write_series

nib = pytest.importorskip("nibabel")
pydicom = pytest.importorskip("pydicom")


def fails(tmp_path, src, *words, timeout=None):
    outdir = tmp_path / "out"
    outdir.mkdir(exist_ok=True)
    r = run([tool("gvx-prefilter"), src, "-o", outdir / "x.gvx", "--quiet"], check=False,
            timeout=timeout)
    assert r.returncode == 1, (r.returncode, r.stderr)  # an error exit, not a crash by signal
    msg = r.stderr
    for w in words:
        assert w.lower() in msg.lower(), msg
    assert os.listdir(outdir) == [], "output folder not empty"
    return msg


def dicom(tmp_path, n=6, step=(0, 0, 2.0), positions=None, **kw):
    pos, iop = series_geometry(n, step=step)
    if positions is not None:
        pos = positions
    px = [np.full((6, 5), k, np.int16) for k in range(len(pos))]
    return write_series(tmp_path / "dcm", pos, iop, px, **kw)


def test_dicom_mixed_series_lists_them_without_phi(tmp_path):
    paths = dicom(tmp_path, series_number=4, description="Doe AXIAL")
    for p in paths:
        os.rename(p, p.replace("img", "b_img"))
    dicom(tmp_path, series_number=7, description="CORONAL")
    msg = fails(tmp_path, tmp_path / "dcm", str(tmp_path / "dcm"), "mixed series", "series number 4",
                "series number 7", "CORONAL")
    assert "Doe" not in msg and "Jane" not in msg and "PID-12345" not in msg
    assert "1.2.826" not in msg  # no UIDs


def test_dicom_missing_slice(tmp_path):
    paths = dicom(tmp_path, n=7)
    os.remove(paths[3])
    fails(tmp_path, tmp_path / "dcm", "missing slice", "img002.dcm")


def test_dicom_varying_spacing(tmp_path):
    pos = [np.array([0, 0, z], float) for z in (0, 2, 4, 6, 7.1, 9.1)]
    dicom(tmp_path, positions=pos)
    fails(tmp_path, tmp_path / "dcm", "varying slice spacing", str(tmp_path / "dcm"))


def test_dicom_slow_drift_off_the_stack(tmp_path):
    """Gaps each within 0.1 % of the median can still add up: 60 gaps 0.0009 mm long, then 60
    as short, put the middle slice 0.054 mm off the even stack the matrix describes; it was
    read. Each slice is held to its place on the stack (0.02 mm), not each gap to the median."""
    gaps = [2.0009] * 60 + [1.9991] * 60
    pos = [np.array([0, 0, z]) for z in np.concatenate([[0.0], np.cumsum(gaps)])]
    dicom(tmp_path, positions=pos)
    fails(tmp_path, tmp_path / "dcm", "varying slice spacing", str(tmp_path / "dcm"))


def test_dicom_tilted_gantry(tmp_path):
    pos = [np.array([0, 0.5 * k, 2.0 * k], float) for k in range(6)]
    dicom(tmp_path, positions=pos)
    fails(tmp_path, tmp_path / "dcm", "tilted gantry", ".dcm")


def test_dicom_non_orthogonal_orientation(tmp_path):
    pos, _ = series_geometry(4)
    write_series(tmp_path / "dcm", pos, (1, 0, 0, 0.3, 0.95, 0), [np.zeros((6, 5))] * 4)
    fails(tmp_path, tmp_path / "dcm", "orthogonal", ".dcm")


def test_dicom_mixed_series_hint_names_series_option(tmp_path):
    paths = dicom(tmp_path, series_number=1)
    for p in paths:
        os.rename(p, p.replace("img", "a_img"))
    dicom(tmp_path, series_number=2)
    msg = fails(tmp_path, tmp_path / "dcm", "mixed series", "--series")
    assert "GVX_DICOM_SERIES" not in msg
    r = run([tool("gvx-prefilter"), tmp_path / "dcm", "-o", tmp_path / "s.gvx", "--quiet",
             "--series", "2"], check=False)
    assert r.returncode == 0, r.stderr


def test_dicom_one_slice_without_position(tmp_path):
    paths = dicom(tmp_path, n=6)
    ds = pydicom.dcmread(paths[3])
    del ds.ImagePositionPatient
    ds.save_as(paths[3])
    fails(tmp_path, tmp_path / "dcm", "img003.dcm", "ImagePositionPatient")


def test_dicom_several_files_without_positions(tmp_path):
    """Several files, none with ImagePositionPatient: nothing says their order, their head-foot
    direction or where they are. They were stacked in the folder's order along +normal from
    origin 0, so a feet-first series (positions falling with InstanceNumber) came out upside
    down. One file of several frames still stacks in frame order (test_pydicom_multiframe)."""
    paths = dicom(tmp_path, n=4, step=(0, 0, -2.0))
    for p in paths:
        ds = pydicom.dcmread(p)
        del ds.ImagePositionPatient
        ds.save_as(p)
    fails(tmp_path, tmp_path / "dcm", "dcm", "no ImagePositionPatient", "4 files")


def test_dicom_defaults_the_files_do_not_state_are_noted(tmp_path):
    """A series without PixelSpacing or ImageOrientationPatient is read with 1 mm pixels and
    axial slices, as before, but no longer silently: gvx-prefilter prints a note for each (with
    --quiet too) and the store's metadata keeps them ("notes"), so that a distance measured on
    it is not taken for millimetres. A series that states both has no notes."""
    from gvx_client.store import Store

    for drop, want in (((), []),
                       (("PixelSpacing", "ImageOrientationPatient"),
                        ["no PixelSpacing: 1 mm pixels assumed",
                         "no ImageOrientationPatient: axial slices assumed"])):
        src = tmp_path / f"dcm_{len(drop)}"
        paths = dicom(src, n=4)
        for p in paths:
            ds = pydicom.dcmread(p)
            for tag in drop:
                delattr(ds, tag)
            ds.save_as(p)
        out = tmp_path / f"x{len(drop)}.gvx"
        r = run([tool("gvx-prefilter"), src / "dcm", "-o", out, "--quiet"], check=False)
        assert r.returncode == 0, r.stderr
        notes = Store(str(out)).meta.get("notes", [])
        assert len(notes) == len(want), notes
        for n, w in zip(notes, want):
            assert n.startswith(w), notes
            assert f"gvx-prefilter: note: {n}" in r.stderr, r.stderr
        spacing = (1.0, 1.0) if drop else (0.6, 0.7)  # PixelSpacing is [row, column] = [dy, dx]
        m = Store(str(out)).patient_matrix
        assert np.allclose(np.linalg.norm(m[:3, :2], axis=0), spacing), m


def test_dicom_pixel_spacing_differs(tmp_path):
    paths = dicom(tmp_path, n=6)
    ds = pydicom.dcmread(paths[4])
    ds.PixelSpacing = [1.4, 1.2]
    ds.save_as(paths[4])
    fails(tmp_path, tmp_path / "dcm", "img004.dcm", "PixelSpacing differs")


def test_dicom_truncated_file(tmp_path):
    paths = dicom(tmp_path, n=5)
    size = os.path.getsize(paths[2])
    with open(paths[2], "r+b") as f:
        f.truncate(size - 20)
    fails(tmp_path, tmp_path / "dcm", "img002.dcm", "truncated")


@pytest.mark.parametrize("compress", [False, True])
def test_dicom_frame_count_beyond_the_pixel_data(tmp_path, compress):
    """NumberOfFrames = 10^8 in one 6x5 slice: vtk-dicom enumerates every frame when it reads
    the headers, which took minutes and gigabytes before the pixel data's length was compared
    with the frames. Each frame needs its bytes (native) or an 8-byte item (encapsulated)."""
    from pydicom.dataelem import RawDataElement
    from pydicom.tag import Tag

    paths = dicom(tmp_path, n=1, compress=compress)
    ds = pydicom.dcmread(paths[0])
    tag = Tag(0x0028, 0x0008)  # NumberOfFrames, IS, written as is
    ds[tag] = RawDataElement(tag, "IS", 10, b"100000000 ", 0, False, True)
    ds.save_as(paths[0])
    fails(tmp_path, tmp_path / "dcm", "img000.dcm", "100000000", "frames", timeout=120)


def test_dicom_command_element_in_a_file(tmp_path):
    """A command group element (0000,eeee) has no place in a file's data set (here
    ImagePositionPatient's group damaged to 0000): vtk-dicom's reader crashed (SIGSEGV) parsing
    it in any file but the series' first. Refused, with the file and the tag named."""
    paths = dicom(tmp_path, n=3)
    b = bytearray(open(paths[2], "rb").read())
    at = b.find(b"\x20\x00\x32\x00DS")  # (0020,0032) ImagePositionPatient, explicit VR
    b[at:at + 2] = b"\x00\x00"
    open(paths[2], "wb").write(bytes(b))
    fails(tmp_path, tmp_path / "dcm", "img002.dcm", "(0000,0032)", "command")


def test_library_crash_leaves_no_temporary_file(tmp_path):
    """A JPEG-LS file whose Basic Offset Table length is damaged makes GDCM assert (SIGABRT)
    while the store is being written: the crash may end the process, but the temporary file
    beside the output must go with it."""
    import struct

    b = bytearray(open(pydicom_sample("MR_small_jpeg_ls_lossless.dcm"), "rb").read())
    at = b.find(b"\xe0\x7f\x10\x00")  # (7FE0,0010) OB, undefined length, then the first item
    assert b[at + 12: at + 16] == b"\xfe\xff\x00\xe0"
    b[at + 16: at + 20] = struct.pack("<I", 0x7FFFFFF0)
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "x.dcm").write_bytes(bytes(b))
    (tmp_path / "out").mkdir()
    r = run([tool("gvx-prefilter"), tmp_path / "in", "-o", tmp_path / "out" / "x.gvx", "--quiet"],
            check=False)
    assert r.returncode != 0
    assert os.listdir(tmp_path / "out") == [], (r.returncode, r.stderr[-300:])


def test_output_folder_is_tried_before_the_input_is_read(tmp_path):
    """A missing output folder is named before the input is opened (reading a large DICOM
    folder can take minutes): here the input does not exist either, and the error is the
    output's. The probe it writes leaves nothing behind (fails() checks the folder is empty)."""
    r = run([tool("gvx-prefilter"), tmp_path / "no_such_scan.nii", "-o",
             tmp_path / "no_such_folder" / "x.gvx", "--quiet"], check=False)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert "no_such_folder/x.gvx: cannot create output: No such file or directory" in r.stderr, r.stderr
    assert "no_such_scan" not in r.stderr, r.stderr
    fails(tmp_path, tmp_path / "no_such_scan.nii", "no_such_scan")


# A .nii.gz from the reader fuzzing: truncated, with no NIfTI magic (so VTK took it for Analyze
# 7.5) and datatype -6426; vtkNIFTIImageReader crashed on it (SIGSEGV/SIGBUS) before any check.
_NIIGZ_VTK_CRASH = (
    "H4sIADtpLWsC/6WPa0SEYRSEZ+btoigbpShFq+hG2ShFn0oRG1FEJYooUhFFlKKIIooooogiKlFEsRTRjSKKKKKI"
    "Ioootsvun1ax9BzHzLn8mTrCLwyCEIiA0Fs/CYDtW/sth8NhHR06LcBlfc0/e7XYo//D5seP+xfnC6GAb/bPHL47"
    "Ty5fXL/maUvL8rpghCMKcbAjFVnIhYVSlKMKtWhECzrQjT4MYRQTmMYcFrGCDf9jFwc4xQXW7IdHvOAdhqGMYAwT"
    "mOcMZjOfRSxjBatZzya2spM9HOAwxzjJGc5ziWvcpIt7POYZL3nDez7xlW4GKUyRilWiUpSpHBWoRE5VqkYNala7"
    "utSrQY1oXFOaf4KWta4t7WhfJzrXlW71oGe9SSbE2Ey0iTdJJt04TJ4pAB800jU9UAIAAA==")


def test_nifti_without_its_magic_is_refused_before_vtk_reads_it(tmp_path):
    """A NIfTI file must start with a NIfTI-1 or NIfTI-2 header size and magic: the fuzzed file
    above crashed the pre-filter inside VTK, and a .nii whose magic is gone (an Analyze 7.5
    header) was read by VTK's Analyze rules."""
    import base64

    (tmp_path / "crash.nii.gz").write_bytes(base64.b64decode("".join(_NIIGZ_VTK_CRASH)))
    fails(tmp_path, tmp_path / "crash.nii.gz", "crash.nii.gz", "not a NIfTI-1 or NIfTI-2 file")
    img = nib.Nifti1Image(np.arange(60, dtype=np.int16).reshape(5, 4, 3), np.eye(4))
    nib.save(img, str(tmp_path / "a.nii"))
    b = bytearray((tmp_path / "a.nii").read_bytes())
    assert b[344:348] == b"n+1\0"
    b[344:348] = bytes(4)
    (tmp_path / "a.nii").write_bytes(bytes(b))
    fails(tmp_path, tmp_path / "a.nii", "a.nii", "not a NIfTI-1 or NIfTI-2 file")


def test_nifti_truncated(tmp_path):
    p = tmp_path / "t.nii"
    nib.save(nib.Nifti1Image(np.zeros((10, 10, 10), np.int16), np.eye(4)), p)
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) - 100)
    fails(tmp_path, p, "t.nii", "truncated")


def test_nifti_gz_truncated(tmp_path):
    p = tmp_path / "t.nii.gz"
    rng = np.random.default_rng(1)
    nib.save(nib.Nifti1Image(rng.integers(0, 100, (20, 20, 20)).astype(np.int16), np.eye(4)), p)
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) // 2)
    fails(tmp_path, p, "t.nii.gz", "truncated")


def test_nifti_unsupported_type(tmp_path):
    p = tmp_path / "c.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.complex64), np.eye(4)), p)
    fails(tmp_path, p, "c.nii", "unsupported data type")


def test_nifti_int32_out_of_range(tmp_path):
    p = tmp_path / "big.nii"
    a = np.zeros((4, 4, 4), np.int32)
    a[0, 0, 0] = 1 << 30
    nib.save(nib.Nifti1Image(a, np.eye(4)), p)
    fails(tmp_path, p, "big.nii", "unsupported data type")


def test_nifti_4d_unsupported(tmp_path):
    p = tmp_path / "t4.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4, 3), np.int16), np.eye(4)), p)
    fails(tmp_path, p, "t4.nii", "unsupported")


def test_metaimage_dims_disagree_with_file_size(tmp_path):
    np.zeros((5, 7, 9), np.uint8).tofile(tmp_path / "v.raw")
    (tmp_path / "v.mhd").write_text("NDims = 3\nDimSize = 9 7 6\nElementType = MET_UCHAR\n"
                                    "ElementDataFile = v.raw\n")
    fails(tmp_path, tmp_path / "v.mhd", "v.raw", "disagree")


def test_nrrd_dims_disagree_with_file_size(tmp_path):
    (tmp_path / "v.nrrd").write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4 4\n"
                                      b"encoding: raw\nendian: little\n\n" + bytes(4 * 4 * 4 * 2 + 10))
    fails(tmp_path, tmp_path / "v.nrrd", "v.nrrd", "disagree")


def test_nrrd_truncated(tmp_path):
    (tmp_path / "v.nrrd").write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4 4\n"
                                      b"encoding: raw\nendian: little\n\n" + bytes(100))
    fails(tmp_path, tmp_path / "v.nrrd", "v.nrrd", "truncated")


@pytest.mark.parametrize("detached", [False, True])
def test_nrrd_ascii_refused(tmp_path, detached):
    """VTK 9.1 reads ASCII NRRD wrongly (the header as numbers, rows skipped): refused."""
    text = "\n".join(" ".join(str(v) for v in range(k, k + 4)) for k in range(16)) + "\n"
    head = "NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4 4\nencoding: ascii\n"
    if detached:
        (tmp_path / "v.txt").write_text(text)
        (tmp_path / "v.nhdr").write_text(head + "data file: v.txt\n\n")
        fails(tmp_path, tmp_path / "v.nhdr", "v.nhdr", "ASCII NRRD is not supported", "raw")
    else:
        (tmp_path / "v.nrrd").write_text(head + "\n" + text)
        fails(tmp_path, tmp_path / "v.nrrd", "v.nrrd", "ASCII NRRD is not supported", "raw")



@pytest.mark.parametrize("value", ["False", "F", "0"])
def test_metaimage_ascii_refused(tmp_path, value):
    """BinaryData = False (MetaIO: the voxels are text) is refused, as ASCII NRRD is. It was read
    as raw bytes: one-digit MET_SHORT labels written 'd ' are two bytes a voxel, so the size
    check passed and the store held the characters' codes (8224 for '  ', 12576 for '1 ')."""
    labels = np.random.default_rng(25).integers(0, 10, size=4 * 4 * 4)
    (tmp_path / "v.txt").write_text("".join(f"{v} " for v in labels))  # 128 bytes = 64 x int16
    (tmp_path / "v.mhd").write_text("NDims = 3\nDimSize = 4 4 4\nElementType = MET_SHORT\n"
                                    f"BinaryData = {value}\nElementDataFile = v.txt\n")
    fails(tmp_path, tmp_path / "v.mhd", "v.mhd", "ASCII MetaImage is not supported", "binary")

NON_NUMERIC = {
    "nrrd_dimension": ("a.nrrd", "NRRD0004\ntype: short\ndimension: three\nsizes: 4 4 4\n"
                       "encoding: raw\nendian: little\n\n" + "\0" * 128, "dimension"),
    "nrrd_byte_skip": ("b.nrrd", "NRRD0004\ntype: short\ndimension: 3\nsizes: 40 4 4\n"
                       "encoding: raw\nendian: little\nbyte skip: abc\n\n" + "\0" * 1280, "byte skip"),
    "mhd_ndims": ("d.mhd", "NDims = x\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
                  "ElementDataFile = v.raw\n", "NDims"),
    "mhd_header_size": ("e.mhd", "NDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
                        "HeaderSize = auto\nElementDataFile = v.raw\n", "HeaderSize"),
    "mhd_channels": ("f.mhd", "NDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
                     "ElementNumberOfChannels = one\nElementDataFile = v.raw\n",
                     "ElementNumberOfChannels"),
}


@pytest.mark.parametrize("case", sorted(NON_NUMERIC))
def test_header_non_numeric_field(tmp_path, case):
    name, text, field = NON_NUMERIC[case]
    (tmp_path / "v.raw").write_bytes(bytes(64))
    (tmp_path / name).write_text(text)
    fails(tmp_path, tmp_path / name, name, field, "integer")


def nifti2_with_vox_offset(path, vox_offset):
    nib.save(nib.Nifti2Image(np.zeros((4, 4, 4), np.uint8), np.eye(4)), path)
    b = bytearray(path.read_bytes())
    b[168:176] = vox_offset.to_bytes(8, "little", signed=True)  # NIfTI-2 vox_offset, int64
    path.write_bytes(bytes(b))


def test_header_offset_past_the_end_of_any_file(tmp_path):
    """An offset near 2^63 (NRRD byte skip, MetaImage HeaderSize, NIfTI-2 vox_offset) is a
    truncated file: offset + voxel bytes overflowed int64 (an UndefinedBehaviorSanitizer abort;
    without it, 'disagree' with a negative byte count)."""
    big = 2**63 - 1
    (tmp_path / "v.raw").write_bytes(bytes(64))
    (tmp_path / "a.nrrd").write_bytes(b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\n"
                                      b"encoding: raw\nbyte skip: %d\n\n" % big + bytes(64))
    (tmp_path / "b.mhd").write_text("NDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
                                    f"HeaderSize = {big}\nElementDataFile = v.raw\n")
    nifti2_with_vox_offset(tmp_path / "c.nii", big)
    for name, named in (("a.nrrd", "a.nrrd"), ("b.mhd", "v.raw"), ("c.nii", "c.nii")):
        msg = fails(tmp_path, tmp_path / name, named, "truncated", "past the end of the file")
        assert "-922" not in msg, msg


@pytest.mark.parametrize("vox_offset, gz", [(100, False), (-40, False), (2**63 - 1, True)])
def test_nifti_data_offset_in_the_header_or_past_any_file(tmp_path, vox_offset, gz):
    """vox_offset must lie past the header (352 bytes in NIfTI-1, 544 in NIfTI-2) and within a
    file. 100 read the header's own bytes as voxels (exit 0); -40 with 40 voxel bytes missing
    matched the file size and failed later with 'read error'; 2^63 - 1 in a .nii.gz overflowed."""
    import gzip

    p = tmp_path / "o.nii"
    if gz:
        nifti2_with_vox_offset(p, vox_offset)
        (tmp_path / "o.nii.gz").write_bytes(gzip.compress(p.read_bytes()))
        p.unlink()
        p = tmp_path / "o.nii.gz"
    else:
        # The file holds exactly vox_offset + the voxel bytes, as an uncompressed .nii must:
        # 100 + 4x7x9 = 352 (the header alone), -40 + 4x4x27 = 392 (the header and 40 bytes).
        hdr = nib.Nifti1Header()
        hdr.set_data_shape((4, 7, 9) if vox_offset > 0 else (4, 4, 27))
        hdr.set_data_dtype(np.uint8)
        hdr["vox_offset"] = vox_offset
        p.write_bytes(hdr.binaryblock + bytes(4) + bytes(0 if vox_offset > 0 else 40))
    fails(tmp_path, p, p.name, f"vox_offset {vox_offset} ",
          "inside the header" if vox_offset < 352 else "past the end of any file")


@pytest.mark.parametrize("name, text", [
    ("n.nhdr", b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n"
               b"data file: v\0.raw\n\n"),
    ("m.mhd", b"NDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\nElementDataFile = v\0.raw\n"),
])
def test_header_with_a_nul_byte(tmp_path, name, text):
    """A NUL in a NRRD or MetaImage header line (a damaged header) is refused with the line's
    number. It cut the data file's name short: 'v' was read instead of 'v\\0.raw' (exit 0), and
    where no 'v' was there, the message ended at the NUL, the path without the problem."""
    (tmp_path / "v").write_bytes(bytes(64))
    (tmp_path / name).write_bytes(text)
    line = "line 6" if name.endswith("nhdr") else "line 4"
    fails(tmp_path, tmp_path / name, name, "NUL byte", line)


def compressed_mha(tmp_path):
    sitk = pytest.importorskip("SimpleITK")
    kji = np.random.default_rng(9).integers(-1000, 2000, size=(20, 30, 40)).astype(np.int16)
    sitk.WriteImage(sitk.GetImageFromArray(kji), str(tmp_path / "v.mha"), True)
    head, body = (tmp_path / "v.mha").read_bytes().split(b"ElementDataFile = LOCAL\n", 1)
    return head + b"ElementDataFile = LOCAL\n", body


def test_metaimage_compressed_truncated(tmp_path):
    head, body = compressed_mha(tmp_path)
    (tmp_path / "t.mha").write_bytes(head + body[: len(body) * 2 // 3])
    fails(tmp_path, tmp_path / "t.mha", "t.mha", "truncated")


def test_metaimage_compressed_damaged(tmp_path):
    head, body = compressed_mha(tmp_path)
    body = bytearray(body)
    body[len(body) // 2: len(body) // 2 + 64] = bytes(64)
    (tmp_path / "t.mha").write_bytes(head + bytes(body))
    fails(tmp_path, tmp_path / "t.mha", "t.mha", "damaged compressed voxel data")


def test_metaimage_compressed_without_size_refused(tmp_path):
    """MetaIO (VTK's and SimpleITK's) misreads such a file: refused, never a wrong image."""
    head, body = compressed_mha(tmp_path)
    head = b"".join(l for l in head.splitlines(True) if not l.startswith(b"CompressedDataSize"))
    (tmp_path / "t.mha").write_bytes(head + body)
    fails(tmp_path, tmp_path / "t.mha", "t.mha", "CompressedDataSize")


SINGULAR = {
    "raw_direction": ("v.raw", '{"dims": [12, 11, 5], "dtype": "uint16", '
                      '"direction": [1, 0, 0, 1, 0, 0, 0, 0, 1]}', "zero length"),
    "raw_coplanar": ("v.raw", '{"dims": [12, 11, 5], "dtype": "uint16", '
                     '"direction": [1, 0, 0.7071, 0, 1, 0.7071, 0, 0, 0]}', "one plane"),
    "mhd_spacing_zero": ("v.mhd", "NDims = 3\nDimSize = 12 11 5\nElementType = MET_USHORT\n"
                         "ElementSpacing = 0.5 0 1\nElementDataFile = d.raw\n", "zero length"),
    "nrrd_zero_direction": ("v.nhdr", "NRRD0004\ntype: ushort\ndimension: 3\nsizes: 12 11 5\n"
                            "encoding: raw\nendian: little\nspace: LPS\n"
                            "space directions: (0.5,0,0) (0,0,0) (0,0,1)\ndata file: d.raw\n\n",
                            "zero length"),
}


@pytest.mark.parametrize("case", sorted(SINGULAR))
def test_singular_geometry(tmp_path, case):
    """A voxel-to-patient matrix with a zero-length axis or axes in one plane is refused (the
    renderers invert it), with the file named."""
    name, header, why = SINGULAR[case]
    (tmp_path / "d.raw").write_bytes(bytes(12 * 11 * 5 * 2))
    (tmp_path / "v.raw").write_bytes(bytes(12 * 11 * 5 * 2))
    (tmp_path / (name + ".json" if name == "v.raw" else name)).write_text(header)
    fails(tmp_path, tmp_path / name, name, "singular geometry", why)


def test_nifti_singular_sform(tmp_path):
    img = nib.Nifti1Image(np.zeros((4, 4, 4), np.int16), None)
    img.set_qform(None, code=0)
    img.set_sform(np.diag([2.0, 0.0, 4.0, 1.0]), code=2)
    nib.save(img, tmp_path / "s.nii")
    fails(tmp_path, tmp_path / "s.nii", "s.nii", "singular geometry")


def test_nifti_negative_pixdim_without_sform(tmp_path):
    """nibabel takes |pixdim|, ITK keeps the sign: refused rather than guessed."""
    import struct

    img = nib.Nifti1Image(np.zeros((4, 4, 4), np.int16), None)
    img.set_sform(None, code=0)
    img.set_qform(np.diag([2.0, 3.0, 4.0, 1.0]), code=1)
    nib.save(img, tmp_path / "n.nii")
    b = bytearray((tmp_path / "n.nii").read_bytes())
    b[88:92] = struct.pack("<f", -3.0)  # pixdim[3]
    (tmp_path / "n.nii").write_bytes(bytes(b))
    fails(tmp_path, tmp_path / "n.nii", "n.nii", "pixdim[3]", "negative")


def test_nan_names_the_input(tmp_path):
    f = np.zeros((6, 5, 4), np.float32)
    f[3, 2, 3] = np.nan
    nib.save(nib.Nifti1Image(f, np.eye(4)), tmp_path / "nan.nii")
    fails(tmp_path, tmp_path / "nan.nii", "nan.nii: input contains NaN or infinite values at slice 3")
    raw = np.zeros((4, 5, 6), np.float32)  # k, j, i
    raw[2, 1, 1] = np.inf
    raw.tofile(tmp_path / "inf.raw")
    (tmp_path / "inf.raw.json").write_text('{"dims": [6, 5, 4], "dtype": "float32"}')
    fails(tmp_path, tmp_path / "inf.raw", "inf.raw: input contains NaN or infinite values at slice 2")


@pytest.mark.parametrize("header_bytes, words", [
    ("-5", ['"header_bytes" must be a whole number >= 0']),
    ("2.5", ['"header_bytes" must be a whole number >= 0']),
    ('"8"', ['"header_bytes" must be a whole number >= 0']),
    # 2^64 - 60: with the 60 voxel bytes the sum wrapped to 0, the size of an empty file.
    ("18446744073709551556", ["header_bytes 18446744073709551556", "more bytes than any file"]),
])
def test_raw_header_bytes_out_of_range(tmp_path, header_bytes, words):
    (tmp_path / "h.raw").write_bytes(b"" if header_bytes.startswith("184") else bytes(120))
    (tmp_path / "h.raw.json").write_text(
        '{"dims": [5, 4, 3], "dtype": "uint8", "header_bytes": %s}' % header_bytes)
    fails(tmp_path, tmp_path / "h.raw", "h.raw", *words)


@pytest.mark.parametrize("width", [0, -400])
def test_raw_window_without_a_positive_width(tmp_path, width):
    """A sidecar window of width 0 or less was stored as given; the renderers ignore such a
    window, so it is an error in the sidecar, named."""
    (tmp_path / "w.raw").write_bytes(bytes(60))
    (tmp_path / "w.raw.json").write_text(
        json.dumps({"dims": [5, 4, 3], "dtype": "uint8", "window": {"center": 40, "width": width}}))
    fails(tmp_path, tmp_path / "w.raw", "w.raw.json", '"window" needs a width > 0')


@pytest.mark.parametrize("key, value", [("spacing", [0.5, 0.5, 2.0, 3.0]), ("spacing", [0.5, 0.5]),
                                        ("origin", [1, 2, 3, 4]), ("origin", 5),
                                        ("direction", [1, 0, 0, 0, 1, 0, 0, 0, 1, 0])])
def test_raw_geometry_arrays_of_the_wrong_length(tmp_path, key, value):
    """spacing and origin are three numbers and direction nine: a fourth spacing (a 4-D
    pixdim copied over) is not silently dropped."""
    (tmp_path / "g.raw").write_bytes(bytes(60))
    (tmp_path / "g.raw.json").write_text(json.dumps({"dims": [5, 4, 3], "dtype": "uint8", key: value}))
    fails(tmp_path, tmp_path / "g.raw", "g.raw.json", f'"{key}" must')


def test_float64_beyond_float32(tmp_path):
    f = np.zeros((6, 5, 4))
    f[1, 1, 2] = 1e39
    nib.save(nib.Nifti1Image(f, np.eye(4)), tmp_path / "big.nii")
    msg = fails(tmp_path, tmp_path / "big.nii", "big.nii", "1e+39", "slice 2", "overflows float32")
    assert "NaN" not in msg


def test_vdb_unsupported_grid_type(tmp_path):
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    outdir = tmp_path / "out"
    outdir.mkdir()
    r = run([tool("gvx-prefilter"), tmp_path / "g.vdb", "-o", outdir / "x.gvx", "--vdb-grid", "labels"],
            check=False)
    assert r.returncode != 0 and "g.vdb" in r.stderr and "unsupported data type" in r.stderr
    assert os.listdir(outdir) == []


def test_vdb_double_beyond_float32(tmp_path):
    """A double grid's value beyond the float32 range is refused as float64 NIfTI's is, naming
    the value, not as a NaN or infinity (converting it to float was undefined behaviour)."""
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    outdir = tmp_path / "out"
    outdir.mkdir()
    r = run([tool("gvx-prefilter"), tmp_path / "g.vdb", "-o", outdir / "x.gvx", "--vdb-grid", "big64",
             "--quiet"], check=False)
    assert r.returncode == 1, r.stderr
    for w in ("g.vdb", "1e+300", "slice 0", "overflows float32"):
        assert w in r.stderr
    assert "NaN" not in r.stderr and os.listdir(outdir) == []


def test_vdb_truncated(tmp_path):
    run([tool("gvx-vdb-testgen"), tmp_path / "g.vdb"])
    with open(tmp_path / "g.vdb", "r+b") as f:
        f.truncate(os.path.getsize(tmp_path / "g.vdb") // 2)
    fails(tmp_path, tmp_path / "g.vdb", "g.vdb", "truncated")


def test_metaimage_header_size_minus_one_short_file(tmp_path):
    (tmp_path / "v.raw").write_bytes(bytes(6 * 5 * 3 * 2))
    (tmp_path / "v.mhd").write_text("NDims = 3\nDimSize = 6 5 4\nElementType = MET_SHORT\n"
                                    "HeaderSize = -1\nElementDataFile = v.raw\n")
    fails(tmp_path, tmp_path / "v.mhd", "v.raw", "truncated")


def test_metaimage_local_with_header_size_refused(tmp_path):
    """MetaIO would read the voxels from byte HeaderSize of the header file, inside its text."""
    head = b"NDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\nHeaderSize = 7\nElementDataFile = LOCAL\n"
    (tmp_path / "v.mha").write_bytes(head + bytes(64))
    fails(tmp_path, tmp_path / "v.mha", "v.mha", "HeaderSize = 7", "LOCAL")


def test_metaimage_compressed_long_refused(tmp_path):
    head, body = compressed_mha(tmp_path)
    head = head.replace(b"MET_SHORT", b"MET_LONG")
    (tmp_path / "t.mha").write_bytes(head + body)
    fails(tmp_path, tmp_path / "t.mha", "t.mha", "compressed MET_LONG")


def test_nifti_gz_whose_header_claims_more_than_it_holds(tmp_path):
    """A tiny .nii.gz whose dims ask for 54 TB is refused from its stream, before the image's
    memory is asked for (it used to end in std::bad_alloc, exit 134)."""
    import gzip

    hdr = nib.Nifti1Header()
    hdr.set_data_shape((30000, 30000, 30000))
    hdr.set_data_dtype(np.int16)
    hdr["vox_offset"] = 352
    (tmp_path / "h.nii.gz").write_bytes(gzip.compress(hdr.binaryblock + bytes(4) + bytes(1000)))
    fails(tmp_path, tmp_path / "h.nii.gz", "h.nii.gz", "disagree", "30000x30000x30000")


def test_nifti_gz_with_more_data_than_its_dims(tmp_path):
    p = tmp_path / "m.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.int16), np.eye(4)), p)
    import gzip

    (tmp_path / "m.nii.gz").write_bytes(gzip.compress(p.read_bytes() + bytes(10)))
    p.unlink()
    fails(tmp_path, tmp_path / "m.nii.gz", "m.nii.gz", "disagree")


FRACTIONAL_DIMS = {
    "raw": ("v.raw", '{"dims": [4.9, 4, 4], "dtype": "uint8"}', "dims"),
    "nrrd": ("v.nhdr", "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4.9 4 4\nencoding: raw\n"
             "data file: d.raw\n\n", "sizes"),
    "mhd": ("v.mhd", "NDims = 3\nDimSize = 4.9 4 4\nElementType = MET_UCHAR\nElementDataFile = d.raw\n",
            "DimSize"),
}


@pytest.mark.parametrize("case", sorted(FRACTIONAL_DIMS))
def test_fractional_dims_refused(tmp_path, case):
    """4.9 is not a size: refused, not read as 4."""
    name, text, field = FRACTIONAL_DIMS[case]
    if case == "raw":
        (tmp_path / name).write_bytes(bytes(64))
        (tmp_path / (name + ".json")).write_text(text)
    else:
        (tmp_path / "d.raw").write_bytes(bytes(64))
        (tmp_path / name).write_text(text)
    fails(tmp_path, tmp_path / name, name, field)


def test_output_that_is_not_a_regular_file_is_refused(tmp_path):
    """-o naming a FIFO (or a device: /dev/null run as root) was replaced by the store, and a
    folder failed at the rename after the whole pre-filter; both are refused before reading."""
    raw = tmp_path / "s.raw"
    raw.write_bytes(bytes(range(64)))
    (tmp_path / "s.raw.json").write_text('{"dims": [4, 4, 4], "dtype": "uint8"}')
    os.mkfifo(tmp_path / "f.gvx")
    (tmp_path / "d.gvx").mkdir()
    for out, why in ((tmp_path / "f.gvx", "not a regular file"), (tmp_path / "d.gvx", "is a folder")):
        r = run([tool("gvx-prefilter"), raw, "-o", out, "--quiet"], check=False)
        assert r.returncode == 2 and why in r.stderr, (r.returncode, r.stderr)
    assert stat.S_ISFIFO(os.stat(tmp_path / "f.gvx").st_mode)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["d.gvx", "f.gvx", "s.raw", "s.raw.json"]


def test_output_that_is_the_input_is_refused(tmp_path):
    """-o naming the scan itself (or its raw sidecar) would replace it by the store."""
    raw = tmp_path / "s.raw"
    raw.write_bytes(bytes(range(64)))
    (tmp_path / "s.raw.json").write_text('{"dims": [4, 4, 4], "dtype": "uint8"}')
    for out in (raw, tmp_path / "." / "s.raw", tmp_path / "s.raw.json"):
        r = run([tool("gvx-prefilter"), raw, "-o", out, "--quiet"], check=False)
        assert r.returncode == 2 and "is the input" in r.stderr, (r.returncode, r.stderr)
    assert raw.read_bytes() == bytes(range(64))
    assert sorted(f.name for f in tmp_path.iterdir()) == ["s.raw", "s.raw.json"]


def test_output_that_is_any_file_of_the_input_is_refused(tmp_path):
    """-o naming a file that the scan is read from, other than INPUT and INPUT.json, used to
    replace it by the store (exit 0): the stem sidecar (s.raw -> s.json), a NRRD or MetaImage
    header's detached data file, a slice of the DICOM folder (named through the folder, a .dcm,
    a hard link or a symbolic link), or a new file in that folder. Refused with exit 2, every
    file as it was."""
    (tmp_path / "s.raw").write_bytes(bytes(range(64)))
    (tmp_path / "s.json").write_text('{"dims": [4, 4, 4], "dtype": "uint8"}')
    (tmp_path / "n.bin").write_bytes(bytes(range(64)))
    (tmp_path / "n.nhdr").write_text("NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\n"
                                     "encoding: raw\ndata file: n.bin\n\n")
    (tmp_path / "m.bin").write_bytes(bytes(range(64)))
    (tmp_path / "m.mhd").write_text("NDims = 3\nDimSize = 4 4 4\nElementType = MET_UCHAR\n"
                                    "ElementDataFile = m.bin\n")
    paths = dicom(tmp_path)
    (tmp_path / "sub").mkdir()
    os.link(paths[4], tmp_path / "sub" / "hard.gvx")
    os.symlink(paths[1], tmp_path / "sub" / "soft.gvx")
    dcm = tmp_path / "dcm"
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    for src, out in ((tmp_path / "s.raw", tmp_path / "s.json"),
                     (tmp_path / "s.raw", tmp_path / "sub" / ".." / "s.json"),
                     (tmp_path / "n.nhdr", tmp_path / "n.bin"),
                     (tmp_path / "m.mhd", tmp_path / "m.bin"),
                     (dcm, paths[2]),
                     (dcm, dcm / ".." / "dcm" / "img000.dcm"),
                     (paths[0], paths[3]),
                     (dcm, tmp_path / "sub" / "hard.gvx"),
                     (dcm, tmp_path / "sub" / "soft.gvx"),
                     # a new store inside the DICOM folder: the next run over it would parse it
                     (dcm, dcm / "new.gvx"),
                     (paths[0], tmp_path / "sub" / ".." / "dcm" / "new.gvx")):
        r = run([tool("gvx-prefilter"), src, "-o", out, "--quiet"], check=False)
        assert r.returncode == 2, (src, out, r.returncode, r.stderr)
        assert "input" in r.stderr.splitlines()[0], (src, out, r.stderr)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.rglob(".*")) == []  # no temporary left
