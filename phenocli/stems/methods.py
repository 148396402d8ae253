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


MAIN_MAX_TILT_DEG = 30.0   # a main stem's axis lies within this of vertical
MAIN_MIN_RATIO = 4.5       # and it is this many times as long as wide (DEM's T_r)


def _shape(pts: np.ndarray) -> tuple[float, float, float]:
    """length_px, width_px of the minimum-area rectangle over the pixels' corners, and the angle (°)
    of the pixels' principal axis from vertical; ``pts`` (N, 2) x, y."""
    pts = pts.astype(np.float32)
    # the pixels' corners, not their centres: a 10 px wide stem is 10 px wide, not 9
    corners = np.concatenate([pts, pts + (1, 0), pts + (0, 1), pts + (1, 1)]).astype(np.float32)
    _, (rw, rh), _ = cv2.minAreaRect(corners)
    length, width = max(rw, rh), max(min(rw, rh), 1.0)
    if len(pts) < 2:
        return float(length), float(width), 0.0
    evals, evecs = np.linalg.eigh(np.cov((pts - pts.mean(axis=0)).T))
    ax = evecs[:, int(np.argmax(evals))]
    return float(length), float(width), float(np.degrees(np.arctan2(abs(ax[0]), abs(ax[1]))))


def thickness_px(part: np.ndarray) -> float:
    """A region's thickness along its medial ridge, px: twice the median distance to its edge of
    the pixels no neighbour lies deeper than, less half a pixel. Unlike the minimum-area
    rectangle's width it is a curving stem's own width, and a lateral's root does not widen it."""
    m = cv2.copyMakeBorder(part.astype(np.uint8), 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    dt = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    ridge = (dt > 0) & (dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8)))
    return float(max(1.0, 2.0 * np.median(dt[ridge]) - 0.5)) if ridge.any() else 1.0


def _is_main(length: float, width: float, from_vertical: float) -> bool:
    return from_vertical <= MAIN_MAX_TILT_DEG and length / width >= MAIN_MIN_RATIO


def _segment_opening(m: np.ndarray, length: int, degrees) -> np.ndarray:
    """The pixels of ``m`` covered by a straight segment of ``length`` px lying wholly in ``m``, at
    any of ``degrees`` from vertical (bool, m's shape)."""
    half = length // 2
    padded = cv2.copyMakeBorder(m.astype(np.uint8), half, half, half, half, cv2.BORDER_CONSTANT, value=0)
    kept = np.zeros(padded.shape, np.uint8)
    for deg in degrees:
        kernel = np.zeros((2 * half + 1, 2 * half + 1), np.uint8)
        dx, dy = half * np.sin(np.radians(deg)), half * np.cos(np.radians(deg))
        cv2.line(kernel, (int(round(half - dx)), int(round(half - dy))),
                 (int(round(half + dx)), int(round(half + dy))), 1, 1)
        kept |= cv2.morphologyEx(padded, cv2.MORPH_OPEN, kernel)
    return kept[half:-half, half:-half].astype(bool) & m.astype(bool)


def _row_runs(m: np.ndarray) -> list[int]:
    """Lengths (px) of the runs of set pixels along the rows of ``m``."""
    runs = []
    for row in m.astype(np.int8):
        d = np.diff(np.concatenate([[0], row, [0]]))
        runs.extend((np.flatnonzero(d == -1) - np.flatnonzero(d == 1)).tolist())
    return runs


def main_stem_part(region: np.ndarray, runs: list[int] | None = None) -> np.ndarray:
    """The near-vertical stems inside a region that laterals join (bool, the region's shape).

    A segment three stem widths long (the median run of region pixels along its rows) fits inside
    a stem along its axis but not across a lateral leaving at much more than 30° from vertical:
    the pixels such segments cover, at 30° or less from vertical, are the candidates. A candidate
    can still hold the root of a lateral at 35–45°, so each connected one is taken again at its
    own direction only (the 2.5° step that covers most of it, ±7.5°),
    which drops those roots and the wedges where laterals meet the stem: the stem's width is its own.
    """
    m = region.astype(np.uint8)
    out = np.zeros(region.shape, bool)
    runs = _row_runs(m) if runs is None else runs      # ``runs``: the region's row runs, if known
    if not runs:
        return out
    length = max(15, int(round(3 * float(np.median(runs)))))
    fine = np.arange(-MAIN_MAX_TILT_DEG, MAIN_MAX_TILT_DEG + 1.25, 2.5)
    union = _segment_opening(m, length, fine[::3])        # every 7.5°
    n, lab = cv2.connectedComponents(union.astype(np.uint8), connectivity=8)
    for j in range(1, n):
        part = lab == j
        best = max(fine, key=lambda deg: int(_segment_opening(part, length, [deg]).sum()))
        near = fine[np.abs(fine - best) <= 7.5 + 1e-6]
        out |= _segment_opening(part, length, near)
    return out


