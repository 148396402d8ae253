"""Minor axes of fitted ellipses against shapes of known size."""

import cv2
import numpy as np
import pytest

from phenocli.stages.ellipse_axes import minor_axes


def test_ellipse_of_known_axes():
    m = np.zeros((300, 300), np.uint8)
    # major half-axis 100 px pointing 100° (near vertical, like a stalk), minor half-axis 12 px
    cv2.ellipse(m, (150, 150), (100, 12), 100, 0, 360, 1, -1)
    (ax,) = minor_axes(m.astype(bool))
    assert ax.length_px == pytest.approx(25.0, abs=1.0)  # 2·12 + the centre pixel
    assert ax.angle_deg == pytest.approx(10.0, abs=1.5)
    assert ax.centre == pytest.approx((150, 150), abs=0.5)


def test_vertical_bar_width_is_clipped_to_the_mask():
    m = np.zeros((200, 100), bool)
    m[20:180, 40:60] = True  # 20 px wide
    (ax,) = minor_axes(m)
    # the least-squares ellipse of a rectangle is wider than it; clipping brings it back to 20 px
    assert ax.length_px == pytest.approx(20.0, abs=0.2)
    assert ax.angle_deg == pytest.approx(0.0, abs=1.0)


def test_one_axis_per_blob_and_small_blobs_ignored():
    m = np.zeros((200, 200), bool)
    m[10:90, 20:35] = True
    m[110:190, 120:130] = True
    m[5:8, 180:183] = True  # 9 px: below min_blob_px
    axes = sorted(minor_axes(m, min_blob_px=20), key=lambda a: a.x1)
    assert [round(a.length_px) for a in axes] == [15, 10]


def test_horizontal_blob_gives_a_steep_minor_axis():
    m = np.zeros((100, 200), bool)
    m[40:55, 20:180] = True
    (ax,) = minor_axes(m)
    assert ax.angle_deg == pytest.approx(90.0, abs=1.0)


def test_a_window_of_the_mask_gives_the_same_axes_in_image_coordinates():
    m = np.zeros((300, 400), np.uint8)
    cv2.ellipse(m, (210, 150), (90, 11), 97, 0, 360, 1, -1)
    cv2.ellipse(m, (250, 160), (40, 9), 80, 0, 360, 1, -1)
    whole = minor_axes(m.astype(bool))
    y0, x0 = 50, 140                  # a window holding both blobs, 2 px clear of them
    part = minor_axes(m[y0:260, x0:300].astype(bool), offset=(x0, y0))
    assert len(whole) == 2
    assert part == whole              # the same floats: the fit sees the same image coordinates
