"""gvx-snap's benchmark flag: --repeat renders the converged view again and --stats reports the
median of those warm frames, without changing the image it writes."""

import json
import os
import stat

import numpy as np
import pytest
from PIL import Image

from conftest import phantom_store, psnr, run, signal_while_writing, store_geometry, tool


def snap(store, out, *args):
    p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", "96x64", "--stats", *args])
    return json.loads(p.stdout.strip().splitlines()[-1])


def test_repeat_reports_warm_frames_and_keeps_the_image(tmp_path):
    store = phantom_store(tmp_path, "ph", (40, 36, 44))
    plain = snap(store, tmp_path / "plain.png")
    again = snap(store, tmp_path / "again.png", "--repeat", "3")
    assert plain["converged"] and again["converged"]
    assert plain["repeats"] == 0 and plain["repeat_render_ms"] == 0
    assert again["repeats"] == 3 and again["repeat_render_ms"] > 0
    a = np.asarray(Image.open(tmp_path / "plain.png"))
    b = np.asarray(Image.open(tmp_path / "again.png"))
    assert a.shape == b.shape and np.array_equal(a, b)
    assert a[..., :3].max() > 0  # the phantom is in view


def test_negative_repeat_is_refused(tmp_path):
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    p = run([tool("gvx-snap"), store, "-o", tmp_path / "x.png", "--repeat", "-1"], check=False)
    assert p.returncode == 2
    assert "--repeat" in p.stderr
    assert not (tmp_path / "x.png").exists()


def test_clip_plane_and_box_match_the_reference(tmp_path):
    """--clip-plane (oblique) and --clip-box (patient mm), alone and together, on DVR and MIP:
    the converged octree image against the brute-force reference renderer with the same
    options (PSNR >= 40 dB), and each clip visibly changes the image."""
    store = phantom_store(tmp_path, "ph", (48, 40, 52))
    c, ext = store_geometry(store)
    n = np.array([0.5, 1.0, 0.3])
    plane = ["--clip-plane", ",".join(f"{v:.6f}" for v in [*n, n @ c + 0.05 * ext[1]])]
    lo, hi = c - ext * [0.3, 0.2, 0.35], c + ext * [0.25, 0.4, 0.3]
    box = ["--clip-box", ",".join(f"{v:.6f}" for v in [*lo, *hi])]
    for mode in (["--mode", "dvr"], ["--mode", "mip", "--window", "1500", "--level", "300"]):
        base = [*mode, "--quality", "4"]
        full = tmp_path / "full.png"
        snap(store, full, *base)
        for clip in (plane, box, plane + box):
            got, ref = tmp_path / "got.png", tmp_path / "ref.png"
            st = snap(store, got, *base, *clip)
            snap(store, ref, *base, *clip, "--reference")
            assert st["converged"]
            a = np.asarray(Image.open(got))[..., :3]
            b = np.asarray(Image.open(ref))[..., :3]
            assert psnr(a, b) >= 40.0, (mode, clip)
            f = np.asarray(Image.open(full))[..., :3]
            assert np.abs(a.astype(int) - f).max() > 50, (mode, clip)  # the clip shows
            assert a.max() > 0, (mode, clip)


def test_near_and_far_planes_match_the_reference(tmp_path):
    """--near and --far (mm in front of the eye) on the perspective anterior view, DVR: against
    the reference renderer with the same planes (PSNR >= 40 dB); each plane changes the image,
    and a near plane beyond the volume leaves nothing."""
    store = phantom_store(tmp_path, "ph", (48, 40, 52))
    c, ext = store_geometry(store)
    # NamedView's eye: radius / sin(15 deg) * 1.05 in front of the centre.
    dist = 0.5 * np.linalg.norm(ext) / np.sin(np.radians(15)) * 1.05
    base = ["--quality", "4"]
    full = tmp_path / "full.png"
    snap(store, full, *base)
    f = np.asarray(Image.open(full))[..., :3]
    for planes in (["--near", f"{dist - 0.05 * ext[1]:.3f}"], ["--far", f"{dist + 0.1 * ext[1]:.3f}"],
                   ["--near", f"{dist - 0.3 * ext[1]:.3f}", "--far", f"{dist + 0.2 * ext[1]:.3f}"]):
        got, ref = tmp_path / "got.png", tmp_path / "ref.png"
        assert snap(store, got, *base, *planes)["converged"]
        snap(store, ref, *base, *planes, "--reference")
        a = np.asarray(Image.open(got))[..., :3]
        b = np.asarray(Image.open(ref))[..., :3]
        assert psnr(a, b) >= 40.0, planes
        assert np.abs(a.astype(int) - f).max() > 50, planes
        assert a.max() > 0, planes
    empty = tmp_path / "empty.png"
    snap(store, empty, *base, "--near", f"{dist + ext.max():.3f}")
    assert np.asarray(Image.open(empty))[..., :3].max() == 0


