"""Which way a stalk leans inside its box, and duplicate suppression that knows it.

An axis-aligned box says little about a leaning stalk: the stalk is a thin band running from one
top corner of its box to the opposite bottom corner, and two neighbouring stalks that lean the same
way, or two that cross, have boxes that overlap a lot while the stalks themselves barely touch. A
final NMS on box IoU (the paper's 0.2) then deletes real stalks: on generated rows 27 % of the true
boxes overlap another true box by more than 0.2 and 14 % of them cannot survive it.

So the detector predicts one of three *lean classes* per box (:data:`LEAN_NAMES`) and duplicates
are suppressed on the IoU of the bands the boxes imply (:func:`band_polygon`), not of the boxes.
A lean comes from a labelled mask (:func:`lean_of_mask`); boxes without masks are ``upright``,
whose band is the whole box, so box-only labels train exactly as before.
"""

from __future__ import annotations

import cv2
import numpy as np

UPRIGHT, DOWN_RIGHT, DOWN_LEFT = 0, 1, -1
LEAN_NAMES = {UPRIGHT: "upright", DOWN_RIGHT: "down-right", DOWN_LEFT: "down-left"}
# detector class ids (0 is background): class 1 = upright, 2 = down-right, 3 = down-left
LEAN_OF_LABEL = {1: UPRIGHT, 2: DOWN_RIGHT, 3: DOWN_LEFT}
LABEL_OF_LEAN = {v: k for k, v in LEAN_OF_LABEL.items()}


def lean_of_mask(mask: np.ndarray) -> int:
    """The lean of one stalk from its bool H×W mask: :data:`DOWN_RIGHT` (+1) when the stalk runs from
    the top left of its box to the bottom right (x grows with y), :data:`DOWN_LEFT` (−1) for the
    other diagonal, :data:`UPRIGHT` (0) when its centre line moves sideways by less than its own
    horizontal thickness (the band then fills most of the box) or the mask is empty.
    """
    ys, xs = np.nonzero(mask)
    if xs.size < 2:
        return UPRIGHT
    w = xs.max() - xs.min() + 1
    h = ys.max() - ys.min() + 1
    thickness = xs.size / h                       # mean horizontal run of the stalk, px
    if w - thickness < thickness:
        return UPRIGHT
    cov = float(np.mean((xs - xs.mean()) * (ys - ys.mean())))
    if cov == 0.0:
        return UPRIGHT
    return DOWN_RIGHT if cov > 0 else DOWN_LEFT


def flip_lean(lean: int) -> int:
    """The lean after a left–right mirror or a 90° turn of the image: the diagonals swap."""
    return -int(lean)


