"""The pre-filter checked by an independent reader and a numpy brute force: the level-0 round
trip is exact, each level equals ``reduce2`` of the one below, ``gvx-inspect --extract`` equals
the same, and per-brick ranges and aprons are right."""

import json

import numpy as np
import pytest

from conftest import run, tool
from gvx_client.store import Store, reduce2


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
    root = s.entries[-1]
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
