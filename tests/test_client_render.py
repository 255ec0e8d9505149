"""``gvx_client.render`` without a node: what ``make_view`` refuses before anything is sent,
and how ``decode_frame`` takes frames that a misbehaving node could send. Frames from a real
node are tested in test_render_service.py."""

import math

import numpy as np
import pytest

from gvx_client import render
from gvx_client._proto import render_pb2 as pb


@pytest.mark.parametrize("size", [(0, 32), (32, 0), (0, 0), (0.5, 0.5), (32.5, 32), (-1, 32),
                                  (math.nan, 32), (math.inf, 32), (True, 32), "64x64", (64,),
                                  (64, 64, 64), 64, None, ("64", "64")])
def test_make_view_refuses_a_size_that_is_not_two_whole_numbers(size):
    """The node reads a width or height of 0 as 512: (0, 32) or (0.5, 0.5) (cut to 0) came back
    512 wide, and "64x64" was taken as (6, 4)."""
    with pytest.raises(ValueError, match="size wants"):
        render.make_view(size=size)


def test_make_view_takes_whole_number_sizes():
    for size, want in (((31, 17), (31, 17)), ((31.0, 17.0), (31, 17)),
                       ((np.int64(3), np.uint16(5)), (3, 5)), ([1, 1], (1, 1))):
        u = render.make_view(size=size)
        assert (u.width, u.height) == want, size


@pytest.mark.parametrize("kw, what", [
    (dict(mode="MIP"), "mode"), (dict(delivery="fast"), "delivery"),
    (dict(encoding="webp"), "encoding"), (dict(slab=2, slab_mode="max"), "slab_mode"),
    (dict(slab_mode="average"), "slab_mode")])
def test_make_view_names_an_unknown_name(kw, what):
    """Unknown names of delivery, encoding and slab_mode were a bare KeyError ('fast'), where
    an unknown mode was a ValueError that said what it was."""
    with pytest.raises(ValueError, match=f"unknown {what} '{list(kw.values())[-1]}'"):
        render.make_view(**kw)


def png(a):
    import io

    from PIL import Image

    b = io.BytesIO()
    Image.fromarray(a).save(b, format="PNG")
    return b.getvalue()


W, H = 3, 5  # odd sizes: rows are not padded anywhere
RGBA = np.arange(H * W * 4, dtype=np.uint8).reshape(H, W, 4)
DEPTH = np.arange(H * W, dtype="<f4").reshape(H, W)


def frame(fmt, enc, image, depth=b""):
    return pb.Frame(frame_number=7, width=W, height=H, pixel_format=fmt, encoding=enc,
                    image=image, depth=depth)


def test_decode_frame_of_every_format_at_an_odd_size():
    g16 = np.arange(H * W, dtype=np.uint16).reshape(H, W) * 4000
    f32 = DEPTH * 0.5
    for f, field, want in [
            (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_RAW, RGBA.tobytes()), "rgba", RGBA),
            (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_PNG, png(RGBA)), "rgba", RGBA),
            (frame(pb.PIXEL_FORMAT_GRAY8, pb.IMAGE_ENCODING_RAW, RGBA[:, :, 0].tobytes()), "rgba",
             np.dstack([RGBA[:, :, 0]] * 3 + [np.full((H, W), 255, np.uint8)])),
            (frame(pb.PIXEL_FORMAT_RGBA_FLOAT32, pb.IMAGE_ENCODING_RAW,
                   RGBA.astype("<f4").tobytes()), "rgba", RGBA.astype(np.float32)),
            (frame(pb.PIXEL_FORMAT_GRAY16, pb.IMAGE_ENCODING_RAW, g16.astype("<u2").tobytes()),
             "value", g16),
            (frame(pb.PIXEL_FORMAT_GRAY16, pb.IMAGE_ENCODING_PNG, png(g16)), "value", g16),
            (frame(pb.PIXEL_FORMAT_GRAY_FLOAT32, pb.IMAGE_ENCODING_RAW, f32.tobytes()), "value",
             f32)]:
        f.depth = DEPTH.tobytes()
        got = render.decode_frame(f)
        np.testing.assert_array_equal(getattr(got, field), want)
        np.testing.assert_array_equal(got.depth, DEPTH)


@pytest.mark.parametrize("f, why", [
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_RAW, RGBA.tobytes()[:-1]),
     "image holds 59 bytes, not the 60"),
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_RAW, RGBA.tobytes(), DEPTH.tobytes()[:-1]),
     "depth holds 59 bytes, not the 60"),
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_RAW, RGBA.tobytes(), DEPTH.tobytes()[:-4]),
     "depth holds 56 bytes, not the 60"),
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_PNG, png(np.zeros((4, 4, 4), np.uint8))),
     "decodes to 4x4 pixels, not 3x5"),
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_PNG, png(RGBA.transpose(1, 0, 2).copy())),
     "decodes to 5x3 pixels, not 3x5"),
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_JPEG, b"not a jpeg"), "does not decode"),
    (frame(pb.PIXEL_FORMAT_RGBA8, pb.IMAGE_ENCODING_PNG, png(RGBA)[:40]), "does not decode"),
    (frame(pb.PIXEL_FORMAT_GRAY16, pb.IMAGE_ENCODING_PNG, png(RGBA)),
     "3x5 pixels of 4 channels, not 3x5 of one channel"),
    (frame(pb.PIXEL_FORMAT_GRAY16, pb.IMAGE_ENCODING_RAW, b"\0" * 29), "image holds 29 bytes"),
    (frame(pb.PIXEL_FORMAT_GRAY_FLOAT32, pb.IMAGE_ENCODING_RAW, b"\0" * 56),
     "image holds 56 bytes, not the 60"),
    (frame(99, pb.IMAGE_ENCODING_RAW, RGBA.tobytes()), "unsupported pixel format 99")])
def test_decode_frame_refuses_a_frame_that_is_not_what_it_says(f, why):
    """A misbehaving node's frame: bytes of the wrong length were numpy's "cannot reshape" (or
    "buffer size must be a multiple of element size"), bytes Pillow cannot read its
    UnidentifiedImageError, and a PNG of another size than the frame's was taken as it came
    (beside a depth of the frame's size). Now all are a FrameError (a ValueError) saying what
    is wrong."""
    with pytest.raises(render.FrameError, match=why):
        render.decode_frame(f)