def test_bad_clip_options_are_refused(tmp_path):
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for opt in (["--clip-plane", "0,0,0,5"], ["--clip-plane", "1,0,0"], ["--clip-box", "1,2,3"],
                ["--clip-box", "0,0,0,1,1,nan"], ["--clip-plane", "1,0,0,inf"], ["--near", "-5"],
                ["--far", "0"], ["--near", "12mm"], ["--near", "50", "--far", "40"]):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", *opt], check=False)
        assert p.returncode == 2, opt
        assert opt[0] in p.stderr, opt
        assert not out.exists(), opt


def test_bad_view_options_are_refused(tmp_path):
    """Views that cannot be rendered, and numbers that are not numbers, exit 2 with the reason
    and no file, at once: a camera whose eye is its centre or whose up lies along the view used
    to hang the marcher on NaN rays."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for opt, why in ((["--camera", "0,0,0,0,0,0,0,0,1"], "eye equals"),
                     (["--camera", "0,-500,0,0,0,0,0,-1,0"], "parallel to the view"),
                     (["--camera", "0,-500,0,0,0,0,0,0,0"], "up is zero"),
                     (["--camera", "0,-500,0,0,0,0,0,0,1mm"], "--camera"),
                     (["--clip-plane", "0,0,1,5,6"], "--clip-plane"),
                     (["--quality", "0"], "quality"), (["--quality", "nan"], "--quality"),
                     (["--quality", "-1"], "quality"), (["--window", "-5", "--mode", "mip"], "--window"),
                     (["--window", "abc"], "--window"), (["--level", "40"], "--window"),
                     (["--iso", "x"], "--iso"), (["--slab", "-2", "--mode", "slice"], "slab"),
                     (["--cache-gb", "1e-x"], "--cache-gb"), (["--max-frames", "0"], "--max-frames"),
                     (["--repeat", "1.5"], "--repeat"),
                     # strtod alone took these as numbers: hexadecimal, leading space, words
                     (["--max-frames", "0x10"], "--max-frames"), (["--quality", " 2"], "--quality"),
                     (["--cache-gb", "infinity"], "--cache-gb"), (["--repeat", "0x1"], "--repeat"),
                     (["--camera", "0,-500,0,0,0,0,0,0, 1"], "--camera"),
                     (["--far", "1e31"], "--far")):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", *opt], check=False, timeout=60)
        assert p.returncode == 2, (opt, p.stderr)
        assert why in p.stderr, (opt, p.stderr)
        assert not out.exists(), opt


def test_cache_too_small_to_converge_still_writes_the_full_image(tmp_path):
    """A brick cache of a few slots cannot hold the view: gvx-snap still ends on full-size
    frames (coarser where the bricks do not fit), writes the image at the asked size, exits 3
    and says how many bricks the cache holds."""
    store = phantom_store(tmp_path, "ph", (64, 64, 64))
    out = tmp_path / "x.png"
    p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", "300x280",
             "--cache-gb", "0.00002", "--max-frames", "12"], check=False, timeout=120)
    assert p.returncode == 3, p.stderr
    assert "NOT converged" in p.stderr and "the brick cache holds" in p.stderr
    img = np.asarray(Image.open(out))
    assert img.shape[:2] == (280, 300)
    assert img[..., :3].max() > 0  # coarse, not empty


def test_size_must_be_exactly_w_x_h(tmp_path):
    """--size is two whole numbers and nothing else: trailing text, a sign or a third field
    used to be dropped by sscanf and the image rendered at whatever size came first."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for size in ("64x64junk", "64x64x", "64x+64", " 64x64", "64x64x2", "0x64", "64x0", "-5x10",
                 "8193x64", "64", "x64", "64.5x64", "4294967360x64"):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", size],
                check=False, timeout=60)
        assert p.returncode == 2, (size, p.stderr)
        assert "--size" in p.stderr, (size, p.stderr)
        assert not out.exists(), size


