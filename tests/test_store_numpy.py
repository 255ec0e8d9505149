"""The pre-filter checked by an independent reader and a numpy brute force: the level-0 round
trip is exact, each level equals ``reduce2`` of the one below, ``gvx-inspect --extract`` equals
the same, and per-brick ranges and aprons are right; the max and min pyramids equal a numpy
max/min pool of level 0, bricks with their aprons, and ``--no-extremes`` writes a version-1
store with the mean only."""

import json
import os
import pickle
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import run, signal_while_writing, tool
from gvx_client.store import Store, crc32c, pool2, reduce2


def write_raw(path, arr, spacing=(0.7, 0.8, 1.5)):
    arr.tofile(path)
    side = {
        "dims": [int(arr.shape[2]), int(arr.shape[1]), int(arr.shape[0])],
        "dtype": {np.uint8: "uint8", np.int16: "int16", np.uint16: "uint16", np.float32: "float32"}[arr.dtype.type],
        "spacing": list(spacing),
        "origin": [10.0, -20.0, 30.0],
    }
    (path.parent / (path.name + ".json")).write_text(json.dumps(side))


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16, np.float32])
def test_levels_match_numpy(tmp_path, dtype):
    rng = np.random.default_rng(5)
    arr = rng.integers(0, 200, size=(19, 26, 41)).astype(dtype)
    if dtype == np.int16:
        arr -= 100
    if dtype == np.float32:
        arr = arr * np.float32(0.37)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    out = tmp_path / "v.gvx"
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", "8", "--quiet"])
    store = Store(str(out), verify=True)
    assert store.dims == (41, 26, 19)
    np.testing.assert_allclose(np.diag(store.patient_matrix)[:3], [0.7, 0.8, 1.5])
    np.testing.assert_allclose(store.patient_matrix[:3, 3], [10, -20, 30])
    level = arr
    for l in range(store.num_levels):
        got = store.level_array(l)
        assert got.shape == level.shape
        np.testing.assert_array_equal(got, level)
        # gvx-inspect --extract writes the same voxels.
        ext = tmp_path / f"l{l}.raw"
        run([tool("gvx-inspect"), out, "--extract", l, "-o", ext])
        np.testing.assert_array_equal(np.fromfile(ext, dtype=dtype).reshape(level.shape), level)
        level = reduce2(level)


def test_aprons_and_ranges(tmp_path):
    rng = np.random.default_rng(9)
    arr = rng.integers(0, 4000, size=(33, 30, 35)).astype(np.uint16)
    raw = tmp_path / "a.raw"
    write_raw(raw, arr)
    out = tmp_path / "a.gvx"
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", "16", "--codec", "none", "--quiet"])
    s = Store(str(out))
    n, a = s.brick_size, s.apron
    padded = np.pad(arr, a, mode="edge")
    for bz in range(s.levels[0].bricks[2]):
        for by in range(s.levels[0].bricks[1]):
            for bx in range(s.levels[0].bricks[0]):
                b = s.brick(0, bx, by, bz)
                # Stored voxel (i, j, k) is volume voxel (bx*n - a + i, ...), clamped.
                zi = np.clip(np.arange(bz * n - a, bz * n - a + s.side), 0, arr.shape[0] - 1)
                yi = np.clip(np.arange(by * n - a, by * n - a + s.side), 0, arr.shape[1] - 1)
                xi = np.clip(np.arange(bx * n - a, bx * n - a + s.side), 0, arr.shape[2] - 1)
                np.testing.assert_array_equal(b, arr[np.ix_(zi, yi, xi)])
                e = s.entry(0, bx, by, bz)
                assert e["min"] == b.min() and e["max"] == b.max()
    del padded
    # The root's range is the volume's range.
    root = s.entry(s.num_levels - 1, 0, 0, 0)
    assert root["min"] == arr.min() and root["max"] == arr.max()


def test_inspect_json_fields(tmp_path):
    arr = np.zeros((8, 9, 10), dtype=np.int16)
    arr[2:5, 3:6, 4:8] = 700
    raw = tmp_path / "c.raw"
    write_raw(raw, arr)
    out = tmp_path / "c.gvx"
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", "4", "--quiet"])
    j = json.loads(run([tool("gvx-inspect"), out, "--json"]).stdout)
    for key in ("dims", "spacing", "dtype", "levels", "brick_size", "patient_matrix", "brick_counts"):
        assert key in j
    assert j["dims"] == [10, 9, 8]
    assert j["dtype"] == "int16"
    assert len(j["patient_matrix"]) == 16
    assert j["brick_counts"]["constant"] > 0
    assert j["brick_counts"]["total"] == j["brick_counts"]["constant"] + j["brick_counts"]["stored"]
    assert j["levels"][0]["dims"] == [10, 9, 8]


