"""gvx-snap's benchmark flag: --repeat renders the converged view again and --stats reports the
median of those warm frames, without changing the image it writes."""

import json

import numpy as np
from PIL import Image

from conftest import phantom_store, run, tool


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
