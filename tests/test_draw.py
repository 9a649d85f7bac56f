"""instrack.draw: one colour per object id for every picture (sheets, pose-fit figures, the site,
the Rerun recording)."""

from __future__ import annotations

import numpy as np

from instrack.draw import colour_depth, instance_colours, object_colour, overlay


def test_instance_colours_are_the_object_colours():
    inst = np.array([[0, 3, 300], [1000, 3, 0]], np.uint16)
    rgb = instance_colours(inst)
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 3, 3)
    for (y, x), oid in np.ndenumerate(inst):
        want = [0, 0, 0] if oid == 0 else object_colour(int(oid))
        assert rgb[y, x].tolist() == want


def test_neighbouring_ids_get_other_colours():
    cols = [tuple(object_colour(i)) for i in range(1, 40)]
    assert all(a != b for a, b in zip(cols, cols[1:]))
    assert all(0 <= c <= 255 for col in cols for c in col)


def test_overlay_blends_only_the_mask():
    rgb = np.zeros((2, 2, 3), np.uint8)
    mask = np.array([[True, False], [False, False]])
    out = overlay(rgb, mask, (200, 100, 0), alpha=0.5)
    assert out[0, 0].tolist() == [100, 50, 0] and not out[1:].any() and not out[0, 1].any()


def test_colour_depth_black_where_invalid():
    d = np.array([[0.0, 1.0], [8.0, 20.0]], np.float32)
    img = colour_depth(d)
    assert not img[0, 0].any() and img[0, 1].any()
    assert img[1, 0].tolist() == img[1, 1].tolist()  # clipped at far_m


def test_a_captions_outline_is_as_wide_as_its_text():
    """The black outline ends where the white text ends (plus its one-pixel ring): no shadow of
    the last letters past the caption's end, at every size the sheets use."""
    from instrack.draw import put_text

    for scale in (0.4, 0.45, 0.8):
        img = np.full((40, 400, 3), 128, np.uint8)
        put_text(img, "lift scored", (10, 25), scale)
        white = np.where((img > 200).all(axis=2).any(axis=0))[0]
        dark = np.where((img < 60).all(axis=2).any(axis=0))[0]
        assert white.size and dark.size
        assert dark.max() <= white.max() + 2 and dark.min() >= white.min() - 2, scale
        # the outline is there: every text column has dark pixels beside it
        assert len(set(white) - set(dark) - set(dark + 1) - set(dark - 1)) == 0
