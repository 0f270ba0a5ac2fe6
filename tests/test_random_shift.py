"""Stage-I random-shift augmentation (stream.stage1.random_shift)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stream.stage1 import random_shift


@settings(max_examples=30, deadline=None)
@given(pad=st.integers(1, 4), seed=st.integers(0, 2**31 - 1), h=st.integers(6, 12))
def test_each_image_is_its_own_translate_of_the_original(pad, seed, h):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (3, 2, h, h + 1, 3), dtype=np.uint8)
    out = random_shift(img, pad, np.random.default_rng(seed))
    assert out.shape == img.shape and out.dtype == img.dtype
    padded = np.pad(img, ((0, 0), (0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    for b in range(3):
        for c in range(2):
            # exactly one offset in [0, 2 pad]^2 reproduces this crop of the edge-padded image
            hits = [
                (dy, dx)
                for dy in range(2 * pad + 1)
                for dx in range(2 * pad + 1)
                if np.array_equal(out[b, c], padded[b, c, dy : dy + h, dx : dx + h + 1])
            ]
            assert hits, (b, c)


def test_offsets_are_independent_per_image_and_zero_pad_is_identity():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (16, 2, 8, 8, 3), dtype=np.uint8)
    assert random_shift(img, 0, rng) is img
    out = random_shift(np.repeat(img[:1], 16, 0), 3, np.random.default_rng(1))
    # the same picture sixteen times comes back as several different crops
    assert len({o.tobytes() for o in out[:, 0]}) > 4
    with pytest.raises(ValueError, match="pad"):
        random_shift(img, -1, rng)
