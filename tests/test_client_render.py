"""``gvx_client.render`` without a node: what ``make_view`` refuses before anything is sent,
and how ``decode_frame`` takes frames that a misbehaving node could send. Frames from a real
node are tested in test_render_service.py."""

import math

import numpy as np
import pytest

from gvx_client import render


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