def test_window_zero_is_refused(tmp_path):
    """--window 0 is no window at all: it used to be taken as 'no --window given' and the image
    came out with the store's default window, silently."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for opt in (["--window", "0", "--mode", "mip"], ["--window", "0", "--level", "40"],
                ["--window", "-0", "--mode", "slice"]):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", *opt], check=False, timeout=60)
        assert p.returncode == 2, (opt, p.stderr)
        assert "--window" in p.stderr, (opt, p.stderr)
        assert not out.exists(), opt


def test_unknown_choices_name_the_option(tmp_path):
    """An unknown value of a choice option exits 2 with the option, the value and the choices."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for opt, choices in ((["--mode", "volume"], "dvr"), (["--slab-mode", "max"], "minip"),
                         (["--descent", "fast"], "paper"), (["--view", "front"], "anterior"),
                         (["--device", "gpu"], "cuda"), (["--preset", "bone"], "ct-bone")):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, *opt], check=False, timeout=60)
        assert p.returncode == 2, (opt, p.stderr)
        assert opt[0] in p.stderr and opt[1] in p.stderr and choices in p.stderr, (opt, p.stderr)
        assert not out.exists(), opt


def test_the_largest_cache_is_the_whole_store(tmp_path):
    """--cache-gb 4096, the most it takes, is more than the store needs: the cache holds every
    brick, as with 1, and the view converges. (A budget past what uint64 counts, which the byte
    count overflowed to a cache of 8 slots, is Renderer::Create's to saturate: renderer_test,
    ABudgetBeyondUint64HoldsEveryBrick.)"""
    store = phantom_store(tmp_path, "ph", (40, 36, 44))
    one = snap(store, tmp_path / "a.png", "--cache-gb", "1")
    most = snap(store, tmp_path / "b.png", "--cache-gb", "4096")
    assert one["converged"] and most["converged"]
    assert most["slots"] == one["slots"] > 8


def test_cache_gb_above_the_bound_is_refused(tmp_path):
    """--cache-gb had no upper bound: 1e300 was taken, and so was 40000 typed for 4.0000 (a
    budget of 40 TB the renderer then trimmed to the store without a word). It is held to
    (0, 4096], the bound of gvx-render's --cache-gb: beyond it, exit 2 with the option and the
    range, at once and with no file; 4096 itself renders (test_the_largest_cache_is_the_whole_
    store)."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for value in ("4096.5", "5000", "40000", "1e6", "1e300", "0", "-1"):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--cache-gb", value],
                check=False, timeout=60)
        assert p.returncode == 2, (value, p.stderr)
        assert "--cache-gb wants a number in (0, 4096]" in p.stderr, (value, p.stderr)
        assert not out.exists(), value


def test_bad_output_paths_are_refused_before_rendering(tmp_path):
    """-o and --depth in a folder that is not there, or -o with a name that says no format
    gvx-snap writes, exit at once with the option named and leave no file at all (a missing
    --depth folder used to be found after the image had been written)."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    out = tmp_path / "x.png"
    for args, why in (([ "-o", tmp_path / "no" / "x.png"], "-o"),
                      (["-o", tmp_path / "x.jpg"], ".png"), (["-o", tmp_path / "x"], ".png"),
                      (["-o", out, "--depth", tmp_path / "no" / "d.raw"], "--depth")):
        p = run([tool("gvx-snap"), store, *args, "--device", "cpu", "--size", "32x32"],
                check=False, timeout=60)
        assert p.returncode == 2, (args, p.stderr)
        assert why in p.stderr, (args, p.stderr)
        assert sorted(f.name for f in tmp_path.iterdir()) == ["ph.gvx", "ph.raw", "ph.raw.json"], args