def stem_regions(mask: np.ndarray, min_area_px: int = 30) -> list[dict]:
    """One dict per stem region of at least ``min_area_px`` px: stem_id, area_px, the bounding box
    x1 y1 x2 y2 (px, x2/y2 exclusive), length_px and width_px of its minimum-area rectangle, their
    ratio, thickness_px (:func:`thickness_px`, px), and kind: 'main' (its principal axis within 30° of vertical and length/width ≥ 4.5, DEM's
    T_r), 'lateral' (elongated, ratio ≥ 2, otherwise) or 'unknown'. Decided by shape, not height,
    so a main stem broken up by leaves stays main.

    A connected region that is not main as a whole (a learned mask joins the laterals to the main
    stem they grow from) is split: its main stem (:func:`main_stem_part`), when that is main by the
    same rule, is one row and the pieces left (the laterals) are rows of their own, so the main
    stem's width is a stem's width and not the plant's."""
    m = np.asarray(mask, bool).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    pieces = []      # (bool mask of the piece within its box, x0, y0, main: True, False, or None to judge)
    for k in range(1, n):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < min_area_px:
            continue
        x, y, w_, h_ = (int(stats[k, i]) for i in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH,
                                                   cv2.CC_STAT_HEIGHT))
        region = lab[y:y + h_, x:x + w_] == k
        ys, xs = np.nonzero(region)
        if _is_main(*_shape(np.stack([xs, ys], axis=1))):
            pieces.append((region, x, y, True))
            continue
        runs = _row_runs(region)
        nm, mlab = cv2.connectedComponents(main_stem_part(region, runs).astype(np.uint8), connectivity=8)
        mains = []
        for j in range(1, nm):
            part = mlab == j
            py, px = np.nonzero(part)
            if len(px) >= min_area_px and _is_main(*_shape(np.stack([px, py], axis=1))):
                mains.append(part)
        if not mains:
            pieces.append((region, x, y, False))
            continue
        # what is left is laterals, and strips along the stem where a curving stem leaves the
        # direction it was taken at: a piece no farther from a main stem than a stem's width is
        # the stem's (a lateral reaches farther out)
        found = np.logical_or.reduce(mains)
        width_px = float(np.median(runs))
        nr, rlab = cv2.connectedComponents((region & ~found).astype(np.uint8), connectivity=8)
        rest = []
        # each main stem's distance map, made again only when a strip has joined it
        dist = [cv2.distanceTransform((~mp).astype(np.uint8), cv2.DIST_L2, 3) for mp in mains]
        for j in range(1, nr):
            part = rlab == j
            near = [i for i in range(len(mains)) if dist[i][part].max() <= width_px]
            if near:
                mains[near[0]] = mains[near[0]] | part
                dist[near[0]] = cv2.distanceTransform((~mains[near[0]]).astype(np.uint8), cv2.DIST_L2, 3)
                continue
            rest.append(part)
        pieces += [(mp, x, y, True) for mp in mains]
        pieces += [(part, x, y, False) for part in rest if part.sum() >= min_area_px]
    rows = []
    for part, x0, y0, main in pieces:
        ys, xs = np.nonzero(part)
        length, width, _ = _shape(np.stack([xs, ys], axis=1))
        ratio = length / width
        kind = "main" if main else ("lateral" if ratio >= 2.0 else "unknown")
        rows.append({"stem_id": len(rows), "area_px": int(part.sum()), "x1": x0 + int(xs.min()), "y1": y0 + int(ys.min()),
                     "x2": x0 + int(xs.max()) + 1, "y2": y0 + int(ys.max()) + 1,
                     "length_px": round(length, 1), "width_px": round(width, 1),
                     "ratio": round(float(ratio), 2), "kind": kind,
                     "thickness_px": round(thickness_px(part), 1)})
    return rows


def overlay(image_bgr: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The image with recognised stem pixels painted red, as the paper's figures show them."""
    out = image_bgr.copy()
    out[np.asarray(mask, bool)] = (0, 0, 255)
    return out
