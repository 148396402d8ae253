"""The four stem recognisers of the tomato paper, as one pure function over an image.

* ``dem``: the duality-edge method (:mod:`.dem`);
* ``maskrcnn``: the stem Mask R-CNN on the image;
* ``cascade``: a second Mask R-CNN on the image blacked out outside DEM's regions, kept inside
  them: DEM's stems with its false positives removed;
* ``hybrid``: the cascade ORed with the first Mask R-CNN (the paper's best).

:func:`stem_regions` turns a mask into the rows of ``stems.csv``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

METHODS = ("dem", "maskrcnn", "cascade", "hybrid")
NEEDS = {"dem": {"dem"}, "maskrcnn": {"maskrcnn"}, "cascade": {"dem", "cascade"},
         "hybrid": {"dem", "maskrcnn", "cascade"}}


@dataclass
class StemModels:
    """The networks a set of methods needs (None where not needed) and their score threshold."""

    maskrcnn: object | None = None
    cascade: object | None = None
    score_threshold: float = 0.5


def needed_models(methods) -> set[str]:
    """Which of 'maskrcnn', 'cascade' the methods need."""
    need = set().union(*(NEEDS[m] for m in methods))
    return need & {"maskrcnn", "cascade"}


def recognise_stems(image_bgr: np.ndarray, methods, models: StemModels, dem_params=None) -> dict[str, np.ndarray]:
    """{method: bool H×W stem mask} for each method asked for; shared steps run once."""
    from ..models.maskrcnn import stem_mask
    from .dem import DemParams, recognise
    from .train import dem_view
    need = set().union(*(NEEDS[m] for m in methods))
    dem = recognise(image_bgr, dem_params or DemParams()).mask if "dem" in need else None
    net = stem_mask(models.maskrcnn, image_bgr, models.score_threshold) if "maskrcnn" in need else None
    cas = None
    if "cascade" in need:
        cas = stem_mask(models.cascade, dem_view(image_bgr, dem), models.score_threshold) & dem
    out = {}
    for m in methods:
        out[m] = {"dem": dem, "maskrcnn": net, "cascade": cas}.get(m) if m != "hybrid" else (cas | net)
    return out


def stem_regions(mask: np.ndarray, min_area_px: int = 30) -> list[dict]:
    """One dict per connected stem region of at least ``min_area_px`` px: stem_id, area_px, the
    bounding box x1 y1 x2 y2 (px, x2/y2 exclusive), length_px and width_px of its minimum-area
    rectangle, their ratio, and kind: 'main' (its principal axis within 30° of vertical and
    length/width ≥ 4.5, DEM's T_r), 'lateral' (elongated, ratio ≥ 2, otherwise) or 'unknown'.
    Decided by shape, not height, so a main stem broken up by leaves stays main."""
    m = np.asarray(mask, bool).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    rows = []
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < min_area_px:
            continue
        ys, xs = np.nonzero(lab == k)
        pts = np.stack([xs, ys], axis=1).astype(np.float32)
        # the pixels' corners, not their centres: a 10 px wide stem is 10 px wide, not 9
        corners = np.concatenate([pts, pts + (1, 0), pts + (0, 1), pts + (1, 1)]).astype(np.float32)
        _, (rw, rh), _ = cv2.minAreaRect(corners)
        length, width = max(rw, rh), max(min(rw, rh), 1.0)
        # orientation from the principal axis of the pixels: angle of that axis from vertical
        evals, evecs = np.linalg.eigh(np.cov((pts - pts.mean(axis=0)).T))
        ax = evecs[:, int(np.argmax(evals))]
        from_vertical = float(np.degrees(np.arctan2(abs(ax[0]), abs(ax[1]))))
        ratio = length / width
        kind = "main" if from_vertical <= 30.0 and ratio >= 4.5 else ("lateral" if ratio >= 2.0 else "unknown")
        x, y, w_, h_ = (int(stats[k, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                   cv2.CC_STAT_HEIGHT))
        rows.append({"stem_id": len(rows), "area_px": area, "x1": x, "y1": y, "x2": x + w_, "y2": y + h_,
                     "length_px": round(float(length), 1), "width_px": round(float(width), 1),
                     "ratio": round(float(ratio), 2), "kind": kind})
    return rows


def overlay(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The image with recognised stem pixels painted red, as the paper's figures show them."""
    out = image_bgr.copy()
    out[np.asarray(mask, bool)] = (0, 0, 255)
    return out