def test_outputs_that_are_not_regular_files_are_kept(tmp_path):
    """-o or --depth naming a FIFO (or a device: -o /dev/null run as root) was replaced by the
    rename with a regular file after the render; refused at once, and left as it is."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    os.mkfifo(tmp_path / "f.png")
    for args in (["-o", tmp_path / "f.png"], ["-o", tmp_path / "x.png", "--depth", tmp_path / "f.png"]):
        p = run([tool("gvx-snap"), store, *args, "--device", "cpu", "--size", "32x32"],
                check=False, timeout=60)
        assert p.returncode == 2 and "not a regular file" in p.stderr, (args, p.stderr)
        assert stat.S_ISFIFO(os.stat(tmp_path / "f.png").st_mode)
        assert not (tmp_path / "x.png").exists()


def test_empty_clip_box_is_refused(tmp_path):
    """A --clip-box that misses the volume, or has no thickness, leaves nothing to draw: refused
    with the reason, not rendered as a black image."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    c, ext = store_geometry(store)
    far = c + 2 * ext
    for b in ([*far, *(far + 10)], [*c, *(c + [10, 0, 10])], [*(c - 5), *(c - 5)]):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu",
                 "--clip-box", ",".join(f"{v:.4f}" for v in b)], check=False, timeout=60)
        assert p.returncode == 2, (b, p.stderr)
        assert "--clip-box" in p.stderr and "empty" in p.stderr, (b, p.stderr)
        assert not out.exists(), b


def test_repeat_with_reference_is_refused(tmp_path):
    """--repeat times warm frames of the octree renderer; with --reference there are none, and
    the repeats used to be dropped without a word."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    out = tmp_path / "x.png"
    p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--reference", "--repeat", "2"],
            check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "--repeat" in p.stderr and "--reference" in p.stderr
    assert not out.exists()


def test_view_and_camera_together_are_refused(tmp_path):
    """--camera sets the whole camera; a --view beside it used to be dropped without a word
    (an unknown --view name too)."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for name in ("left", "nowhere"):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--view", name,
                 "--camera", "0,-500,0,0,0,0,0,0,1"], check=False, timeout=60)
        assert p.returncode == 2, (name, p.stderr)
        assert "--view" in p.stderr and "--camera" in p.stderr, (name, p.stderr)
        assert not out.exists(), name


def test_reference_too_big_for_memory_is_refused(tmp_path):
    """--reference holds the whole volume as doubles (8 bytes a voxel: 64 GiB for 2048^3).
    Where that does not fit it used to die of bad_alloc (abort, exit 134) or the OOM killer;
    now it exits 1 at once saying how much it needs. The memory is cut with an address-space
    limit here, below the 56 MiB of doubles this store needs and above what gvx-snap uses
    before it renders."""
    import resource
    import subprocess

    import pytest

    snap_tool = tool("gvx-snap")
    if "asan" in subprocess.run(["ldd", snap_tool], capture_output=True, text=True).stdout:
        pytest.skip("AddressSanitizer reserves more address space than any limit leaves")
    store = phantom_store(tmp_path, "ph", (192, 192, 192))
    out = tmp_path / "x.png"

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (40 << 20, resource.RLIM_INFINITY))

    p = subprocess.run([snap_tool, str(store), "-o", str(out), "--device", "cpu", "--size", "32x32",
                        "--reference"], capture_output=True, text=True, preexec_fn=limit, timeout=120)
    assert p.returncode == 1, (p.returncode, p.stderr)
    assert "--reference needs" in p.stderr and "GiB" in p.stderr, p.stderr
    assert not out.exists()


def test_help_lists_every_option_and_goes_to_stdout():
    """--help exits 0 with the usage on stdout (it went to stderr: `gvx-snap --help | less`
    showed nothing), names every option the parser takes (read from gvx_snap.cc) and the exit
    codes; every gvx-snap option README.md's tool table names is a real one."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    p = run([tool("gvx-snap"), "--help"], timeout=30)
    assert p.returncode == 0 and "usage: gvx-snap" in p.stdout
    source = (root / "server/tools/gvx_snap.cc").read_text()
    parsed = set(re.findall(r'a == "(-[-a-z]+)"', source))
    assert {"--size", "--camera", "--repeat", "--near"} <= parsed  # the pattern still matches
    for opt in parsed:
        assert re.search(rf"(?<![-\w]){re.escape(opt)}(?![-\w])", p.stdout), opt
    assert "exit: 0" in p.stdout and " 3 " in p.stdout
    readme = (root / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| `gvx-snap "))
    for opt in re.findall(r"(?<![-\w])(--?[a-z][-a-z]*)", row):
        assert opt in parsed, opt


def test_out_of_range_numbers_name_their_option(tmp_path):
    """A number out of its option's range exits 2 naming the option (the message used to be
    CheckView's 'quality must be > 0', which names no option), at once, with no file."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    for opt in (["--quality", "0"], ["--quality", "-1"], ["--slab", "-2", "--mode", "slice"],
                ["--window", "1e39", "--mode", "mip"], ["--level", "-1e39", "--window", "400"],
                ["--iso", "1e39", "--mode", "iso"], ["--slab", "1e39", "--mode", "slice"]):
        out = tmp_path / "x.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", *opt], check=False, timeout=60)
        assert p.returncode == 2, (opt, p.stderr)
        assert f"{opt[0]} must be" in p.stderr, (opt, p.stderr)
        assert not out.exists(), opt


