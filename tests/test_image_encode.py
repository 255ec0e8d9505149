"""The render node's strip-joined JPEG read by another decoder: Pillow (its own libjpeg-turbo
build) must decode a frame encoded in strips with restart markers to exactly the pixels of the
one-strip encode, for sizes that are not multiples of the 16x16 MCU. gvx-jpeg-bench writes both
files (its timing table is not checked)."""

import numpy as np
import pytest
from PIL import Image

from conftest import run


def scene(w, h):
    """Black background, a shaded disc with noise and hard stripes (what renders look like)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = (x + 0.5) / w - 0.5, (y + 0.5) / h - 0.5
    rng = np.random.default_rng(7)
    inside = u * u + v * v < 0.16
    rgb = np.zeros((h, w, 3), np.uint8)
    noise = rng.integers(-8, 8, size=(h, w))
    rgb[..., 0] = np.clip(255 * (0.5 + u) + noise, 0, 255).astype(np.uint8)
    rgb[..., 1] = np.clip(255 * (0.5 + v) - noise, 0, 255).astype(np.uint8)
    rgb[..., 2] = np.where(((x // 7 + y // 5) % 2) == 1, 230, 20).astype(np.uint8)
    rgb[~inside] = 0
    return np.dstack([rgb, np.full((h, w), 255, np.uint8)])


def markers(data):
    """Marker codes before the first SOS (header segments)."""
    out, p = [], 2
    while p + 4 <= len(data) and data[p] == 0xFF:
        m = data[p + 1]
        out.append(m)
        if m == 0xDA:
            break
        p += 2 + (data[p + 2] << 8 | data[p + 3])
    return out


@pytest.mark.parametrize("size", [(1001, 777), (1920, 1080), (33, 130)])
def test_pillow_reads_strips_as_one_strip(tools, tmp_path, size):
    bench = tools("gvx-jpeg-bench")
    w, h = size
    Image.fromarray(scene(w, h), "RGBA").save(tmp_path / "frame.png")
    run([bench, tmp_path / "frame.png", "--reps", "1", "--threads", "1,3", "--out-dir", tmp_path])
    one = (tmp_path / "one_strip.jpg").read_bytes()
    strips = (tmp_path / "strips.jpg").read_bytes()
    assert 0xDD not in markers(one)
    assert 0xDD in markers(strips)  # a restart interval, so more than one strip
    assert sum(strips[i] == 0xFF and 0xD0 <= strips[i + 1] <= 0xD7 for i in range(len(strips) - 1)) >= 1
    a = np.asarray(Image.open(tmp_path / "one_strip.jpg").convert("RGB"))
    b = np.asarray(Image.open(tmp_path / "strips.jpg").convert("RGB"))
    assert a.shape == b.shape == (h, w, 3)
    assert np.array_equal(a, b)
    # And it is the frame: lossy (4:2:0 smears the stripes' colour), but much closer to it than
    # the frame moved by one strip (16 rows) is, so a strip out of place would show.
    ref = scene(w, h)[..., :3].astype(np.float64)
    rms = lambda p, q: np.sqrt(np.mean((p - q) ** 2))  # noqa: E731
    assert rms(b, ref) < 0.6 * rms(np.roll(ref, 16, axis=0), ref)