def block_pool(a, f, op):
    """Level log2(f) of the max/min pyramid straight from level 0: the extreme over each
    f x f x f block of ``a`` [z, y, x], blocks clipped at the volume's edge."""
    pad = [(0, -(-n // f) * f - n) for n in a.shape]
    p = np.pad(a, pad, mode="edge")  # repeating an edge voxel leaves a max or min unchanged
    z, y, x = (n // f for n in p.shape)
    return op.reduce(op.reduce(op.reduce(p.reshape(z, f, y, f, x, f), axis=5), axis=3), axis=1)


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16, np.float32])
def test_extremes_pyramids_match_numpy_pool(tmp_path, dtype):
    rng = np.random.default_rng(11)
    arr = rng.integers(0, 250, size=(23, 30, 37)).astype(dtype)  # odd sizes on every axis
    if dtype == np.int16:
        arr -= 120
    if dtype == np.float32:
        arr = arr * np.float32(0.61)
    arr[5:17, 3:20, 4:30] = arr.flat[0]  # constant regions make constant bricks at coarse levels
    raw = tmp_path / "x.raw"
    write_raw(raw, arr)
    out = tmp_path / "x.gvx"
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", "4", "--quiet"])
    s = Store(str(out), verify=True)
    assert s.version == 2 and s.variants == 3
    assert s.variant_names == ("mean", "max", "min")
    assert s.index_count == 3 * s.bricks_per_variant
    assert s.meta["variants"] == ["mean", "max", "min"]
    n, a = s.brick_size, s.apron
    for name, op in (("max", np.maximum), ("min", np.minimum)):
        level = arr
        for l in range(s.num_levels):
            # Iterated 2x2x2 pools with the mean's edge rule equal one pool of 2^l blocks.
            np.testing.assert_array_equal(level, block_pool(arr, 2**l, op))
            np.testing.assert_array_equal(s.level_array(l, name), level)
            lv = s.levels[l]
            for bz in range(lv.bricks[2]):
                for by in range(lv.bricks[1]):
                    for bx in range(lv.bricks[0]):
                        b = s.brick(l, bx, by, bz, name)
                        zi = np.clip(np.arange(bz * n - a, bz * n - a + s.side), 0, lv.dims[2] - 1)
                        yi = np.clip(np.arange(by * n - a, by * n - a + s.side), 0, lv.dims[1] - 1)
                        xi = np.clip(np.arange(bx * n - a, bx * n - a + s.side), 0, lv.dims[0] - 1)
                        np.testing.assert_array_equal(b, level[np.ix_(zi, yi, xi)])  # aprons too
                        e = s.entry(l, bx, by, bz, name)
                        assert e["min"] <= b.min() and e["max"] >= b.max()
                        assert bool(e["flags"] & 1) == bool(b.min() == b.max())
                        if l == 0:  # level 0 is the mean's: the same entry, the same payload
                            assert e.tobytes() == s.entry(0, bx, by, bz).tobytes()
            ext = tmp_path / f"{name}{l}.raw"
            run([tool("gvx-inspect"), out, "--extract", l, "--variant", name, "-o", ext])
            np.testing.assert_array_equal(np.fromfile(ext, dtype=dtype).reshape(level.shape), level)
            level = pool2(level, op)
    # The max pyramid bounds the mean from above and the min from below, level by level.
    for l in range(1, s.num_levels):
        mean = s.level_array(l)
        assert (s.level_array(l, "max") >= mean).all() and (s.level_array(l, "min") <= mean).all()
    # Every root's range is the volume's range.
    for name in s.variant_names:
        root = s.entry(s.num_levels - 1, 0, 0, 0, name)
        assert root["min"] == arr.min() and root["max"] == arr.max()


def test_no_extremes_writes_version_1(tmp_path):
    rng = np.random.default_rng(3)
    arr = rng.integers(0, 4000, size=(17, 20, 22)).astype(np.uint16)
    raw = tmp_path / "m.raw"
    write_raw(raw, arr)
    with_x, without = tmp_path / "with.gvx", tmp_path / "without.gvx"
    run([tool("gvx-prefilter"), raw, "-o", with_x, "--brick", "8", "--quiet"])
    run([tool("gvx-prefilter"), raw, "-o", without, "--brick", "8", "--quiet", "--no-extremes"])
    s1, s2 = Store(str(without), verify=True), Store(str(with_x), verify=True)
    assert (s1.version, s1.variants, s1.variant_names) == (1, 1, ("mean",))
    assert s1.index_count == s1.bricks_per_variant == s2.bricks_per_variant
    raw_header = open(without, "rb").read(512)
    assert raw_header[264:508] == bytes(244)  # version 1: the reserved bytes stay zero
    for l in range(s1.num_levels):
        np.testing.assert_array_equal(s1.level_array(l), s2.level_array(l))
    with pytest.raises(KeyError):
        s1.brick(1, 0, 0, 0, "max")
    j = json.loads(run([tool("gvx-inspect"), without, "--json"]).stdout)
    assert j["version"] == 1 and j["variants"] == ["mean"] and "extreme_brick_counts" not in j
    j = json.loads(run([tool("gvx-inspect"), with_x, "--json"]).stdout)
    assert j["version"] == 2 and j["variants"] == ["mean", "max", "min"]
    x = j["extreme_brick_counts"]
    assert x["total"] == 2 * (s2.bricks_per_variant - np.prod(s2.levels[0].bricks))
    assert x["total"] == x["constant"] + x["stored"]
    bad = run([tool("gvx-inspect"), without, "--extract", "1", "--variant", "max", "-o",
               tmp_path / "no.raw"], check=False)
    assert bad.returncode == 1 and "no max pyramid" in bad.stderr


def test_verify_refuses_a_damaged_index_metadata_or_entry(tmp_path):
    """With verify=True the Python reader checks what the C++ reader checks on open: the index and
    metadata CRCs, and each entry's codec and payload extent (docs/brick-format.md, sections 4
    and 6)."""
    arr = np.random.default_rng(2).integers(0, 200, size=(12, 12, 12)).astype(np.uint16)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    good = tmp_path / "v.gvx"
    run([tool("gvx-prefilter"), raw, "-o", good, "--brick", "8", "--quiet"])
    s = Store(str(good), verify=True)
    # The mean pyramid's last brick (level 1: the level-0 entries must agree between variants,
    # which the reader checks with or without verify).
    top = s.bricks_per_variant - 1
    assert s.entries["flags"][top] & 1 == 0  # it has a payload

    def damaged(name, offset, value, fix_crcs=False):
        data = bytearray(good.read_bytes())
        data[offset : offset + len(value)] = value
        if fix_crcs:  # a consistent index with a bad entry: the index and header CRCs redone
            index = bytes(data[s.index_offset : s.index_offset + 32 * s.index_count])
            data[240:244] = struct.pack("<I", crc32c(index))
            data[508:512] = struct.pack("<I", crc32c(bytes(data[:508])))
        p = tmp_path / name
        p.write_bytes(bytes(data))
        Store(str(p))  # without verify it opens: the checks are verify's
        return p

    entry = s.index_offset + 32 * top
    cases = {
        "index.gvx": (entry + 24, b"\x01\x02\x03\x04", "brick index checksum"),  # its value
        # The first key's first letter: still valid JSON, so only the CRC can tell.
        "meta.gvx": (s.meta_offset + good.read_bytes()[s.meta_offset :].index(b'"') + 1, b"Q",
                     "metadata checksum"),
    }
    for name, (offset, value, message) in cases.items():
        with pytest.raises(ValueError, match=message):
            Store(str(damaged(name, offset, value)), verify=True)
    with pytest.raises(ValueError, match="unknown codec"):
        Store(str(damaged("codec.gvx", entry + 12, b"\x07", fix_crcs=True)), verify=True)
    past = struct.pack("<Q", s.index_offset - 8)  # the payload would run into the index
    with pytest.raises(ValueError, match="past the payload area"):
        Store(str(damaged("offset.gvx", entry, past, fix_crcs=True)), verify=True)


@pytest.mark.parametrize("args", [["--brick", "abc"], ["--brick", "3"], ["--brick", "16x"],
                                  ["--brick", "300"], ["--level", "0"], ["--level", "2.5"],
                                  ["--memory-gb", "lots"], ["--memory-gb", "0"], ["--threads", "-1"],
                                  ["--brick", " 16"], ["--brick", "0x10"], ["--threads", "0x2"],
                                  ["--memory-gb", "0x1p2"], ["--memory-gb", "infinity"],
                                  ["--memory-gb", "1e309"], ["--level", ""]])
def test_bad_option_values_are_usage_errors(tmp_path, args):
    """gvx-prefilter parses every number option whole, decimal and within its range: a bad value
    is a usage error (exit 2) naming the option, and nothing is written (atoi used to read "abc"
    as 0 and "16x" as 16; strtod then took " 16" and "0x10" as 16)."""
    arr = np.zeros((4, 4, 4), dtype=np.uint16)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    out = tmp_path / "v.gvx"
    r = run([tool("gvx-prefilter"), raw, "-o", out, "--quiet", *args], check=False)
    assert r.returncode == 2, (args, r.returncode, r.stderr)
    assert args[0] in r.stderr
    assert not out.exists()


@pytest.mark.parametrize("args", [["--seed", "abc"], ["--seed", "3x"], ["--seed", "-1"],
                                  ["--fov-mm", "0"], ["--fov-mm", "nan"], ["--fov-mm", "5mm"],
                                  ["--seed", " 5"], ["--seed", "0x10"], ["--seed", ""],
                                  ["--fov-mm", "0x1p8"], ["--fov-mm", "infinity"],
                                  ["--fov-mm", "1e309"], ["--fov-mm", " 300"],
                                  ["--fov-mm", "1e300"], ["--fov-mm", "1e-300"]])
def test_phantom_bad_option_values_are_usage_errors(tmp_path, args):
    """gvx-phantom parses --seed and --fov-mm whole and decimal (strtod alone took " 5" and
    "0x10"), --fov-mm from 0.001 to 1e6 mm (1e300 wrote "spacing": null, 1e-300 a spacing of
    0, both unreadable): a bad value exits 2 naming the option and writes nothing."""
    out = tmp_path / "p.raw"
    r = run([tool("gvx-phantom"), "--dims", "8,8,8", "--quiet", "-o", out, *args], check=False)
    assert r.returncode == 2 and args[0] in r.stderr, (args, r.returncode, r.stderr)
    assert not out.exists()


@pytest.mark.parametrize("dims", ["-5,4,4", "4,4,4junk", "4x,4,4", "4,4", "4,,4", "0,4,4",
                                  "4,4,5000000000", "4,4,1048577", " 4,4,4", "+4,4,4"])
def test_phantom_bad_dims_are_usage_errors(tmp_path, dims):
    """gvx-phantom parses --dims whole, each from 1 to 2^20 (what gvx-prefilter's raw reader
    takes): "-5,4,4" was read as 4294967291 wide and the run killed for memory, "4,4,4junk" and
    "4,4,5000000000" were taken as something else."""
    out = tmp_path / "p.raw"
    r = run([tool("gvx-phantom"), "--dims", dims, "--quiet", "-o", out], check=False, timeout=60)
    assert r.returncode == 2 and "--dims" in r.stderr, (dims, r.returncode, r.stderr)
    assert list(tmp_path.iterdir()) == []


def test_phantom_dims_at_the_bounds(tmp_path):
    out = tmp_path / "p.raw"
    run([tool("gvx-phantom"), "--dims", "1048576,1,1", "--quiet", "-o", out])
    assert out.stat().st_size == 1048576 * 2
    assert json.loads((tmp_path / "p.raw.json").read_text())["dims"] == [1048576, 1, 1]


def test_phantom_slices_larger_than_memory_are_refused(tmp_path):
    """A phantom whose slices cannot be held (2^20 x 2^20 uint16 is 2.2 TB a slice) exits 1 with
    a message and leaves nothing; an uncaught bad_alloc used to abort it (exit 134)."""
    out = tmp_path / "p.raw"
    r = run([tool("gvx-phantom"), "--dims", "1048576,1048576,4", "--quiet", "-o", out],
            check=False, timeout=60)
    assert r.returncode == 1 and "out of memory" in r.stderr and "1048576x1048576" in r.stderr, (
        r.returncode, r.stderr)
    assert list(tmp_path.iterdir()) == []


def test_prefilter_keeps_an_ignored_sighup_and_cleans_up_at_a_file_size_limit(tmp_path):
    """Started with SIGHUP ignored (as by nohup), gvx-prefilter keeps it ignored and finishes;
    stopped by the file-size limit (SIGXFSZ), it leaves no temporary file behind."""
    import resource
    import signal
    import subprocess

    arr = np.random.default_rng(3).integers(0, 4000, size=(128, 128, 128)).astype(np.uint16)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    out = tmp_path / "nohup.gvx"
    # Once the temporary file exists the handlers are in place (they are installed first). A
    # run that a busy machine let finish before this loop saw it is run again; the SIGHUP goes
    # to a stopped tool, so it reaches a live one.
    for _ in range(5):
        p = subprocess.Popen([tool("gvx-prefilter"), str(raw), "-o", str(out), "--quiet", "--brick",
                              "8", "--codec", "zstd", "--level", "19"],
                             preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
        deadline = time.monotonic() + 60
        while (not list(tmp_path.glob(".nohup.gvx.tmp-*")) and p.poll() is None
               and time.monotonic() < deadline):
            time.sleep(0.002)
        assert list(tmp_path.glob(".nohup.gvx.tmp-*")) or p.poll() is not None, "no temporary in 60 s"
        if p.poll() is None:
            os.kill(p.pid, signal.SIGSTOP)
            _, status = os.waitpid(p.pid, os.WUNTRACED)
            if os.WIFSTOPPED(status):
                p.send_signal(signal.SIGHUP)
                os.kill(p.pid, signal.SIGCONT)
                break
            p.returncode = os.waitstatus_to_exitcode(status)
        assert p.wait(timeout=120) == 0
        out.unlink()
    else:
        pytest.skip("gvx-prefilter finished before the SIGHUP could be sent, 5 times")
    assert p.wait(timeout=120) == 0
    assert Store(str(out)).dims == (128, 128, 128)

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    capped = tmp_path / "capped.gvx"
    r = subprocess.run([tool("gvx-prefilter"), str(raw), "-o", str(capped), "--quiet"],
                       preexec_fn=small_files, capture_output=True)
    assert r.returncode == -signal.SIGXFSZ, (r.returncode, r.stderr)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["nohup.gvx", "v.raw", "v.raw.json"]


def test_prefilter_failed_or_terminated_keeps_the_earlier_store(tmp_path):
    """An earlier store under -o is kept byte for byte when a run onto it fails: a write the
    file system refuses (the file-size limit with SIGXFSZ ignored, so that pwrite fails as on a
    full disk) exits 1 naming -o and the cause, and SIGTERM while the temporary is written
    ends the run by the signal; neither leaves a temporary beside it."""
    import resource
    import signal

    src = tmp_path / "in"
    src.mkdir()
    write_raw(src / "small.raw", np.arange(4096, dtype=np.uint16).reshape(16, 16, 16))
    arr = np.random.default_rng(4).integers(0, 4000, size=(128, 128, 128)).astype(np.uint16)
    write_raw(src / "big.raw", arr)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "s.gvx"
    run([tool("gvx-prefilter"), src / "small.raw", "-o", out, "--quiet"])
    before = out.read_bytes()

    def small_files_no_signal():
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    r = subprocess.run([tool("gvx-prefilter"), str(src / "big.raw"), "-o", str(out), "--quiet"],
                       preexec_fn=small_files_no_signal, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert f"gvx-prefilter: {out}: write failed: File too large" in r.stderr, r.stderr
    assert os.listdir(out_dir) == ["s.gvx"] and out.read_bytes() == before

    argv = [tool("gvx-prefilter"), src / "big.raw", "-o", out, "--quiet", "--brick", "8",
            "--codec", "zstd", "--level", "19"]
    assert signal_while_writing(argv, out_dir, ".s.gvx.tmp-*", signal.SIGTERM, 60) == -signal.SIGTERM
    assert os.listdir(out_dir) == ["s.gvx"] and out.read_bytes() == before


# Plants symbolic links at the temporary names a tool would take for this pid (formats of
# `pid` and `n`, the per-process counter), then execs the tool under the same pid.
PLANT_THEN_EXEC = """
import os, sys
folder, victim, patterns = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
for pattern in patterns:
    for n in range(4):
        name = os.path.join(folder, pattern.format(pid=os.getpid(), n=n))
        if not os.path.lexists(name):
            os.symlink(victim, name)
os.execv(sys.argv[4], sys.argv[4:])
"""


def test_writers_do_not_write_through_a_planted_temporary_name(tmp_path):
    """The temporaries beside the output (.NAME.gvx.tmp-PID of the store writer,
    .NAME.tmp-PID-N of AtomicFile) had predictable names and were opened without exclusive
    creation: a symbolic link planted there (by anyone who can write the folder, while the tool
    runs as root) was followed, its target truncated and given the store, and the link renamed
    onto -o. Two runs in separate pid namespaces (two containers writing one volume, each tool
    pid 1) shared one temporary the same way, and the first to commit had its store overwritten
    by the other. Now the names cannot be guessed and are created exclusively: the planted
    links and their target stay as they were, and the outputs are regular files."""
    write_raw(tmp_path / "v.raw", np.arange(4096, dtype=np.uint16).reshape(16, 16, 16))
    out = tmp_path / "o"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_text("not yours")

    def planted_run(patterns, argv):
        r = subprocess.run([sys.executable, "-c", PLANT_THEN_EXEC, str(out), str(victim),
                            ",".join(patterns), *[str(a) for a in argv]],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr

    planted_run([".s.gvx.tmp-{pid}"],
                [tool("gvx-prefilter"), tmp_path / "v.raw", "-o", out / "s.gvx", "--quiet"])
    planted_run([".p.raw.tmp-{pid}-{n}", ".p.raw.json.tmp-{pid}-{n}"],
                [tool("gvx-phantom"), "--dims", "8,8,8", "--quiet", "-o", out / "p.raw"])
    assert victim.read_text() == "not yours"
    for name in ("s.gvx", "p.raw", "p.raw.json"):
        assert (out / name).is_file() and not (out / name).is_symlink(), name
    assert Store(str(out / "s.gvx")).dims == (16, 16, 16)
    links = [p for p in out.iterdir() if p.is_symlink()]
    assert len(links) == 1 + 2 * 4 and all(os.readlink(p) == str(victim) for p in links)


def test_prefilter_progress_in_a_log_is_a_line_every_tenth(tmp_path):
    """With stderr a log file (not a terminal) gvx-prefilter drew no progress at all, so a long
    run under a scheduler showed nothing until its summary. It now writes a plain line at each
    tenth of the slices read, `gvx-prefilter: 30% (slice 12 of 40)`, ten lines however large
    the input and no carriage returns; --quiet leaves them out (the summary stays)."""
    write_raw(tmp_path / "v.raw", np.arange(16 * 16 * 40, dtype=np.uint16).reshape(40, 16, 16))
    for quiet in (False, True):
        log = tmp_path / "log.txt"
        with open(log, "w") as f:
            subprocess.run([tool("gvx-prefilter"), str(tmp_path / "v.raw"), "-o",
                            str(tmp_path / "v.gvx"), "--brick", "8"] + ["--quiet"] * quiet,
                           stderr=f, check=True, timeout=120)
        text = log.read_text()
        assert "\r" not in text, repr(text)
        lines = text.splitlines()
        progress = [ln for ln in lines if "% (slice" in ln]
        assert lines[-2].startswith("gvx-prefilter: 16x16x40 uint16 -> "), lines
        if quiet:
            assert progress == [] and len(lines) == 2, lines
            continue
        assert progress == [f"gvx-prefilter: {10 * k}% (slice {4 * k} of 40)" for k in range(1, 11)]
        assert lines[:10] == progress, lines


def on_a_terminal(argv, timeout=120):
    """Runs argv with its stderr on a pseudo-terminal (stdout discarded) and returns what it
    drew there, the terminal's \r\n turned back into \n; the exit status must be 0."""
    import pty
    import select

    master, slave = pty.openpty()
    try:
        p = subprocess.Popen([str(a) for a in argv], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=slave)
    finally:
        os.close(slave)
    out, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if not select.select([master], [], [], 1)[0]:
                continue
            try:
                b = os.read(master, 65536)
            except OSError:  # EIO: the child's end is closed
                break
            if not b:
                break
            out += b
    finally:
        os.close(master)
    assert p.wait(timeout=max(1, deadline - time.monotonic())) == 0, out
    return out.decode().replace("\r\n", "\n")


def test_prefilter_names_its_last_stage_in_a_log_and_on_a_terminal(tmp_path):
    """After the last slice gvx-prefilter still writes the brick index, fsyncs and renames
    (seconds on a GB-sized store), and its bar sat at 100% saying nothing meanwhile, as if
    hung. A log now has the line `gvx-prefilter: writing the index and syncing` after the ten
    progress lines and before the summary; on a terminal the bar's last redraw says the same
    after its 100%. --quiet shows neither (the summary stays)."""
    write_raw(tmp_path / "v.raw", np.arange(16 * 16 * 40, dtype=np.uint16).reshape(40, 16, 16))
    argv = [tool("gvx-prefilter"), tmp_path / "v.raw", "-o", tmp_path / "v.gvx", "--brick", "8"]
    r = subprocess.run([str(a) for a in argv], capture_output=True, text=True, check=True,
                       timeout=120)
    lines = r.stderr.splitlines()
    assert lines[10] == "gvx-prefilter: writing the index and syncing", lines
    assert lines[9] == "gvx-prefilter: 100% (slice 40 of 40)", lines
    assert lines[11].startswith("gvx-prefilter: 16x16x40 uint16 -> "), lines
    assert len(lines) == 13 and [ln for ln in lines if "syncing" in ln] == [lines[10]], lines

    drawn = on_a_terminal(argv)
    bar_line, rest = drawn.split("\n", 1)
    redraws = bar_line.split("\r")
    assert redraws[0] == "" and redraws[-2] == "  pre-filter [" + "#" * 25 + "] 100%", redraws
    assert redraws[-1] == "  pre-filter [" + "#" * 25 + "] 100%, writing the index and syncing"
    assert sum("syncing" in x for x in redraws) == 1, redraws
    assert rest.startswith("gvx-prefilter: 16x16x40 uint16 -> ") and "\r" not in rest, drawn
    assert "syncing" not in rest, drawn

    quiet = on_a_terminal(argv + ["--quiet"])
    assert quiet.startswith("gvx-prefilter: 16x16x40 uint16 -> ") and "\r" not in quiet, quiet
    assert "syncing" not in quiet and "pre-filter [" not in quiet, quiet


def test_phantom_progress_in_a_log_is_a_line_every_tenth(tmp_path):
    """gvx-phantom drew its percentage only on a terminal, so a `make run` or benchmark log
    showed nothing while a large phantom was generated. With stderr not a terminal it now
    writes what gvx-prefilter writes: a line when the slices generated first reach a new tenth
    (here 16 slices at a time, 200 slices, so each tenth once), then `gvx-phantom: syncing the
    volume to disk` before its `wrote` line; --quiet writes nothing at all."""
    out = tmp_path / "p.raw"
    r = subprocess.run([tool("gvx-phantom"), "--dims", "8,8,200", "-o", str(out)],
                       capture_output=True, text=True, check=True, timeout=120)
    assert "\r" not in r.stderr, repr(r.stderr)
    lines = r.stderr.splitlines()
    progress = [ln for ln in lines if "% (slice" in ln]
    assert lines[:10] == progress and len(lines) == 12, lines
    seen = []
    for ln in progress:
        pct, done = ln.removeprefix("gvx-phantom: ").removesuffix(" of 200)").split("% (slice ")
        seen.append((int(pct), int(done)))
    assert [pct for pct, _ in seen] == list(range(10, 101, 10)), lines
    assert all(pct == done * 10 // 200 * 10 for pct, done in seen), lines
    assert [d for _, d in seen] == sorted(set(d for _, d in seen)) and seen[-1][1] == 200, lines
    assert lines[10] == "gvx-phantom: syncing the volume to disk", lines
    assert lines[11] == f"gvx-phantom: wrote {out} (8x8x200 uint16) and {out}.json", lines

    r = subprocess.run([tool("gvx-phantom"), "--dims", "8,8,200", "--quiet", "-o", str(out)],
                       capture_output=True, text=True, check=True, timeout=120)
    assert r.stderr == "", r.stderr

    drawn = on_a_terminal([tool("gvx-phantom"), "--dims", "8,8,200", "-o", out])
    bar_line, rest = drawn.split("\n", 1)
    redraws = bar_line.split("\r")
    assert redraws[-2] == "  phantom [" + "#" * 25 + "] 100%", redraws
    assert redraws[-1] == "  phantom [" + "#" * 25 + "] 100%, syncing the volume to disk", redraws
    assert rest == f"gvx-phantom: wrote {out} (8x8x200 uint16) and {out}.json\n", drawn


def test_prefilter_output_that_is_a_symbolic_link_replaces_the_link(tmp_path):
    """-o naming a symbolic link to a file replaces the link itself by the new store (a
    regular file), as `mv` onto a link does; the file it pointed to, in another folder, is left
    byte for byte, and no temporary is made or left beside it. A link to a folder is refused
    as a folder is."""
    write_raw(tmp_path / "v.raw", np.arange(8 * 8 * 8, dtype=np.uint16).reshape(8, 8, 8))
    other = tmp_path / "other"
    other.mkdir()
    target = other / "earlier.gvx"
    target.write_bytes(b"an earlier file, not a store\n")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    link = out_dir / "v.gvx"
    link.symlink_to(target)
    run([tool("gvx-prefilter"), tmp_path / "v.raw", "-o", link, "--quiet"])
    assert not link.is_symlink() and link.is_file(), os.lstat(link)
    np.testing.assert_array_equal(Store(str(link), verify=True).level_array(0),
                                  np.arange(512, dtype=np.uint16).reshape(8, 8, 8))
    assert target.read_bytes() == b"an earlier file, not a store\n"
    assert os.listdir(other) == ["earlier.gvx"] and os.listdir(out_dir) == ["v.gvx"]

    (out_dir / "d.gvx").symlink_to(other)
    r = subprocess.run([tool("gvx-prefilter"), str(tmp_path / "v.raw"), "-o",
                        str(out_dir / "d.gvx"), "--quiet"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and f"{out_dir / 'd.gvx'}: is a folder" in r.stderr, r.stderr
    assert (out_dir / "d.gvx").is_symlink() and os.listdir(other) == ["earlier.gvx"]


def test_phantom_leaves_nothing_when_interrupted_or_over_the_file_size_limit(tmp_path):
    """gvx-phantom writes its raw volume to a hidden temporary: stopped by SIGINT or by the
    file-size limit (SIGXFSZ) it leaves neither the temporary nor a sidecar, and an earlier
    volume under the same name is kept as it was."""
    import resource
    import signal
    import subprocess

    out = tmp_path / "p.raw"
    run([tool("gvx-phantom"), "--dims", "8,8,8", "--quiet", "-o", out])
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}
    assert sorted(before) == ["p.raw", "p.raw.json"]

    def small_files():
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    r = subprocess.run([tool("gvx-phantom"), "--dims", "64,64,64", "--quiet", "-o", str(out)],
                       preexec_fn=small_files, capture_output=True)
    assert r.returncode == -signal.SIGXFSZ, (r.returncode, r.stderr)
    assert {f.name: f.read_bytes() for f in tmp_path.iterdir()} == before

    argv = [tool("gvx-phantom"), "--dims", "512,512,512", "--quiet", "-o", out]
    assert signal_while_writing(argv, tmp_path, ".p.raw.tmp-*", signal.SIGINT, 60) == -signal.SIGINT
    assert {f.name: f.read_bytes() for f in tmp_path.iterdir()} == before


def test_phantom_failed_write_keeps_the_earlier_volume_and_its_sidecar(tmp_path):
    """A gvx-phantom run whose volume cannot be written (the file-size limit with its signal
    ignored, so that write() fails as on a full disk) exits 1 naming the volume and the cause,
    and an earlier volume and sidecar under the same name are kept as they were. The sidecar
    used to be replaced before the volume was flushed, and removed when that failed: the
    earlier volume was left without one (and a signal during the flush left it with the new
    run's sidecar)."""
    import resource
    import signal
    import subprocess

    out = tmp_path / "p.raw"
    run([tool("gvx-phantom"), "--dims", "8,8,8", "--quiet", "-o", out])
    before = {f.name: f.read_bytes() for f in tmp_path.iterdir()}

    def small_files_no_signal():
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    r = subprocess.run([tool("gvx-phantom"), "--dims", "64,64,64", "--quiet", "-o", str(out)],
                       preexec_fn=small_files_no_signal, capture_output=True, text=True)
    assert r.returncode == 1, (r.returncode, r.stderr)
    assert f"{out}: write failed: File too large" in r.stderr, r.stderr
    assert {f.name: f.read_bytes() for f in tmp_path.iterdir()} == before


def test_phantom_output_onto_a_store_or_a_sidecar_is_refused(tmp_path):
    """-o naming an existing brick store (or a store under NAME.raw.json), or a .json (the
    sidecar of a volume beside it: v.raw.json, or v.json of v.raw) used to replace it by raw
    voxels, exit 0; a sidecar name that is a folder failed only after the whole volume was
    generated. All are refused (exit 2) before any work, every file as it was."""
    write_raw(tmp_path / "v.raw", np.zeros((4, 4, 4), dtype=np.uint16))
    (tmp_path / "v.json").write_text((tmp_path / "v.raw.json").read_text())
    store = tmp_path / "s.gvx"
    run([tool("gvx-prefilter"), tmp_path / "v.raw", "-o", store, "--quiet"])
    os.link(store, tmp_path / "t.raw.json")
    (tmp_path / "d.raw.json").mkdir()
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    for out, why in ((store, "brick store"), (tmp_path / "t.raw", "brick store"),
                     (tmp_path / "v.raw.json", ".json"), (tmp_path / "v.JSON", ".json"),
                     (tmp_path / "d.raw", "folder")):
        r = run([tool("gvx-phantom"), "--dims", "8,8,8", "--quiet", "-o", out], check=False)
        assert r.returncode == 2 and why in r.stderr.splitlines()[0], (out, r.returncode, r.stderr)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*before, "d.raw.json"])


def test_phantom_signal_between_sidecar_and_volume_renames_is_held(tmp_path):
    """A SIGTERM that comes once the new sidecar has replaced the earlier one is held until the
    volume is renamed too, and then ends the run: what is on disk is the earlier pair or the new
    one. It used to end the run between the two renames, leaving the new sidecar beside the
    earlier volume (which gvx-prefilter then refuses: the file size disagrees with the dims)."""
    import signal
    import subprocess

    out = tmp_path / "p.raw"
    side = tmp_path / "p.raw.json"
    run([tool("gvx-phantom"), "--dims", "8,8,8", "--quiet", "-o", out])
    earlier = side.stat().st_ino
    p = subprocess.Popen([tool("gvx-phantom"), "--dims", "384,384,384", "--quiet", "-o", str(out)])
    deadline = time.monotonic() + 120
    while p.poll() is None and time.monotonic() < deadline:
        try:
            if side.stat().st_ino != earlier:  # the new sidecar is in place
                p.send_signal(signal.SIGTERM)
                break
        except FileNotFoundError:
            pass
        time.sleep(0.0002)
    rc = p.wait(timeout=120)
    assert rc in (0, -signal.SIGTERM), rc
    dims = json.loads(side.read_text())["dims"]
    assert out.stat().st_size == dims[0] * dims[1] * dims[2] * 2, (dims, out.stat().st_size, rc)
    assert sorted(f.name for f in tmp_path.iterdir()) == ["p.raw", "p.raw.json"]


def test_memory_plan_counts_each_threads_brick_buffers(tmp_path):
    """--memory-gb bounds the worker threads' own brick buffers too (two bricks a thread, 137 MB
    at brick 256 float32): with many threads and big bricks the plan exceeds a small budget and
    the run is refused up front, while one thread fits."""
    arr = np.zeros((8, 8, 8), dtype=np.float32)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    out = tmp_path / "v.gvx"
    args = [tool("gvx-prefilter"), raw, "-o", out, "--quiet", "--brick", "256", "--memory-gb", "0.5"]
    r = run([*args, "--threads", "64"], check=False)
    assert r.returncode == 1 and "--memory-gb" in r.stderr and "--threads" in r.stderr, r.stderr
    assert not out.exists()
    run([*args, "--threads", "1"])
    assert Store(str(out)).dims == (8, 8, 8)


def test_memory_plan_refusal_quotes_the_budget_as_given(tmp_path):
    """The refusal quotes --memory-gb as it was given: 0.001 was printed as "0.00", a budget
    that seems to hold nothing."""
    arr = np.zeros((8, 8, 8), dtype=np.uint16)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    out = tmp_path / "v.gvx"
    r = run([tool("gvx-prefilter"), raw, "-o", out, "--quiet", "--brick", "256", "--threads", "1",
             "--memory-gb", "0.001"], check=False)
    assert r.returncode == 1 and "more than --memory-gb 0.001 " in r.stderr, r.stderr
    assert not out.exists()


def test_memory_plan_refusal_names_the_brick_index_where_it_is_the_cause(tmp_path):
    """At --brick 4 the brick index (32 bytes a brick and pyramid) is most of the plan: the
    refusal said "a smaller --brick", which makes it worse; it now names the index and a larger
    --brick. (A sparse 448^3 uint16 raw: the plan is refused before a voxel is read.)"""
    raw = tmp_path / "v.raw"
    with open(raw, "wb") as f:
        f.truncate(448 * 448 * 448 * 2)
    (tmp_path / "v.raw.json").write_text(json.dumps({"dims": [448, 448, 448], "dtype": "uint16",
                                                     "spacing": [1, 1, 1]}))
    out = tmp_path / "v.gvx"
    r = run([tool("gvx-prefilter"), raw, "-o", out, "--quiet", "--brick", "4", "--threads", "1",
             "--memory-gb", "0.05"], check=False)
    assert r.returncode == 1 and "a larger --brick" in r.stderr, r.stderr
    assert "brick index of --brick 4" in r.stderr and "smaller --brick" not in r.stderr, r.stderr
    assert not out.exists()


@pytest.mark.parametrize("level", ["x", "-1", "1.5", ""])
def test_inspect_extract_wants_a_level_number(tmp_path, level):
    """gvx-inspect --extract parses its level whole: "x" used to extract level 0 and "-1" to
    print the summary, both with exit 0."""
    arr = np.zeros((8, 8, 8), dtype=np.uint16)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    store = tmp_path / "v.gvx"
    run([tool("gvx-prefilter"), raw, "-o", store, "--quiet"])
    out = tmp_path / "l.raw"
    r = run([tool("gvx-inspect"), store, "--extract", level, "-o", out], check=False)
    assert r.returncode == 2 and "--extract" in r.stderr, (level, r.returncode, r.stderr)
    assert not out.exists()


def test_inspect_extract_onto_the_store_is_refused(tmp_path):
    """gvx-inspect --extract -o naming the STORE (spelt another way, or a hard link) used to
    replace the store with the level's raw voxels, exit 0."""
    arr = np.arange(8 * 8 * 8, dtype=np.uint16).reshape(8, 8, 8)
    raw = tmp_path / "v.raw"
    write_raw(raw, arr)
    store = tmp_path / "v.gvx"
    run([tool("gvx-prefilter"), raw, "-o", store, "--quiet"])
    before = store.read_bytes()
    (tmp_path / "sub").mkdir()
    os.link(store, tmp_path / "l.raw")
    for out in (store, tmp_path / "sub" / ".." / "v.gvx", tmp_path / "l.raw"):
        r = run([tool("gvx-inspect"), store, "--extract", "0", "-o", out], check=False)
        assert r.returncode == 2 and "STORE" in r.stderr, (out, r.returncode, r.stderr)
        assert store.read_bytes() == before, out
    assert sorted(f.name for f in tmp_path.iterdir()) == ["l.raw", "sub", "v.gvx", "v.raw",
                                                          "v.raw.json"]


def test_inspect_help_goes_to_stdout_and_usage_errors_say_which(tmp_path):
    """gvx-inspect --help printed the bare usage on stderr (`gvx-inspect --help | less` showed
    nothing); an unknown option, a missing value, a bad --variant, a second or no STORE gave
    the same bare usage, exit 2, without saying what was wrong."""
    p = run([tool("gvx-inspect"), "--help"])
    assert "usage: gvx-inspect" in p.stdout and "exit:" in p.stdout and "--verify" in p.stdout
    raw = tmp_path / "v.raw"
    write_raw(raw, np.zeros((8, 8, 8), dtype=np.uint16))
    store = tmp_path / "v.gvx"
    run([tool("gvx-prefilter"), raw, "-o", store, "--quiet"])
    out = tmp_path / "l.raw"
    for args, why in (([store, "--bogus"], "unknown option --bogus"),
                      ([store, "--extract"], "--extract needs a value"),
                      ([store, "--extract", "0", "-o"], "-o needs a value"),
                      ([store, "--extract", "0", "--variant", "avg", "-o", out], "--variant"),
                      ([store, store], "one STORE only"), (["--json"], "no STORE")):
        r = run([tool("gvx-inspect"), *args], check=False)
        assert r.returncode == 2 and why in r.stderr.splitlines()[0], (args, r.returncode, r.stderr)
        assert not out.exists(), args


def test_prefilter_and_phantom_help_go_to_stdout_and_usage_errors_say_which(tmp_path):
    """gvx-prefilter --help printed its usage on stderr (exit 0: `| less` showed nothing); a
    second INPUT, no INPUT or no -o gave the bare usage, and so did every usage error of
    gvx-phantom (an unknown option, a missing value, no --dims or -o), without saying what. A
    second -o, --brick, --dims or --seed replaced the first without a word (gvx-snap refuses a
    second --clip-box); it is refused."""
    for name in ("gvx-prefilter", "gvx-phantom"):
        p = run([tool(name), "--help"])
        assert p.stdout.startswith(f"usage: {name}") and p.stderr == "", (name, p.stderr)
    raw = tmp_path / "v.raw"
    write_raw(raw, np.zeros((4, 4, 4), dtype=np.uint16))
    out = tmp_path / "o.gvx"
    for name, args, why in (
            ("gvx-prefilter", [raw, raw, "-o", out], "one INPUT only"),
            ("gvx-prefilter", ["-o", out], "no INPUT"),
            ("gvx-prefilter", [raw], "no output"),
            ("gvx-prefilter", [raw, "-o", out, "--bogus"], "unknown option --bogus"),
            ("gvx-prefilter", [raw, "-o", out, "--brick"], "--brick needs a value"),
            ("gvx-phantom", ["--dims", "4,4,4", "-o", out, "--bogus"], "unknown option --bogus"),
            ("gvx-phantom", ["-o", out, "--dims"], "--dims needs a value"),
            ("gvx-phantom", ["--dims", "4,4,4", "-o"], "-o needs a value"),
            ("gvx-phantom", ["--dims", "4,4,4", "-o", out, "extra"], "unexpected argument 'extra'"),
            ("gvx-phantom", ["-o", out], "no --dims"),
            ("gvx-phantom", ["--dims", "4,4,4"], "no output"),
            ("gvx-prefilter", [raw, "-o", out, "--output", tmp_path / "p.gvx"], "given twice"),
            ("gvx-prefilter", [raw, "-o", out, "--brick", "8", "--brick", "16"], "--brick given twice"),
            ("gvx-phantom", ["--dims", "4,4,4", "--dims", "8,8,8", "-o", out], "--dims given twice"),
            ("gvx-phantom", ["--dims", "4,4,4", "--seed", "1", "--seed", "2", "-o", out],
             "--seed given twice"),
            ("gvx-phantom", ["--dims", "4,4,4", "-o", out, "-o", tmp_path / "p.raw"], "-o given twice")):
        r = run([tool(name), *args], check=False)
        assert r.returncode == 2 and why in r.stderr.splitlines()[0], (args, r.returncode, r.stderr)
        assert not out.exists(), args


def test_inspect_options_it_would_drop_are_refused(tmp_path):
    """--verify beside --extract verified nothing and --json beside --verify printed no JSON,
    both exit 0; --variant or -o without --extract were dropped without a word; --extract
    without -o on a store that does not open was exit 1, not bad usage."""
    raw = tmp_path / "v.raw"
    write_raw(raw, np.zeros((8, 8, 8), dtype=np.uint16))
    store = tmp_path / "v.gvx"
    run([tool("gvx-prefilter"), raw, "-o", store, "--quiet"])
    out = tmp_path / "l.raw"
    for args, why in (([store, "--verify", "--extract", "0", "-o", out], "one of"),
                      ([store, "--json", "--verify"], "one of"),
                      ([store, "--json", "--extract", "0", "-o", out], "one of"),
                      ([store, "-o", out], "-o goes with --extract"),
                      ([store, "--variant", "max"], "--variant goes with --extract"),
                      ([tmp_path / "none.gvx", "--extract", "0"], "needs -o")):
        r = run([tool("gvx-inspect"), *args], check=False)
        assert r.returncode == 2 and why in r.stderr, (args, r.returncode, r.stderr)
        assert not out.exists(), args


def test_memory_plan_counts_the_brick_index(tmp_path):
    """The writer holds the whole brick index until the commit (32 bytes an entry): at brick 4
    on a 1024^3 volume that is 1.8 GB with the max/min pyramids, which a 1 GiB budget refuses up
    front; without them (a third of it) the plan fits."""
    raw = tmp_path / "v.raw"
    with open(raw, "wb") as f:
        f.truncate(1024 ** 3)  # sparse: no disk used
    (tmp_path / "v.raw.json").write_text('{"dims": [1024, 1024, 1024], "dtype": "uint8"}')
    out = tmp_path / "v.gvx"
    r = run([tool("gvx-prefilter"), raw, "-o", out, "--quiet", "--brick", "4", "--memory-gb", "1",
             "--threads", "2"], check=False)
    assert r.returncode == 1 and "--memory-gb" in r.stderr, r.stderr
    assert sorted(f.name for f in tmp_path.iterdir()) == ["v.raw", "v.raw.json"]


# --- Damaged and crafted stores --------------------------------------------------------------
# Stores under a brick store's root are served to the network and read by gvx-inspect and the
# render node, so a crafted file must be a clear error in every reader: never a crash, a hang or
# an allocation of what a header (and a sparse file) claims.


def craft(good, path, header=(), meta=None, entries=None, payload=None, extend_to=None):
    """Writes `good` with changes to `path`, every CRC redone so that only the change is wrong:
    header fields (offset, struct format, value), new metadata bytes (put where the old ones
    were, meta_bytes updated), entries (index -> {field: value}) and payload bytes (offset,
    bytes). The level-0 entries are copied into the other variants as the format requires;
    `extend_to` makes the file that long (sparse)."""
    data = bytearray(Path(good).read_bytes())
    s = Store(str(good))
    if meta is not None:
        del data[s.meta_offset :]
        data += meta
        struct.pack_into("<Q", data, 72, len(meta))
    if payload is not None:
        offset, new = payload
        data[offset : offset + len(new)] = new
    if entries:
        e = s.entries.copy()
        for i, fields in entries.items():
            for k, v in fields.items():
                e[k][i] = v
        n0 = int(np.prod(s.levels[0].bricks))
        for v in range(1, s.variants):
            e[v * s.bricks_per_variant : v * s.bricks_per_variant + n0] = e[:n0]
        data[s.index_offset : s.index_offset + e.nbytes] = e.tobytes()
    for offset, fmt, value in header:
        struct.pack_into(fmt, data, offset, value)
    io, ic, mo, mb = struct.unpack_from("<4Q", data, 48)
    data[240:244] = struct.pack("<I", crc32c(bytes(data[io : io + 32 * ic])))
    data[244:248] = struct.pack("<I", crc32c(bytes(data[mo : mo + mb])))
    data[508:512] = struct.pack("<I", crc32c(bytes(data[:508])))
    Path(path).write_bytes(bytes(data))
    if extend_to is not None:
        os.truncate(path, extend_to(io, ic, mo, mb))
    return path


def python_store_error(path, verify, level0_brick=None):
    """Opens `path` with gvx_client.store (and reads a brick) in a child process; returns its
    outcome line. A child, so that a reader that loops forever fails the test (the timeout is a
    guard against a hang, not a measurement)."""
    code = (
        "import sys\n"
        "from gvx_client.store import Store\n"
        "try:\n"
        f"    s = Store({str(path)!r}, verify={verify})\n"
        f"    if {level0_brick!r} is not None: s.brick(0, *{level0_brick!r})\n"
        "    print('OPENED')\n"
        "except ValueError as e:\n"
        "    print('ValueError', e)\n"
        "except BaseException as e:\n"
        "    print('OTHER', type(e).__name__)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=120)
    return r.stdout.strip()


def small_store(tmp_path, codec="none"):
    arr = np.random.default_rng(4).integers(0, 3000, size=(20, 18, 24)).astype(np.uint16)
    raw = tmp_path / "c.raw"
    write_raw(raw, arr)
    good = tmp_path / f"good_{codec}.gvx"
    run([tool("gvx-prefilter"), raw, "-o", good, "--brick", "8", "--codec", codec, "--quiet"])
    return good


def stored_level0_brick(s, codec=None):
    """The index and (x, y, z) of the first level-0 brick with a payload (of `codec`)."""
    bx, by, bz = s.levels[0].bricks
    for i in range(bx * by * bz):
        e = s.entries[i]
        if not e["flags"] & 1 and (codec is None or e["codec"] == codec):
            return i, (i % bx, (i // bx) % by, i // (bx * by))
    raise AssertionError("no such brick")


HEADER_CASES = {
    "dims 0 (the level loop never reached one brick)": [(32, "<I", 0)],
    "brick size 0 (a division by zero)": [(20, "<I", 0)],
    "dtype 9": [(16, "<I", 9)],
    "header bytes 0": [(12, "<I", 0)],
    "index count 2^40": [(56, "<Q", 1 << 40)],
    "dims 2^32 - 1 (geometry of more than 24 levels)": [(32, "<I", 2**32 - 1)],
}
# Header values that become the transfer function's table and the window (CRCs right): both
# readers took them, and gvx-snap drew a NaN or reversed value range as a black image, exit 0.
VALUE_CASES = {
    "value_min nan": [(208, "<d", float("nan"))],
    "value_max inf": [(216, "<d", float("inf"))],
    "value range reversed": [(208, "<d", 10.0), (216, "<d", 5.0)],
    "window_width nan": [(232, "<d", float("nan"))],
    "rescale_slope -inf": [(248, "<d", float("-inf"))],
}
HEADER_CASES.update(VALUE_CASES)


@pytest.mark.parametrize("case", sorted(VALUE_CASES))
def test_inspect_refuses_non_finite_header_values(tmp_path, case):
    bad = craft(small_store(tmp_path), tmp_path / "bad.gvx", header=VALUE_CASES[case])
    r = run([tool("gvx-inspect"), bad], check=False)
    assert r.returncode == 1 and "in header" in r.stderr, (case, r.returncode, r.stderr)


@pytest.mark.parametrize("case", sorted(HEADER_CASES))
def test_python_reader_refuses_crafted_headers(tmp_path, case):
    bad = craft(small_store(tmp_path), tmp_path / "bad.gvx", header=HEADER_CASES[case])
    for verify in (False, True):
        assert python_store_error(bad, verify).startswith("ValueError"), (case, verify)


def test_apron_wider_than_16_is_refused(tmp_path):
    """An apron is at most 16 voxels (one brick then at most 288^3 voxels): at brick 256 an apron
    of 256 would make one brick 1.8 GB to read, send and allocate. The apron of a brick-32 store
    set to 17 (CRCs redone) is refused by both readers for its geometry."""
    arr = np.random.default_rng(5).integers(0, 3000, size=(20, 18, 24)).astype(np.uint16)
    raw = tmp_path / "a.raw"
    write_raw(raw, arr)
    good = tmp_path / "brick32.gvx"
    run([tool("gvx-prefilter"), raw, "-o", good, "--brick", "32", "--quiet"])
    bad = craft(good, tmp_path / "apron17.gvx", header=[(24, "<I", 17)])
    r = run([tool("gvx-inspect"), bad], check=False)
    assert r.returncode == 1 and "brick geometry" in r.stderr, (r.returncode, r.stderr)
    for verify in (False, True):
        out = python_store_error(bad, verify)
        assert out.startswith("ValueError") and "brick geometry" in out, (verify, out)


def test_huge_metadata_is_refused_before_it_is_read(tmp_path):
    """meta_bytes of 1 TiB in a sparse file that long: gvx-inspect aborted on bad_alloc and the
    Python reader raised MemoryError (3 GiB would have been read and checksummed)."""
    good = small_store(tmp_path)
    bad = craft(good, tmp_path / "bigmeta.gvx", header=[(72, "<Q", 1 << 40)],
                extend_to=lambda io, ic, mo, mb: mo + mb)
    for args in ([], ["--verify"], ["--json"]):
        r = run([tool("gvx-inspect"), bad, *args], check=False)
        assert r.returncode == 1 and "metadata" in r.stderr, (args, r.returncode, r.stderr)
    for verify in (False, True):
        out = python_store_error(bad, verify)
        assert out.startswith("ValueError") and "metadata" in out, (verify, out)


def zstd_frame_declaring(frame: bytes, size: int) -> bytes:
    """``frame`` (single segment) with a header that declares ``size`` bytes (8-byte content
    size) before the same blocks: a decoder that trusts it allocates ``size`` before it finds
    the lie."""
    desc = frame[4]
    assert desc & 0x20, "zstandard wrote a single-segment frame"
    fcs_len = {0: 1, 1: 2, 2: 4, 3: 8}[desc >> 6]
    dict_len = {0: 0, 1: 1, 2: 2, 3: 4}[desc & 3]
    blocks = frame[5 + dict_len + fcs_len :]
    return frame[:4] + bytes([(3 << 6) | (desc & 0x3F)]) + frame[5 : 5 + dict_len] + \
        struct.pack("<Q", size) + blocks


def test_payloads_that_are_not_one_brick_are_refused(tmp_path):
    """An uncompressed payload two bytes short (every CRC right) was opened and passed
    --verify; so did a zstd frame of another size, and a zstd frame declaring 1 TiB made the
    Python reader allocate it."""
    good = small_store(tmp_path)
    s = Store(str(good))
    i, key = stored_level0_brick(s)
    e = s.entries[i]
    off, n = int(e["offset"]), int(e["stored_bytes"])
    payload = good.read_bytes()[off : off + n - 2]
    short = craft(good, tmp_path / "short.gvx",
                  entries={i: {"stored_bytes": n - 2, "crc32c": crc32c(payload)}})
    for args in ([], ["--verify"]):
        r = run([tool("gvx-inspect"), short, *args], check=False)
        assert r.returncode == 1 and f"stores {n - 2} bytes as none" in r.stderr, (args, r)
    assert python_store_error(short, True, key).startswith("ValueError")

    zstandard = pytest.importorskip("zstandard")
    goodz = small_store(tmp_path, "zstd")
    s = Store(str(goodz))
    i, key = stored_level0_brick(s, codec=2)
    off, n = int(s.entries["offset"][i]), int(s.entries["stored_bytes"][i])
    other = zstandard.ZstdCompressor().compress(b"\0" * 1000)  # a valid frame, 1000 bytes
    bomb = zstd_frame_declaring(other, 1 << 40)
    for name, frame in (("wrong_size.gvx", other), ("bomb.gvx", bomb)):
        assert len(frame) <= n
        bad = craft(goodz, tmp_path / name, payload=(off, frame),
                    entries={i: {"stored_bytes": len(frame), "crc32c": crc32c(frame)}})
        r = run([tool("gvx-inspect"), bad, "--verify"], check=False)
        assert r.returncode == 1 and "zstd payload is corrupt" in r.stderr, (name, r)
        assert python_store_error(bad, True, key).startswith("ValueError"), name


@pytest.mark.parametrize("meta", [b"[]", b"7", b'{"a": ' + b"[" * 100000 + b"]" * 100000 + b"}"],
                         ids=["array", "number", "nested-100000"])
def test_inspect_describes_a_store_whose_metadata_is_not_a_shallow_object(tmp_path, meta):
    """Metadata with a valid CRC that is JSON but not an object was 'gvx-inspect: failed
    (exception)' (exit 1) for the summary and --json, and an object nested 100,000 deep overflowed
    the stack (nlohmann copies and dumps recursively). Both are described without the metadata,
    with a warning; --verify checks bricks only and passes."""
    bad = craft(small_store(tmp_path), tmp_path / "meta.gvx", meta=meta)
    for args in ([], ["--json"]):
        r = run([tool("gvx-inspect"), bad, *args], check=False)
        assert r.returncode == 0, (args, r.returncode, r.stderr[-2000:])
        assert "metadata is not a JSON object" in r.stderr, (args, r.stderr)
    j = json.loads(run([tool("gvx-inspect"), bad, "--json"]).stdout)
    assert j["dims"] == [24, 18, 20] and "a" not in j
    assert run([tool("gvx-inspect"), bad, "--verify"], check=False).returncode == 0


def test_crc32c_equals_the_byte_loop():
    """crc32c (google-crc32c where installed) gives the byte loop's value at every length, and
    the check value of CRC-32C."""
    from gvx_client.store import _crc32c_update

    assert crc32c(b"123456789") == 0xE3069283
    rng = np.random.default_rng(5)
    for n in ((1 << 16) - 1, 1 << 16, 65537, 100003, 256 * 256, 300000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == _crc32c_update(0xFFFFFFFF, data) ^ 0xFFFFFFFF, n
    assert crc32c(bytes(1 << 17)) == _crc32c_update(0xFFFFFFFF, bytes(1 << 17)) ^ 0xFFFFFFFF


def test_keys_outside_the_pyramid_are_refused(tmp_path):
    """Store.index/entry/brick (and so level_array's callers) with a key outside the pyramid
    is a KeyError naming the store. An x one past its level's row used to give the next row's
    brick, and level -1 the root, without a word."""
    from conftest import phantom_store

    st = Store(str(phantom_store(tmp_path, "p", dims=(40, 24, 20), codec="none")))
    bx, by, bz = st.levels[0].bricks
    assert (bx, by, bz) == (3, 2, 2)
    for key in [(0, bx, 0, 0), (0, 0, by, 0), (0, 0, 0, bz), (0, -1, 0, 0), (-1, 0, 0, 0),
                (st.num_levels, 0, 0, 0), (1, 2, 0, 0)]:
        with pytest.raises(KeyError, match=str(tmp_path / "p.gvx")):
            st.brick(*key)
        with pytest.raises(KeyError):
            st.entry(*key, variant="max")
    assert st.brick(0, bx - 1, by - 1, bz - 1).shape == (st.side,) * 3
    assert st.index(st.num_levels - 1, 0, 0, 0, "min") == 3 * st.bricks_per_variant - 1


@pytest.mark.parametrize("dtype, fields, error", [
    (np.uint16, {"value": np.nan}, "is constant with value nan, which is not a uint16 value"),
    (np.uint16, {"value": 1e9}, "is constant with value 1e+09, which is not a uint16 value"),
    (np.uint16, {"value": -1.0}, "is constant with value -1, which is not a uint16 value"),
    (np.uint16, {"value": 7.5}, "is constant with value 7.5, which is not a uint16 value"),
    (np.uint8, {"value": 256.0}, "is constant with value 256, which is not a uint8 value"),
    (np.float32, {"value": np.inf}, "is constant with value inf, which is not a float32 value"),
    (np.uint16, {"offset": 4096}, "is constant but has a payload offset, size, CRC or codec"),
    (np.uint16, {"codec": 2}, "is constant but has a payload offset, size, CRC or codec"),
    (np.uint16, {"flags": 3 | 8}, "has unknown flag bits (flags 11, corrupt store)"),
    (np.uint16, {"min": np.nan}, "has range [nan, 0], not finite with min <= max"),
    (np.float32, {"max": np.inf}, "has range [0, inf], not finite with min <= max"),
    (np.uint16, {"min": 1.0}, "has range [1, 0], not finite with min <= max"),
    (np.uint16, {"value": 5.0}, "is constant with value 5 outside its range"),
    (np.uint16, {"max": 9.0}, "is marked subtree-constant but is not constant with min == max"),
    (np.uint16, {"flags": 2}, "is marked subtree-constant but is not constant with min == max"),
    (np.uint16, {"value": 65535.0, "min": 65535.0, "max": 65535.0}, None),
    (np.float32, {"value": -1e30, "min": -1e30, "max": -1e30}, None),
])
def test_constant_entries_are_checked_by_both_readers(tmp_path, dtype, fields, error):
    """A constant entry that is not what the writer writes (a value that is not one of the
    dtype, a payload extent or codec, unknown flag bits, a value outside its range, a range
    that is NaN or reversed, the subtree-constant bit on a brick that varies: renderers skip
    and stop refining by these without reading a payload), CRCs made to match: gvx-inspect (the
    C++ reader, as the brick store opens stores) refuses the store naming the brick, and the
    Python reader refuses it with verify=True and refuses the brick on reading. Both used to
    fill the brick with the dtype conversion of whatever the value was: NaN as 0, 1e9 as
    51712 in uint16. Other values of the dtype are still read."""
    arr = np.zeros((20, 24, 40), dtype=dtype)
    arr[:, :, 16:] = (np.arange(20 * 24 * 24).reshape(20, 24, 24) % 200 + 10).astype(dtype)
    write_raw(tmp_path / "c.raw", arr)
    good = tmp_path / "good.gvx"
    run([tool("gvx-prefilter"), tmp_path / "c.raw", "-o", good, "--brick", "8", "--codec", "none",
         "--quiet"])
    e = Store(str(good)).entries[0]
    assert e["flags"] == 3 and e["value"] == 0 and e["offset"] == e["stored_bytes"] == 0
    bad = craft(good, tmp_path / "bad.gvx", entries={0: fields})
    r = run([tool("gvx-inspect"), bad, "--extract", "0", "-o", tmp_path / "l0.raw"], check=False)
    if error is None:
        assert r.returncode == 0, r.stderr
        assert Store(str(bad), verify=True).brick(0, 0, 0, 0)[0, 0, 0] == fields["value"]
        return
    assert r.returncode == 1 and f"{bad}: brick (level 0, 0, 0, 0) {error}" in r.stderr, r.stderr
    assert not (tmp_path / "l0.raw").exists()
    with pytest.raises(ValueError, match=f"{bad}: "):
        Store(str(bad), verify=True)
    if "which is not" in error:
        with pytest.raises(ValueError, match=r"brick \(0, 0, 0, 0\) is constant with value"):
            Store(str(bad)).brick(0, 0, 0, 0)


def test_a_store_replaced_under_its_name_is_read_from_the_file_opened(tmp_path):
    """A Store reads its bricks from the file it opened, as the C++ reader does: the writer
    replaces a store by renaming a new file onto its name, and the reader used to open the name
    again for every brick, so a notebook holding a Store across a second gvx-prefilter run got
    the old index with the new file's payloads: the new scan's voxels, without a word."""
    rng = np.random.default_rng(8)
    old = rng.integers(0, 3000, size=(20, 18, 24)).astype(np.uint16)
    new = (old + 1000).astype(np.uint16)  # the same layout, other voxels
    path = tmp_path / "s.gvx"
    for verify in (False, True):
        write_raw(tmp_path / "v.raw", old)
        run([tool("gvx-prefilter"), tmp_path / "v.raw", "-o", path, "--brick", "8", "--codec",
             "none", "--quiet"])
        st = Store(str(path), verify=verify)
        write_raw(tmp_path / "v.raw", new)
        run([tool("gvx-prefilter"), tmp_path / "v.raw", "-o", path, "--brick", "8", "--codec",
             "none", "--quiet"])
        np.testing.assert_array_equal(st.level_array(0), old)
        np.testing.assert_array_equal(Store(str(path)).level_array(0), new)
        st.close()
        with pytest.raises(ValueError, match="closed"):
            st.brick(0, 0, 0, 0)
    with Store(str(path)) as st:  # a context manager closes it
        assert st.brick(0, 0, 0, 0).shape == (st.side,) * 3
        with pytest.raises(TypeError, match="open the store again"):  # its descriptor
            pickle.dumps(st)
    with pytest.raises(ValueError, match="closed"):
        st.brick(0, 0, 0, 0)


def test_an_entry_is_checked_before_its_payload_is_read(tmp_path):
    """Reading a brick checks its entry's codec, extent and size first (with or without
    verify), so that a crafted entry is a ValueError naming the brick and costs at most one
    brick's bytes: an offset of 2^63 - 1 was an OSError (EINVAL) from the read. verify=True
    checks every entry's size on open, as gvx-inspect does: an uncompressed payload two bytes
    short opened and failed only when read, and an extent whose end wraps past 2^64 passed."""
    good = small_store(tmp_path)
    s = Store(str(good))
    i, key = stored_level0_brick(s)
    n = int(s.entries["stored_bytes"][i])
    assert n == s.side**3 * s.dtype.itemsize
    far = craft(good, tmp_path / "far.gvx", entries={i: {"offset": (1 << 63) - 1}})
    with pytest.raises(ValueError, match=rf"brick \(0, {key[0]}, {key[1]}, {key[2]}\) points "
                                         "past the payload area"):
        Store(str(far)).brick(0, *key)
    short = craft(good, tmp_path / "short.gvx", entries={i: {"stored_bytes": n - 2}})
    with pytest.raises(ValueError, match=f"stores {n - 2} bytes as none, impossible for a brick"):
        Store(str(short)).brick(0, *key)
    with pytest.raises(ValueError, match=rf"{short}: mean brick \(0, {key[0]}, {key[1]}, "
                                         rf"{key[2]}\) stores {n - 2} bytes as none"):
        Store(str(short), verify=True)
    wraps = craft(good, tmp_path / "wraps.gvx", entries={i: {"offset": (1 << 64) - 16}})
    with pytest.raises(ValueError, match="points past the payload area"):
        Store(str(wraps), verify=True)
    r = run([tool("gvx-inspect"), wraps], check=False)  # the C++ reader agrees
    assert r.returncode == 1 and "points past the payload area" in r.stderr, r.stderr
    assert Store(str(good), verify=True).key_of(i) == ("mean", 0, *key)


def test_a_missing_codec_package_is_named(tmp_path, monkeypatch):
    """An lz4 brick read without the lz4 package (an optional one: requirements.txt and the
    client's net extra have it) is an ImportError that names the store, the brick and the
    package to install, not a bare 'No module named'."""
    store = tmp_path / "l.gvx"
    arr = np.random.default_rng(1).integers(0, 50, size=(16, 16, 16)).astype(np.uint16)
    write_raw(tmp_path / "l.raw", arr)
    run([tool("gvx-prefilter"), tmp_path / "l.raw", "-o", store, "--brick", "8", "--codec", "lz4",
         "--quiet"])
    s = Store(str(store))
    i, key = stored_level0_brick(s, codec=1)
    monkeypatch.setitem(sys.modules, "lz4", None)  # as if not installed
    monkeypatch.setitem(sys.modules, "lz4.block", None)
    with pytest.raises(ImportError, match=rf"{store}: mean brick \(0, {key[0]}, {key[1]}, "
                                          rf"{key[2]}\) is lz4-compressed: .*pip install lz4"):
        s.brick(0, *key)


def test_lz4_store_reads_as_the_uncompressed_one(tmp_path):
    """A store written with --codec lz4 (a phantom: its bricks compress) reads with the Python
    reader (lz4.block, its own decoder) voxel for voxel as the same volume written with
    --codec none does, every brick of every pyramid with its apron, and its levels as
    gvx-inspect --extract writes them. No test read an lz4 payload in Python: lz4 was in no
    requirements file, so the reader's lz4 path was never run."""
    from conftest import phantom_store, require_module

    require_module("lz4.block")  # make test fails it without lz4, rather than skipping

    dims = (40, 36, 28)
    lz4 = Store(str(phantom_store(tmp_path, "l", dims=dims, codec="lz4", brick=8, seed=3)),
                verify=True)
    none = Store(str(phantom_store(tmp_path, "n", dims=dims, codec="none", brick=8, seed=3)))
    codecs = lz4.entries["codec"][(lz4.entries["flags"] & 1) == 0]
    assert np.count_nonzero(codecs == 1) > len(codecs) // 2, np.bincount(codecs)
    assert np.all(none.entries["codec"] == 0) and lz4.variant_names == none.variant_names
    for variant in lz4.variant_names:
        for level, lv in enumerate(lz4.levels):
            for z in range(lv.bricks[2]):
                for y in range(lv.bricks[1]):
                    for x in range(lv.bricks[0]):
                        np.testing.assert_array_equal(lz4.brick(level, x, y, z, variant),
                                                      none.brick(level, x, y, z, variant))
    for level in range(lz4.num_levels):
        out = tmp_path / f"l{level}.raw"
        run([tool("gvx-inspect"), tmp_path / "l.gvx", "--extract", level, "-o", out])
        got = lz4.level_array(level)
        np.testing.assert_array_equal(np.fromfile(out, dtype=lz4.dtype).reshape(got.shape), got)


def test_level_array_outside_the_pyramid_is_a_key_error(tmp_path):
    """level_array with a level the store does not have is a KeyError naming the store, as
    brick's is (level == num_levels was an IndexError, -1 the root)."""
    s = Store(str(small_store(tmp_path)))
    for level in (s.num_levels, -1):
        with pytest.raises(KeyError, match=f"{tmp_path}.*no level {level}"):
            s.level_array(level)


def test_a_zstd_payload_with_bytes_after_its_frame_is_refused(tmp_path):
    """A zstd payload that is one brick's frame and then more bytes (junk, or a second frame,
    CRCs made to match) is not one frame (docs/brick-format.md, section 5): the C++ reader
    refuses it (ZSTD_decompress reads on past the first frame), while the Python reader stopped
    after the first frame and returned the brick as if nothing followed."""
    zstandard = pytest.importorskip("zstandard")
    good = small_store(tmp_path, "zstd")
    s = Store(str(good))
    i, key = stored_level0_brick(s, codec=2)
    off, n = int(s.entries["offset"][i]), int(s.entries["stored_bytes"][i])
    payload = good.read_bytes()[off : off + n]
    second = zstandard.ZstdCompressor().compress(b"x")
    for name, extra in (("junk.gvx", b"junk"), ("two.gvx", second)):
        longer = payload + extra
        assert len(longer) < s.brick_bytes and off + len(longer) <= s.index_offset
        bad = craft(good, tmp_path / name, payload=(off, longer),
                    entries={i: {"stored_bytes": len(longer), "crc32c": crc32c(longer)}})
        r = run([tool("gvx-inspect"), bad, "--verify"], check=False)
        assert r.returncode == 1 and "zstd payload is corrupt" in r.stderr, (name, r.stderr)
        with pytest.raises(ValueError, match=rf"brick \(0, {key[0]}, {key[1]}, {key[2]}\): "
                                             "payload is corrupt"):
            Store(str(bad), verify=True).brick(0, *key)


def test_bricks_are_read_only_stored_or_constant(tmp_path):
    """Store.brick returns a read-only array for a constant brick as for a stored one (a view of
    the bytes read): a constant brick was a writable np.full, so code that wrote into the bricks
    it got worked on a constant region and failed on the first stored brick."""
    arr = np.zeros((16, 16, 24), dtype=np.uint16)
    arr[:, :, 16:] = (np.arange(16 * 16 * 8).reshape(16, 16, 8) % 200 + 10).astype(np.uint16)
    write_raw(tmp_path / "c.raw", arr)
    store = tmp_path / "c.gvx"
    run([tool("gvx-prefilter"), tmp_path / "c.raw", "-o", store, "--brick", "8", "--codec", "none",
         "--quiet"])
    s = Store(str(store))
    i, key = stored_level0_brick(s)
    assert s.entry(0, 0, 0, 0)["flags"] & 1 and not s.entry(0, *key)["flags"] & 1
    for b in (s.brick(0, 0, 0, 0), s.brick(0, *key)):
        assert not b.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            b[0, 0, 0] = 1
        c = b.copy()  # a copy is the caller's to write
        c[0, 0, 0] = 1


def test_opening_maps_the_index_instead_of_reading_it(tmp_path):
    """Opening a Store maps the brick index of the file it opened rather than reading it: at
    brick size 4 the index is 32 bytes a brick, gigabytes for a large volume, and opening read
    it all into memory (and copied the level-0 entries twice more to compare the variants'
    copies). Measured in a child process as the growth of its anonymous resident memory
    (RssAnon: the map's pages are the file's, not the process's), with and without verify, which
    scans the index in pieces. A 57 MB index grew it by 57 MB without verify and 81 MB with."""
    status = Path("/proc/self/status")
    if not status.exists() or "RssAnon:" not in status.read_text():
        pytest.skip("no RssAnon in /proc/self/status")
    raw = tmp_path / "z.raw"
    with open(raw, "wb") as f:
        f.truncate(512 * 512 * 128)  # zeros, sparse: every brick constant, the index full size
    (tmp_path / "z.raw.json").write_text('{"dims": [512, 512, 128], "dtype": "uint8"}')
    store = tmp_path / "z.gvx"
    run([tool("gvx-prefilter"), raw, "-o", store, "--brick", "4", "--quiet"])
    code = (
        "import sys\n"
        "from gvx_client.store import Store\n"
        "def anon():\n"
        "    for line in open('/proc/self/status'):\n"
        "        if line.startswith('RssAnon:'):\n"
        "            return int(line.split()[1]) * 1024\n"
        "before = anon()\n"
        "st = Store(sys.argv[1], verify=sys.argv[2] == '1')\n"
        "assert st.entry(0, 0, 0, 0, 'max')['flags'] & 1\n"
        "print(anon() - before, st.entries.nbytes)\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    for verify in ("0", "1"):
        r = subprocess.run([sys.executable, "-c", code, str(store), verify], capture_output=True,
                           text=True, env=env, check=True)
        grew, index_bytes = map(int, r.stdout.split())
        assert index_bytes > 50 << 20
        assert grew < index_bytes // 8, (verify, grew, index_bytes)
    # Closing unmaps it, and a copy taken before outlives it.
    st = Store(str(store))
    kept = st.entries[:4].copy()
    st.close()
    assert st.entries is None and kept["flags"][0] & 1


def test_level0_copies_are_checked_when_looked_up_without_verify(tmp_path):
    """Opening without verify no longer compares every max and min level-0 entry with the mean's
    (that read the whole index); a copy that differs is refused when it is looked up, and by
    verify=True on open, as before."""
    good = small_store(tmp_path)
    s = Store(str(good))
    i, key = stored_level0_brick(s)
    data = bytearray(good.read_bytes())
    at = s.index_offset + 32 * (s.bricks_per_variant + i) + 20  # the max copy's "max" field
    data[at : at + 4] = struct.pack("<f", 1e9)
    io, ic = s.index_offset, s.index_count
    data[240:244] = struct.pack("<I", crc32c(bytes(data[io : io + 32 * ic])))
    data[508:512] = struct.pack("<I", crc32c(bytes(data[:508])))
    bad = tmp_path / "copies.gvx"
    bad.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="level-0 entries of variant max differ"):
        Store(str(bad), verify=True)
    t = Store(str(bad))
    np.testing.assert_array_equal(t.brick(0, *key), s.brick(0, *key))  # the mean's is right
    np.testing.assert_array_equal(t.brick(0, *key, "min"), s.brick(0, *key))
    with pytest.raises(ValueError, match=rf"level-0 entries of variant max differ \(brick "
                                         rf"\(0, {key[0]}, {key[1]}, {key[2]}\)\)"):
        t.brick(0, *key, "max")


def mip_reference(a, kind):
    """One level of the pyramid by the rule of docs/brick-format.md ("Mip rule"), written
    independently of gvx_client's reduce2/pool2: voxel v takes the level-l voxels 2v + d,
    d in {0, 1}^3, that exist (not separably); the mean sums them exactly (int64 or float64)
    and rounds half away from zero for integers; max/min take their extreme. ``a`` is [z, y, x]."""
    out_shape = tuple((n + 1) // 2 for n in a.shape)
    wide = np.int64 if np.issubdtype(a.dtype, np.integer) else np.float64
    total = np.zeros(out_shape, wide)
    count = np.zeros(out_shape, np.int64)
    ext = a[0::2, 0::2, 0::2].copy()  # voxel 2v always exists
    op = np.maximum if kind == "max" else np.minimum
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                part = a[dz::2, dy::2, dx::2]  # the v whose 2v + d exists
                sl = tuple(slice(0, n) for n in part.shape)
                total[sl] += part.astype(wide)
                count[sl] += 1
                ext[sl] = op(ext[sl], part)
    if kind != "mean":
        return ext
    if wide is np.float64:
        return (total / count).astype(np.float32)
    pos = (2 * total + count) // (2 * count)
    neg = -((-2 * total + count) // (2 * count))
    return np.where(total >= 0, pos, neg).astype(a.dtype)


EXTREME_VALUES = {np.uint8: (0, 255), np.int16: (-32768, 32767), np.uint16: (0, 65535),
                  np.float32: (-3.0e38, 3.0e38)}


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.uint16, np.float32])
def test_every_brick_of_every_pyramid_matches_the_documented_rule(tmp_path, dtype):
    """37 x 50 x 23 voxels (odd on two axes, so every edge case of the mip rule occurs), with the
    dtype's extreme values and halves that round: every brick of every level and variant, apron
    included, equals the numpy rule; each entry's range is exactly the range rule (its own stored
    voxels united with its children's ranges), so it bounds every level-0 voxel below it, which
    is what empty-space skipping relies on; the flags follow from the voxels and the range."""
    rng = np.random.default_rng(17)
    lo, hi = EXTREME_VALUES[dtype]
    if dtype == np.float32:
        arr = (rng.standard_normal((23, 50, 37)) * 1000).astype(np.float32)
        arr[rng.random(arr.shape) < 0.01] = np.float32(hi)
        arr[rng.random(arr.shape) < 0.01] = np.float32(lo)
        arr[0, 0, :8] = np.float32(1e-42)  # subnormals
    else:
        arr = rng.integers(lo, int(hi) + 1, size=(23, 50, 37)).astype(dtype)
        arr[rng.random(arr.shape) < 0.05] = hi
        arr[rng.random(arr.shape) < 0.05] = lo
        arr[:, :, 3:5] = np.array([hi, lo], dtype)  # pairs whose mean is .5 off a whole number
    arr[10:23, 20:50, 16:37] = arr.flat[5]  # constant bricks and subtrees
    raw = tmp_path / "p.raw"
    write_raw(raw, arr)
    out = tmp_path / "p.gvx"
    run([tool("gvx-prefilter"), raw, "-o", out, "--brick", "8", "--quiet"])
    s = Store(str(out), verify=True)
    n, a, side = s.brick_size, s.apron, s.side
    assert s.dtype == dtype and s.dims == (37, 50, 23)
    ranges = {}
    for name in s.variant_names:
        level = arr
        for l in range(s.num_levels):
            lv = s.levels[l]
            assert tuple(lv.dims) == level.shape[::-1]
            for bz in range(lv.bricks[2]):
                for by in range(lv.bricks[1]):
                    for bx in range(lv.bricks[0]):
                        b = s.brick(l, bx, by, bz, name)
                        idx = [np.clip(np.arange(c * n - a, c * n - a + side), 0, d - 1)
                               for c, d in ((bz, level.shape[0]), (by, level.shape[1]), (bx, level.shape[2]))]
                        np.testing.assert_array_equal(b, level[np.ix_(*idx)], err_msg=f"{name} l{l} {bx},{by},{bz}")
                        rmin, rmax = float(b.min()), float(b.max())
                        for cz in (2 * bz, 2 * bz + 1):
                            for cy in (2 * by, 2 * by + 1):
                                for cx in (2 * bx, 2 * bx + 1):
                                    if l > 0 and (cx, cy, cz) in ranges.get((name, l - 1), {}):
                                        c = ranges[(name, l - 1)][(cx, cy, cz)]
                                        rmin, rmax = min(rmin, c[0]), max(rmax, c[1])
                        ranges.setdefault((name, l), {})[(bx, by, bz)] = (rmin, rmax)
                        e = s.entry(l, bx, by, bz, name)
                        assert (float(e["min"]), float(e["max"])) == (rmin, rmax)
                        # Every level-0 voxel of the brick's footprint is within its range.
                        f = 2**l
                        foot = arr[bz * n * f:(bz + 1) * n * f, by * n * f:(by + 1) * n * f,
                                   bx * n * f:(bx + 1) * n * f]
                        assert e["min"] <= foot.min() and e["max"] >= foot.max()
                        assert bool(e["flags"] & 1) == bool(b.min() == b.max())
                        assert bool(e["flags"] & 2) == (rmin == rmax)
            level = mip_reference(level, name)
    for name in s.variant_names:
        root = s.entry(s.num_levels - 1, 0, 0, 0, name)
        assert (root["min"], root["max"]) == (arr.min(), arr.max()) == (s.value_min, s.value_max)