def test_depth_onto_the_image_is_refused(tmp_path):
    """--depth naming the -o file used to overwrite the image with raw floats right after it
    was written, exit 0."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    out = tmp_path / "x.ppm"
    (tmp_path / "sub").mkdir()
    # The same file, also spelt another way (through "sub/..").
    for depth in (out, tmp_path / "sub" / ".." / "x.ppm"):
        p = run([tool("gvx-snap"), store, "-o", out, "--depth", depth, "--device", "cpu",
                 "--size", "32x32"], check=False, timeout=60)
        assert p.returncode == 2, (depth, p.stderr)
        assert "--depth" in p.stderr and "-o" in p.stderr, p.stderr
        assert not out.exists()


def test_missing_or_extra_arguments_say_which(tmp_path):
    """No STORE, no -o, or a second STORE: exit 2 with a first line that says which (it used
    to be the bare usage text)."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    out = tmp_path / "x.png"
    for args, why in (([ "-o", out], "no STORE"), ([store], "no -o"),
                      ([store, store, "-o", out], "one STORE only")):
        p = run([tool("gvx-snap"), *args, "--device", "cpu"], check=False, timeout=60)
        assert p.returncode == 2, (args, p.stderr)
        assert why in p.stderr.splitlines()[0], (args, p.stderr)
        assert not out.exists(), args