def band_polygon(box, lean: int, fraction: float) -> np.ndarray:
    """The 4×2 float32 polygon (pixels, clockwise on screen) a box of lean ``lean`` stands for.

    Upright: the box itself. Leaning: a parallelogram from one top corner of the box to the
    opposite bottom corner whose horizontal width is ``fraction`` of the box's width (the stalk's
    true thickness is not known from the box; 0.3 is about the median on generated rows).
    """
    x1, y1, x2, y2 = (float(v) for v in box[:4])
    if lean == UPRIGHT:
        pts = [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
    else:
        t = fraction * (x2 - x1)
        if lean == DOWN_RIGHT:
            pts = [(x1, y1), (x1 + t, y1), (x2, y2), (x2 - t, y2)]
        else:
            pts = [(x2 - t, y1), (x2, y1), (x1 + t, y2), (x1, y2)]
    return np.array(pts, np.float32)


CORRIDOR_HALF = 0.35   # half-width of the corridor, fraction of the box width (see corridor_polygon)


def corridor_polygon(box, lean: int) -> np.ndarray:
    """The 4×2 float32 polygon (pixels) that holds a straight stalk of lean ``lean`` in ``box``
    whatever its thickness: the box itself when upright; when leaning, a parallelogram about the
    line from 1/4 of the way across the box's top to 3/4 of the way across its bottom (the other
    way for down-left), ``CORRIDOR_HALF`` of the box width to either side.

    Why these numbers: a leaning stalk's horizontal thickness t is at most half its box's width
    (else it is upright, :func:`lean_of_mask`), so at every row it lies within
    [x1 + (w − t)·s, x1 + (w − t)·s + t] for s = 0 at the top to 1 at the bottom, which is inside
    [x1 − 0.1w + 0.5w·s, x1 + 0.6w + 0.5w·s] for every t ≤ w/2. What the corridor leaves out are the
    box's two other corners, where a crossing or neighbouring stalk shows.
    """
    x1, y1, x2, y2 = (float(v) for v in box[:4])
    w = x2 - x1
    if lean == UPRIGHT:
        return np.array([(x1, y1), (x2, y1), (x2, y2), (x1, y2)], np.float32)
    top = x1 + 0.25 * w if lean == DOWN_RIGHT else x2 - 0.25 * w
    bottom = x2 - 0.25 * w if lean == DOWN_RIGHT else x1 + 0.25 * w
    r = CORRIDOR_HALF * w
    return np.array([(top - r, y1), (top + r, y1), (bottom + r, y2), (bottom - r, y2)], np.float32)


def corridor_mask(box, lean: int, height: int, width: int) -> np.ndarray:
    """bool height×width: the pixels whose centres lie in :func:`corridor_polygon` and in the box.

    Pixel (c, r) covers [c, c+1) × [r, r+1), so its centre is (c + 0.5, r + 0.5). The test is
    exact and the same wherever the box lies, so a mask built for a snip window equals the
    full-image mask cut to that window.
    """
    x1, y1, x2, y2 = (float(v) for v in box[:4])
    cols = np.arange(width) + 0.5
    rows = np.arange(height) + 0.5
    inside = ((rows >= y1) & (rows < y2))[:, None] & ((cols >= x1) & (cols < x2))[None, :]
    if lean == UPRIGHT:
        return inside
    poly = corridor_polygon(box, lean).astype(np.float64)
    top, bottom = 0.5 * (poly[0, 0] + poly[1, 0]), 0.5 * (poly[2, 0] + poly[3, 0])
    half = 0.5 * (poly[1, 0] - poly[0, 0])
    centre = top + (rows - y1) / max(y2 - y1, 1e-9) * (bottom - top)
    return inside & (np.abs(cols[None, :] - centre[:, None]) <= half)


def band_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two convex polygons (as :func:`band_polygon` makes)."""
    inter, _ = cv2.intersectConvexConvex(a, b)
    if inter <= 0.0:
        return 0.0
    union = abs(cv2.contourArea(a)) + abs(cv2.contourArea(b)) - inter
    return float(inter / union) if union > 0 else 0.0


def band_nms(boxes: np.ndarray, scores: np.ndarray, leans: np.ndarray, iou_threshold: float,
             fraction: float) -> np.ndarray:
    """Indices of the boxes kept, best score first: greedy NMS on the IoU of the boxes' bands.

    ``boxes`` N×4 (x1, y1, x2, y2, px), ``scores`` N, ``leans`` N of {-1, 0, 1}. A box is dropped
    when its band overlaps the band of a better kept box by more than ``iou_threshold``.
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    s = np.asarray(scores, np.float64).reshape(-1)
    lean = np.asarray(leans, np.int64).reshape(-1)
    order = np.argsort(-s, kind="stable")
    polys = [band_polygon(b[i], int(lean[i]), fraction) for i in range(len(b))]
    keep: list[int] = []
    for i in order:
        ok = True
        for j in keep:
            # bands lie inside their boxes: boxes that do not overlap cannot have overlapping bands
            if b[i, 0] >= b[j, 2] or b[j, 0] >= b[i, 2] or b[i, 1] >= b[j, 3] or b[j, 1] >= b[i, 3]:
                continue
            if band_iou(polys[i], polys[j]) > iou_threshold:
                ok = False
                break
        if ok:
            keep.append(int(i))
    return np.array(keep, np.int64)
