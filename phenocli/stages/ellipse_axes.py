"""Minor axes of the ellipses fitted to a stalk mask's blobs, clipped to the mask (the sorghum paper's step).

Pure functions: a boolean mask in, axis end points in pixel coordinates out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Axis:
    """A minor axis clipped to the mask. End points are (x, y) pixel centres, full-image coordinates."""

    x1: float
    y1: float
    x2: float
    y2: float
    angle_deg: float  # angle of the axis from the image horizontal, 0..90
    blob_area_px: int

    @property
    def length_px(self) -> float:
        return math.hypot(self.x2 - self.x1, self.y2 - self.y1)

    @property
    def centre(self) -> tuple[float, float]:
        return (0.5 * (self.x1 + self.x2), 0.5 * (self.y1 + self.y2))


def _clip_to_mask(mask: np.ndarray, cx: float, cy: float, dx: float, dy: float, step: float = 0.1,
                  offset: tuple[int, int] = (0, 0)):
    """Walk from (cx, cy) both ways along (dx, dy) while inside the mask.

    ``mask`` is the window of the image whose top-left pixel is ``offset`` (x, y); points are in
    image coordinates. Returns the two end points, placed half a step outside the last inside
    sample so that a run of n pixels measures n pixels, or None when the centre itself is outside.
    """
    h, w = mask.shape
    ox, oy = offset

    def inside(x: float, y: float) -> bool:
        ix, iy = int(round(x)) - ox, int(round(y)) - oy
        return 0 <= ix < w and 0 <= iy < h and bool(mask[iy, ix])

    if not inside(cx, cy):
        return None
    ends = []
    for sign in (-1.0, 1.0):
        t = 0.0
        limit = 2.0 * (w + h)
        while t < limit and inside(cx + sign * (t + step) * dx, cy + sign * (t + step) * dy):
            t += step
        t += 0.5 * step
        ends.append((cx + sign * t * dx, cy + sign * t * dy))
    return ends


def minor_axes(mask: np.ndarray, min_blob_px: int = 20, offset: tuple[int, int] = (0, 0)) -> list[Axis]:
    """Return one clipped minor axis per blob of ``mask`` (bool H×W) with at least ``min_blob_px`` pixels.

    Each blob gets OpenCV's least-squares ellipse fit on its outer contour; the minor axis runs through
    the ellipse centre and is clipped to the mask, so its length is the mask's width across the blob.
    ``mask`` may be a window of the image whose top-left pixel is ``offset`` (x, y): the axes are
    then in image coordinates, exactly as for the whole image's mask, for far less work.
    """
    m = np.ascontiguousarray(mask.astype(np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    axes: list[Axis] = []
    for i in range(1, n):
        area = int(stats[i, cv2.CC_STAT_AREA])
        if area < min_blob_px:
            continue
        blob = labels == i
        contours, _ = cv2.findContours(blob.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                       offset=(int(offset[0]), int(offset[1])))
        contour = max(contours, key=len)
        if len(contour) < 5:
            continue
        (ex, ey), (a0, a1), theta = cv2.fitEllipse(contour)
        # OpenCV's first axis (a0) points along theta; the minor one is whichever is shorter.
        phi = math.radians(theta if a0 <= a1 else theta + 90.0)
        dx, dy = math.cos(phi), math.sin(phi)
        ends = _clip_to_mask(blob, ex, ey, dx, dy, offset=offset)
        if ends is None:
            continue
        (x1, y1), (x2, y2) = ends
        if x2 < x1:
            x1, y1, x2, y2 = x2, y2, x1, y1
        angle = abs(math.degrees(math.atan2(y2 - y1, x2 - x1)))
        angle = min(angle, 180.0 - angle)
        axes.append(Axis(x1, y1, x2, y2, angle, area))
    return axes