def test_second_clip_plane_is_refused(tmp_path):
    """The renderer has one clip plane: a second --clip-plane used to replace the first
    without a word, where the user meant two cuts."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    out = tmp_path / "x.png"
    p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--clip-plane", "1,0,0,0",
             "--clip-plane", "0,1,0,0"], check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "--clip-plane" in p.stderr and "one plane" in p.stderr, p.stderr
    assert not out.exists()


def test_options_the_mode_does_not_read_are_noted_and_change_nothing(tmp_path):
    """A --preset with --mode mip (or --window with DVR, --iso outside iso, ...) is rendered
    all the same, with a note on stderr naming the option and the mode; the image is the one
    without it. Options the mode reads get no note."""
    store = phantom_store(tmp_path, "ph", (32, 28, 36))
    cases = [
        (["--mode", "mip"], ["--preset", "ct-soft-tissue", "--iso", "100", "--no-shading"],
         ["--preset", "--iso", "--no-shading"]),
        (["--mode", "dvr"], ["--window", "400", "--level", "40", "--slab", "5"],
         ["--window/--level", "--slab"]),
        (["--mode", "slice"], ["--slab-mode", "minip"], ["--slab-mode"]),
    ]
    for mode, extra, named in cases:
        plain, noted = tmp_path / "plain.png", tmp_path / "noted.png"
        run([tool("gvx-snap"), store, "-o", plain, "--device", "cpu", "--size", "48x40", *mode])
        p = run([tool("gvx-snap"), store, "-o", noted, "--device", "cpu", "--size", "48x40",
                 *mode, *extra])
        notes = [ln for ln in p.stderr.splitlines() if "has no effect" in ln]
        assert len(notes) == len(named), (mode, p.stderr)
        for opt, ln in zip(named, notes):
            assert opt in ln and f"in {mode[1]} mode" in ln, (opt, ln)
        assert np.array_equal(np.asarray(Image.open(plain)), np.asarray(Image.open(noted))), mode
    used = run([tool("gvx-snap"), store, "-o", tmp_path / "u.png", "--device", "cpu", "--size",
                "48x40", "--mode", "slice", "--slab", "4", "--slab-mode", "minip", "--window",
                "400", "--level", "40"])
    assert "has no effect" not in used.stderr, used.stderr
    # A run refused later (--level without --window) prints its error, and no notes first.
    bad = run([tool("gvx-snap"), store, "-o", tmp_path / "b.png", "--mode", "mip", "--preset",
               "ct-bone", "--level", "40"], check=False)
    assert bad.returncode == 2 and "has no effect" not in bad.stderr, bad.stderr


def test_unreadable_bricks_are_named_as_the_reason_a_view_does_not_converge(tmp_path):
    """A store with a corrupt brick payload: MIP needs every brick, so the view cannot converge.
    gvx-snap said the cache was too small ("a larger --cache-gb") though the cache held every
    brick; it now says that bricks could not be read, and --stats counts them."""
    import struct

    store = phantom_store(tmp_path, "ph", (40, 40, 40), brick=32)
    data = bytearray(store.read_bytes())
    index_offset = struct.unpack_from("<Q", data, 48)[0]
    # The second half of the payloads (some bricks, not the header or the index) overwritten.
    mid = (512 + index_offset) // 2
    data[mid:index_offset] = b"\xff" * (index_offset - mid)
    bad = tmp_path / "bad.gvx"
    bad.write_bytes(bytes(data))
    args = ["--device", "cpu", "--size", "48x48", "--mode", "mip", "--max-frames", "20"]
    p = run([tool("gvx-snap"), bad, "-o", tmp_path / "x.png", *args], check=False)
    assert p.returncode == 3, p.stderr
    assert "could not be read" in p.stderr and "--cache-gb" not in p.stderr, p.stderr
    s = run([tool("gvx-snap"), bad, "-o", tmp_path / "y.png", "--stats", *args], check=False)
    assert s.returncode == 3, s.stderr
    stats = json.loads(s.stdout.strip().splitlines()[-1])
    assert not stats["converged"] and stats["failed_bricks"] >= 1, stats
    # The intact store converges and counts none.
    good = run([tool("gvx-snap"), store, "-o", tmp_path / "z.png", "--stats", *args])
    stats = json.loads(good.stdout.strip().splitlines()[-1])
    assert stats["converged"] and stats["failed_bricks"] == 0, stats


def test_iso_on_a_negative_rescale_slope_is_refused_for_the_reference_too(tmp_path):
    """Iso surfaces are found in stored units, which a negative slope turns around. The octree
    renderer refused them only once the renderer was made (exit 1, though nothing was wrong with
    the store), and --reference drew the volume's whole box as the surface and exited 0. Both
    are now refused up front as bad usage for this store, writing nothing."""
    dims = (30, 20, 9)
    z, y, x = np.meshgrid(*(np.arange(n) for n in dims[::-1]), indexing="ij")
    hu = np.where((x - 15) ** 2 + (y - 10) ** 2 + 4 * (z - 4) ** 2 < 36, 700, -1000)
    raw = tmp_path / "neg.raw"
    (-hu).astype("<i2").tofile(raw)  # stored = -HU: slope -1
    meta = {"dims": list(dims), "dtype": "int16", "spacing": [1, 1, 1], "origin": [0, 0, 0],
            "direction": [1, 0, 0, 0, 1, 0, 0, 0, 1], "byte_order": "little", "modality": "CT",
            "rescale": {"slope": -1, "intercept": 0}}
    (tmp_path / "neg.raw.json").write_text(json.dumps(meta))
    store = tmp_path / "neg.gvx"
    run([tool("gvx-prefilter"), raw, "-o", store, "--brick", "8", "--quiet"])
    for extra in ([], ["--reference"]):
        out = tmp_path / f"iso{len(extra)}.png"
        p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", "32x32",
                 "--mode", "iso", *extra], check=False)
        assert p.returncode == 2, (extra, p.returncode, p.stderr)
        assert "negative" in p.stderr and "slope" in p.stderr, (extra, p.stderr)
        assert not out.exists(), extra
    # The other modes of that store render.
    run([tool("gvx-snap"), store, "-o", tmp_path / "mip.png", "--device", "cpu", "--size", "32x32",
         "--mode", "mip"])


def test_store_notes_are_printed_once_before_the_render(tmp_path):
    """A DICOM series without PixelSpacing is stored with 1 mm pixels and a note saying so
    (gvx-prefilter); gvx-snap prints the store's notes on stderr as "gvx-snap: note:" lines,
    once and before the render (not per frame, nor per --repeat), and --stats carries them, so
    that the image's distances are not taken for millimetres. A store without notes gives none
    ("notes": [] in --stats)."""
    pytest.importorskip("pydicom")
    from gvx_client.store import Store
    from test_readers import series_without_pixel_spacing

    series_without_pixel_spacing(tmp_path / "dcm")
    noted = tmp_path / "nospacing.gvx"
    run([tool("gvx-prefilter"), tmp_path / "dcm", "-o", noted, "--quiet"])
    want = Store(str(noted)).meta.get("notes", [])
    assert len(want) == 1 and want[0].startswith("no PixelSpacing: 1 mm pixels assumed"), want
    plain = phantom_store(tmp_path, "ph", (24, 20, 28))
    base = ["--device", "cpu", "--size", "32x32", "--mode", "mip"]
    for store, notes in ((noted, want), (plain, [])):
        p = run([tool("gvx-snap"), store, "-o", tmp_path / "x.png", *base])
        lines = p.stderr.splitlines()
        assert [ln for ln in lines if "note:" in ln] == [f"gvx-snap: note: {n}" for n in notes], p.stderr
        summary = [i for i, ln in enumerate(lines) if "converged" in ln]
        assert summary and all(lines.index(f"gvx-snap: note: {n}") < summary[0] for n in notes), p.stderr
        p = run([tool("gvx-snap"), store, "-o", tmp_path / "x.png", *base, "--stats", "--repeat", "3"])
        assert [ln for ln in p.stderr.splitlines() if "note:" in ln] == \
            [f"gvx-snap: note: {n}" for n in notes], p.stderr
        st = json.loads(p.stdout.strip().splitlines()[-1])
        assert st["converged"] and st["repeats"] == 3 and st["notes"] == notes, st
        # An option the mode does not read is a warning, never one of the note lines.
        p = run([tool("gvx-snap"), store, "-o", tmp_path / "x.png", *base, "--preset", "ct-bone"])
        assert [ln for ln in p.stderr.splitlines() if "note:" in ln] == \
            [f"gvx-snap: note: {n}" for n in notes], p.stderr
        assert "gvx-snap: warning: --preset" in p.stderr, p.stderr


def test_outputs_onto_the_store_are_refused(tmp_path):
    """-o, --depth or the depth's .json naming the STORE (spelt another way, or a hard link)
    used to replace the store with the image or the raw depth after the render, exit 0."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    before = (tmp_path / "ph.gvx").read_bytes()
    (tmp_path / "sub").mkdir()
    os.link(store, tmp_path / "d.raw.json")
    os.link(store, tmp_path / "s.png")
    out = tmp_path / "x.png"
    for st, args in ((store, ["-o", out, "--depth", store]),
                     (store, ["-o", out, "--depth", tmp_path / "sub" / ".." / "ph.gvx"]),
                     (store, ["-o", out, "--depth", tmp_path / "d.raw"]),
                     (tmp_path / "s.png", ["-o", tmp_path / "s.png"])):
        p = run([tool("gvx-snap"), st, *args, "--device", "cpu", "--size", "32x32"],
                check=False, timeout=60)
        assert p.returncode == 2, (args, p.stderr)
        assert "STORE" in p.stderr, (args, p.stderr)
        assert (tmp_path / "ph.gvx").read_bytes() == before, args
        assert not out.exists(), args



def test_sigterm_while_the_image_is_written_leaves_no_temporary(tmp_path):
    """SIGTERM (a job killed by its scheduler) while the PNG was written left its temporary
    (.x.png.tmp-...) beside -o; it is removed, the process ends by the signal, and an earlier
    image under the name is kept as it was."""
    import signal

    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    out = tmp_path / "x.png"
    run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", "16x16"])
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    argv = [tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--size", "4096x4096",
            "--max-frames", "1"]
    assert signal_while_writing(argv, tmp_path, ".x.png.*", signal.SIGTERM, 120) == -signal.SIGTERM
    assert {f.name: f.read_bytes() for f in tmp_path.iterdir()} == before


def test_second_clip_box_is_refused(tmp_path):
    """A second --clip-box used to replace the first without a word, where the user meant the
    volume cut by both (as a second --clip-plane was, before it was refused)."""
    store = phantom_store(tmp_path, "ph", (24, 24, 24))
    c, ext = store_geometry(store)
    box = ",".join(f"{v:.4f}" for v in [*(c - ext / 4), *(c + ext / 4)])
    out = tmp_path / "x.png"
    p = run([tool("gvx-snap"), store, "-o", out, "--device", "cpu", "--clip-box", box,
             "--clip-box", box], check=False, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "--clip-box" in p.stderr and "one box" in p.stderr, p.stderr
    assert not out.exists()
