"""Stalk width in millimetres at a set height above the ground, from a stalk's mask and the disparity.

The sorghum paper's method: fit an ellipse to each blob of the mask, clip its minor axis to the mask,
drop axes steeper than 30° from horizontal, turn the rest into millimetres with the stereo depth, and
keep the widest. Here the mask is first cut to a band of rows around the measurement height, found from
the ground plane, and the millimetres come from the silhouette's viewing rays (see
``geometry.width_tangent``) unless ``method: paper`` asks for pixels·Z/f.
"""

from __future__ import annotations

import math

import numpy as np

from ..detections import Detection
from ..geometry import point_at_depth, width_paper, width_tangent
from . import ground as ground_mod
from .ellipse_axes import minor_axes

DEFAULTS = {
    "height_cm": 30.48,         # measure this far above the ground (12 in, as in the paper)
    "height_tol_cm": 2.5,       # half-height of the band of mask rows used for the measurement
    "method": "tangent",        # 'tangent' (viewing rays, corrects off-axis widening) or 'paper' (px·Z/f)
    "max_axis_angle_deg": 30.0, # drop minor axes steeper than this from horizontal
    "min_blob_px": 20,          # ignore mask blobs smaller than this
    "measure_width": True,      # false: only locate stalks (depth, position), as counting needs
    "min_score": 0.0,           # leave out the widths of detections scoring below this (the least reliable ones)
    "min_valid_fraction": 0.2,  # need valid disparity on at least this share of the stalk's pixels
    "occlusion_margin_px": 1.5, # an axis end next to something nearer by this much disparity (px) ...
    "occlusion_margin_rel": 0.03, # ... or by this share of the stalk's disparity, whichever is more, is occluded
    "min_width_share": 0.8,     # an axis narrower than this share of the stalk's full width nearby is a partial view
    "reference_rows_cm": 5.0,   # the stalk's full width: 75th percentile of its row widths within this of the band
    "min_stalk_share": 0.4,     # an axis narrower than this share of the 75th percentile of the whole mask's row
                                # widths is a sliver: the edge of a leaf sheath that hides the stalk over all
                                # the reference rows, so min_width_share has nothing whole to compare with.
                                # On the tuning rows slivers came at 0.16 and 0.35, whole views from 0.44 up
    "ground": dict(ground_mod.DEFAULTS),
}

STATUSES = {
    "ok": "width measured at the set height",
    "no_ground": "no ground plane found: width measured over the whole visible mask, height unknown",
    "no_mask": "the detection has a box but no mask",
    "outside_image": "the box lies wholly outside the image (boxes made for frames of another size?)",
    "no_disparity": "too little valid disparity inside the mask (often: a stalk at the left edge, unseen by the right camera)",
    "outside_stereo": "the stalk lies in the left image's first f·B/Z columns, which the right camera does not see",
    "occluded_at_height": "every width axis at the set height is a partial view: it ends against something nearer, "
                          "is narrower than the stalk just above and below (or a sliver of its width elsewhere), or the right camera "
                          "does not see it",
    "not_visible_at_height": "the stalk is hidden or out of the image at the set height",
    "no_valid_axis": "no ellipse minor axis within the angle limit",
    "shared_axis": "the width axis is the one a higher-scoring detection measured: the pixels at the set height "
                   "are one stalk's, and this box's stalk is hidden there",
    "not_measured": "width measurement switched off (measure_width: false)",
    "low_score": "measured in full, but the detection scores below width.min_score, so its width is left out "
                 "(it is still located and counted)",
}

# rows whose axis at the set height was seen whole (the count places a stalk by these views)
FULL_VIEW_STATUSES = ("ok", "low_score")

COLUMNS = ["frame", "stalk_id", "det_id", "score", "x1", "y1", "x2", "y2", "width_px", "width_mm",
           "width_mm_paper", "depth_m", "x_m", "height_cm", "axis_angle_deg", "axis_x1", "axis_y1",
           "axis_x2", "axis_y2", "n_axes", "status"]


def validate_params(p: dict) -> list[str]:
    errs = []
    if p.get("method") not in ("tangent", "paper"):
        errs.append(f"method must be 'tangent' or 'paper', not {p.get('method')!r}")
    if not (0 < float(p.get("height_cm", 0)) < 500):
        errs.append("height_cm must be between 0 and 500")
    if not (0 < float(p.get("height_tol_cm", 0)) < 100):
        errs.append("height_tol_cm must be between 0 and 100")
    if not (0 <= float(p.get("max_axis_angle_deg", -1)) <= 90):
        errs.append("max_axis_angle_deg must be between 0 and 90")
    g = p.get("ground", {})
    # a plane needs 3 points: fewer to sample from, or to accept, crashes RANSAC on every frame
    for key, where, least in (("min_blob_px", p, 0), ("iterations", g, 1), ("min_inliers", g, 3),
                              ("max_points", g, 3), ("seed", g, 0)):
        v = where.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < least:
            errs.append(f"{'ground.' if where is g else ''}{key} must be a whole number >= {least}, not {v!r}")
    for key, where, lo, hi in (("inlier_m", g, 0, None), ("max_depth_m", g, 0, None), ("max_tilt_deg", g, 0, 90),
                               ("occlusion_margin_px", p, None, None), ("occlusion_margin_rel", p, None, None),
                               ("reference_rows_cm", p, 0, None), ("min_score", p, None, None)):
        name = f"{'ground.' if where is g else ''}{key}"
        try:
            v = float(where.get(key))
        except (TypeError, ValueError):
            errs.append(f"{name} must be a number, not {where.get(key)!r}")
            continue
        if not math.isfinite(v):
            errs.append(f"{name} must be a finite number, not {v!r}")
        elif lo is not None and not v > lo or hi is not None and not v < hi:
            errs.append(f"{name} must be " + (f"between {lo} and {hi}" if hi is not None else f"> {lo}") + f", not {v!r}")
        elif key == "min_score" and not 0 <= v <= 1:
            errs.append(f"min_score is a detection score, between 0 and 1, not {v!r}")
        elif lo is None and key != "min_score" and v < 0:
            errs.append(f"{name} must be >= 0, not {v!r}")
    if not 0 < float(p.get("min_valid_fraction", 0)) <= 1:
        errs.append("min_valid_fraction must be in (0, 1]")
    for key in ("min_width_share", "min_stalk_share"):
        if not 0 <= float(p.get(key, -1)) <= 1:
            errs.append(f"{key} must be between 0 and 1")
    if not 0 < float(g.get("bottom_fraction", 0)) <= 1:
        errs.append("ground.bottom_fraction must be in (0, 1]")
    return errs


def _median_disparity(disparity: np.ndarray, mask: np.ndarray, min_fraction: float = 0.0) -> float:
    """Median of the valid disparities under ``mask``; NaN when fewer than ``min_fraction`` are valid."""
    vals = disparity[mask]
    n = vals.size
    vals = vals[np.isfinite(vals) & (vals > 0)]
    if not vals.size or vals.size < max(10, min_fraction * n):
        return math.nan
    return float(np.median(vals))


def _trimmed_line(x: np.ndarray, y: np.ndarray, min_points: int, floor: float = 0.5):
    """y = a·x + b by least squares, dropping points beyond 3 robust sigmas; None if too few points."""
    if len(x) < min_points:
        return None
    keep = np.ones(len(x), bool)
    coef = np.polyfit(x, y, 1)
    for _ in range(3):
        resid = np.abs(np.polyval(coef, x) - y)
        scale = max(floor, 1.4826 * float(np.median(resid[keep])))
        new_keep = resid <= 3 * scale
        if new_keep.sum() < min_points or (new_keep == keep).all():
            break
        keep = new_keep
        coef = np.polyfit(x[keep], y[keep], 1)
    return coef


def _centre_line(region: np.ndarray, v_ref: float, reach_px: float, origin: tuple[int, int] = (0, 0)):
    """The stalk's centre line near row ``v_ref``: (coefficients of column = a·row + b, or None with
    fewer than 8 rows, and the rows' centres), from its rows within ``reach_px`` (all rows if none).

    ``region`` is the window of the image whose top-left pixel is ``origin`` (x, y); rows and columns
    are the image's. Rows where a leaf hides one side have off-centre midpoints; they are few along
    a stalk and the trimmed fit drops them, so the line does not depend on which part a frame
    happens to see.
    """
    ox, oy = origin
    any_rows = np.flatnonzero(region.any(axis=1))
    rows = any_rows[np.abs(any_rows + oy - v_ref) <= max(reach_px, 5.0)]
    if rows.size == 0:
        rows = any_rows
    sub = region[rows]
    first = sub.argmax(axis=1)
    last = sub.shape[1] - 1 - sub[:, ::-1].argmax(axis=1)
    centres = 0.5 * (first + last + 2 * ox)
    return _trimmed_line((rows + oy).astype(float), centres, min_points=8), centres


def _row_medians(values: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(count, median) of ``values[r][use[r]]`` for every row r, as np.median gives it, in one sort.

    Rows with no used value get a median of +inf. The median stays in the values' dtype (the mean of
    the two middle values for an even count), so it equals np.median's to the bit.
    """
    n = use.sum(axis=1)
    vals = np.sort(np.where(use, values, np.inf), axis=1)
    idx = np.arange(len(vals))
    lo, hi = vals[idx, np.maximum(n - 1, 0) // 2], vals[idx, np.minimum(n // 2, vals.shape[1] - 1)]
    return n, (lo + hi) / 2


def _disparity_profile(disparity: np.ndarray, region: np.ndarray, min_rows: int = 8, row0: int = 0):
    """Robust straight-line fit of the stalk's disparity (px) against image row, or None.

    ``disparity`` and ``region`` are a window of the image starting at row ``row0``; the fit is in
    the image's rows. A stalk is a near-vertical cylinder, so its disparity changes smoothly
    (linearly for a tilted camera) along it. Per-row medians fitted with trimmed least squares
    ignore the rows where a nearer leaf's disparity bleeds over the stalk (SGBM's foreground fattening).
    """
    n, meds = _row_medians(disparity, region & np.isfinite(disparity) & (disparity > 0))   # <= 0: no match
    rows = np.flatnonzero(n >= 3)
    if len(rows) < min_rows:
        return None
    return _trimmed_line((rows + row0).astype(float), meds[rows].astype(float), min_rows)


def _stalk_axis(slope: float | None, cam) -> np.ndarray | None:
    """Unit direction (camera frame) of the stalk's axis as its image shows it: its centre line
    (``slope`` columns per row) taken at one depth. None without a slope.

    Only the lean across the image changes the width the rays measure; a lean towards or away from
    the camera (or a pitched camera's view of an upright stalk) turns the axis about the camera's
    X axis, which leaves the tangent rays' width across X as it is. So the depth along the stalk,
    which the disparity gives far less precisely than the mask gives its lean, is left out.
    """
    if slope is None:
        return None
    axis = np.array([slope * cam.fy / cam.fx, 1.0, 0.0])
    return axis / np.linalg.norm(axis)


def _full_width_px(region: np.ndarray, band: np.ndarray, p: dict, z: float, cam) -> float:
    """The stalk's unoccluded width in pixels near the band: the 75th percentile of its mask's row widths.

    Rows where a leaf hides part of the stalk are narrower, never wider, so a high percentile over
    rows a little above and below the band recovers the full width. The span is kept short because
    stalks taper (0.4 mm per inch) and swell at nodes.
    """
    rows = np.flatnonzero(band.any(axis=1))
    if rows.size == 0:
        return 0.0
    reach = int(round(p["reference_rows_cm"] / 100.0 * cam.fy / z))
    lo, hi = max(0, rows[0] - reach), min(region.shape[0], rows[-1] + reach + 1)
    return _stalk_width_px(region[lo:hi])


def _stalk_width_px(region: np.ndarray) -> float:
    """The stalk's typical width in pixels over the mask rows given: the 75th percentile of their
    widths (0 for an empty mask).

    Over the whole mask (not only near the band, as :func:`_full_width_px` reads it) this still
    shows the stalk where a leaf sheath hides it all around the set height. Taper and lean change
    row widths far less than the sliver a sheath's edge leaves (a third of the stalk or less).
    """
    widths = region.sum(axis=1)
    widths = widths[widths > 0]
    return float(np.percentile(widths, 75)) if widths.size else 0.0


def _occluded_end(axis, end: int, d_stalk: float, disparity: np.ndarray, labels: np.ndarray | None,
                  own: int, margin: float, contact_margin: float = 0.3) -> bool:
    """Does the axis end ``end`` (0 or 1) stop against something nearer than the stalk?

    A true silhouette edge has the background, or nothing the right camera can see, behind it; an
    edge made by a leaf or another stalk in front has a larger disparity just outside the mask.
    Where the end touches another stalk's mask, the two stalks' disparities near the contact decide
    which is in front, with a much smaller margin: stalks of one row lie at nearly the same depth.
    """
    x0, y0 = (axis.x1, axis.y1) if end == 0 else (axis.x2, axis.y2)
    xo, yo = (axis.x2, axis.y2) if end == 0 else (axis.x1, axis.y1)
    n = math.hypot(x0 - xo, y0 - yo) or 1.0
    ux, uy = (x0 - xo) / n, (y0 - yo) / n
    h, w = disparity.shape
    beyond = []
    for t in (1.0, 2.0, 3.0, 4.0, 5.0):
        ix, iy = int(round(x0 + t * ux)), int(round(y0 + t * uy))
        if not (0 <= ix < w and 0 <= iy < h):
            if t == 1.0:
                return True   # the mask reaches the image edge: the stalk goes on outside the picture
            break             # an edge a few pixels in from the border: judge it on what lies between
        other = int(labels[iy, ix]) if labels is not None else 0
        if other not in (0, own):
            ys, xs = slice(max(0, iy - 3), iy + 4), slice(max(0, ix - 3), ix + 4)
            patch = disparity[ys, xs][labels[ys, xs] == other]
            patch = patch[np.isfinite(patch)]
            if patch.size and float(np.median(patch)) > d_stalk + contact_margin:
                return True
        v = disparity[iy, ix]
        if math.isfinite(v):
            beyond.append(v)
    # the largest value, not the median: SGBM smooths the step between two near objects
    return bool(beyond) and max(beyond) > d_stalk + margin


def _window(region: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the bounding rows and columns of ``region``'s pixels widened by ``margin``
    px and clipped to the image (the whole image for an empty region), end-exclusive."""
    h, w = region.shape
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    if not rows.size:
        return 0, h, 0, w
    return (max(0, int(rows[0]) - margin), min(h, int(rows[-1]) + 1 + margin),
            max(0, int(cols[0]) - margin), min(w, int(cols[-1]) + 1 + margin))


def _box_core(det: Detection, shape: tuple[int, int]) -> np.ndarray:
    """The middle third of the box's columns: mostly stalk when there is no mask."""
    h, w = shape
    m = np.zeros(shape, bool)
    x1, x2 = int(max(0, det.x1)), int(min(w, math.ceil(det.x2)))
    y1, y2 = int(max(0, det.y1)), int(min(h, math.ceil(det.y2)))
    third = max(1, (x2 - x1) // 3)
    m[y1:y2, x1 + third:max(x1 + third + 1, x2 - third)] = True
    return m


def measure_stalk(det: Detection, mask: np.ndarray | None, disparity: np.ndarray, cam,
                  plane: ground_mod.GroundPlane | None, params: dict, labels: np.ndarray | None = None,
                  own_label: int = 0) -> dict:
    """Return one stalks.csv row (dict) for one detection.

    ``cam`` has ``fx, fy, cx, cy, baseline_m`` of the rectified left view. Units: width_mm in mm,
    depth_m / x_m (camera-frame X, along the row) in metres, height_cm above the ground plane in cm.
    ``labels`` (int H×W, 0 = no stalk) marks every detection's mask, this one as ``own_label``, so that
    an axis ending against a nearer stalk is recognised as hidden, not measured.
    """
    p = {**DEFAULTS, **params}
    h, w = disparity.shape
    row = {c: math.nan for c in COLUMNS}
    row.update(det_id=det.det_id, score=det.score, x1=det.x1, y1=det.y1, x2=det.x2, y2=det.y2, n_axes=0)
    if not (det.x1 < w and det.x2 > 0 and det.y1 < h and det.y2 > 0):
        row["status"] = "outside_image"
        return row
    has_mask = mask is not None and bool(mask.any())
    full_region = mask if has_mask else _box_core(det, (h, w))
    # everything below but the occlusion test reads only the stalk's pixels: work in their bounding
    # window (2 px wider, so blobs touch its edge only where they touch the image's), in image coordinates
    y0, y1, x0, x1 = _window(full_region, margin=2)
    region, disp = full_region[y0:y1, x0:x1], disparity[y0:y1, x0:x1]
    d_all = _median_disparity(disp, region, p["min_valid_fraction"])
    ys, xs = np.nonzero(region)
    ys, xs = ys + y0, xs + x0
    u_mid = float(np.median(xs))
    if not math.isfinite(d_all):
        row["status"] = "no_disparity"
        return row
    if u_mid - d_all < 0:
        row["status"] = "outside_stereo"
        return row
    z = cam.fx * cam.baseline_m / d_all
    row["depth_m"] = z

    band = region
    if plane is not None:
        v = np.arange(h, dtype=float)
        # every row at the stalk's median depth: right for a camera near the set height, as field
        # rigs are (one well above it and pitched reads the band off it); the disparity profile's
        # depth per row is too noisy on partly hidden stalks to do better (README, height_cm)
        pts = np.stack([np.full(h, (u_mid - cam.cx) * z / cam.fx), (v - cam.cy) * z / cam.fy, np.full(h, z)], axis=1)
        heights_cm = plane.height_m(pts) * 100.0
        rows_in = np.abs(heights_cm - p["height_cm"]) <= p["height_tol_cm"]
        band = region & rows_in[y0:y1, None]
        band_rows = np.flatnonzero(rows_in)
        # along-row position at the set height, so the same stalk agrees between frames even when it leans
        v_ref = float(band_rows.mean()) if band_rows.size else float(np.median(ys))
    else:
        v_ref = float(np.median(ys))
    line, centres = _centre_line(region, v_ref, 0.15 * cam.fy / z, (x0, y0)) if mask is not None else (None, None)
    u_ref = (float(np.polyval(line, v_ref)) if line is not None else float(np.median(centres))) if mask is not None else u_mid
    row["x_m"] = float(point_at_depth(u_ref, v_ref, z, cam.fx, cam.fy, cam.cx, cam.cy)[0])

    if not has_mask:
        row["status"] = "no_mask"
        return row
    if not p["measure_width"]:
        row["status"] = "not_measured"
        return row
    if not band.any():
        row["status"] = "not_visible_at_height"
        return row
    full_px = _full_width_px(region, band, p, z, cam)
    if plane is not None and not (rows_in[0] or rows_in[-1]):
        # a band fewer rows tall than 1.5 stalk widths is wider than tall: its ellipse's minor axis
        # would turn vertical and the angle limit drop it, so the ellipse is fitted on that many rows
        # around the band (the default band, 5 cm, is taller than any stalk is wide)
        rows = np.flatnonzero(rows_in)
        if rows[-1] - rows[0] + 1 < 1.5 * full_px:
            band = region & (np.abs(np.arange(y0, y1) - 0.5 * (rows[0] + rows[-1])) <= 0.75 * full_px)[:, None]
            full_px = _full_width_px(region, band, p, z, cam)
    axes = [a for a in minor_axes(band, p["min_blob_px"], offset=(x0, y0)) if a.angle_deg <= p["max_axis_angle_deg"]]
    row["n_axes"] = len(axes)
    if not axes:
        # a band the image's top or bottom edge cuts short is a sliver whose short side is vertical:
        # the stalk leaves the picture at the set height
        cut = plane is not None and (rows_in[0] or rows_in[-1])
        row["status"] = "not_visible_at_height" if cut else "no_valid_axis"
        return row
    up = np.asarray(plane.normal) if plane is not None else None
    # shorter axes are partial views: narrower than the stalk nearby, or a sliver of its whole mask
    min_len_px = max(p["min_width_share"] * full_px, p["min_stalk_share"] * _stalk_width_px(region))
    slope = float(line[0]) if line is not None else None      # the stalk's lean in the image, columns per row
    profile = _disparity_profile(disp, region, row0=y0)
    best = None
    for a in axes:
        if a.length_px < min_len_px:
            continue  # a leaf or a nearer stalk hides part of the width here
        near = band.copy()
        cy_a = a.centre[1]
        reach = max(3.0, a.length_px)
        near[: max(0, int(cy_a - reach) - y0)] = False
        near[max(0, int(cy_a + reach) + 1 - y0):] = False
        d_ax = _median_disparity(disp, near, p["min_valid_fraction"])
        if not math.isfinite(d_ax):
            continue  # the right camera does not see the stalk here: often the shadow of a nearer leaf
        # the stalk's own disparity near the axis: it changes along a stalk seen by a pitched camera
        margin = max(p["occlusion_margin_px"], p["occlusion_margin_rel"] * d_ax)
        if profile is not None:
            expected = float(np.polyval(profile, cy_a))
            if abs(d_ax - expected) > margin:
                d_ax = expected  # a nearer object's disparity has bled over the stalk here
            if not d_ax > 0:
                continue  # the line, fitted on other rows, runs out of the image's depths here: no depth
        if any(_occluded_end(a, e, d_ax, disparity, labels, own_label, margin) for e in (0, 1)):
            continue
        z_ax = cam.fx * cam.baseline_m / d_ax
        # the rays are compared across the stalk's own axis: across the vertical, a stalk leaning
        # 20° in the image would lose 6 % of its width (cos 20°)
        axis = _stalk_axis(slope, cam)
        w_tan = width_tangent((a.x1, a.y1), (a.x2, a.y2), z_ax, cam.fx, cam.fy, cam.cx, cam.cy,
                              axis if axis is not None else up)
        w_pap = width_paper(a.length_px, z_ax, cam.fx)
        chosen = w_tan if p["method"] == "tangent" else w_pap
        if best is None or chosen > best[0]:
            best = (chosen, w_pap, a, z_ax)
    if best is None:
        row["status"] = "occluded_at_height"
        return row
    chosen, w_pap, a, z_ax = best
    row.update(width_px=a.length_px, width_mm=chosen * 1000.0, width_mm_paper=w_pap * 1000.0, depth_m=z_ax,
               axis_angle_deg=a.angle_deg, axis_x1=a.x1, axis_y1=a.y1, axis_x2=a.x2, axis_y2=a.y2)
    if plane is not None:
        cx_a, cy_a = a.centre
        row["height_cm"] = float(plane.height_m(point_at_depth(cx_a, cy_a, z_ax, cam.fx, cam.fy, cam.cx, cam.cy))) * 100
        row["status"] = "ok"
    else:
        row["status"] = "no_ground"
    return row


def measure_frame(detections: list[Detection], disparity: np.ndarray, cam, params: dict):
    """Measure every detection of one frame. Returns (rows, ground plane or None)."""
    p = {**DEFAULTS, **params}
    h, w = disparity.shape
    masks = [d.mask(h, w) for d in detections]
    exclude = np.zeros((h, w), bool)
    for det, m in zip(detections, masks):
        if m is not None:
            exclude |= m
        else:
            exclude[int(max(0, det.y1)):int(np.ceil(det.y2)), int(max(0, det.x1)):int(np.ceil(det.x2))] = True  # x2, y2 exclusive
    plane = ground_mod.fit_ground(disparity, cam.fx, cam.fy, cam.cx, cam.cy, cam.baseline_m, exclude,
                                  {**ground_mod.DEFAULTS, **p.get("ground", {})})
    labels = np.zeros((h, w), np.int32)
    for k, m in enumerate(masks):
        if m is not None:
            labels[m] = k + 1
    rows = []
    for k, (det, m) in enumerate(zip(detections, masks)):
        r = measure_stalk(det, m, disparity, cam, plane, p, labels, k + 1)
        r["stalk_id"] = k
        rows.append(r)
    drop_shared_axes(rows)
    drop_low_scores(rows, p["min_score"])
    return rows, plane


AXIS_FIELDS = ("width_px", "width_mm", "width_mm_paper", "height_cm", "axis_angle_deg",
               "axis_x1", "axis_y1", "axis_x2", "axis_y2")


def _axes_coincide(a: dict, b: dict) -> bool:
    """Whether two rows' axes cover the same stretch of image: they overlap along x by at least half
    the shorter one and lie within 1.5 times the longer one's length of each other in y (px). Both
    lie in the band at the set height, where only one stalk can be seen at a given column, so
    axes a few rows apart over the same columns are the same stalk's."""
    ax = sorted((a["axis_x1"], a["axis_x2"]))
    bx = sorted((b["axis_x1"], b["axis_x2"]))
    overlap = min(ax[1], bx[1]) - max(ax[0], bx[0])
    la, lb = ax[1] - ax[0], bx[1] - bx[0]
    dy = abs(0.5 * (a["axis_y1"] + a["axis_y2"]) - 0.5 * (b["axis_y1"] + b["axis_y2"]))
    return overlap >= 0.5 * min(la, lb) and dy <= max(3.0, 1.5 * max(la, lb))


def drop_low_scores(rows: list[dict], min_score: float) -> None:
    """Blank the width of every ``ok`` row scoring below ``min_score`` and give it status ``low_score``.

    Run after ``drop_shared_axes`` so that a low-scoring box still loses a shared axis to a better one
    first. The row keeps its depth and position, and the count still treats it as a view seen in full.
    Changes ``rows`` in place.
    """
    for r in rows:
        if r["status"] == "ok" and r["score"] < min_score:
            r.update({f: math.nan for f in AXIS_FIELDS}, status="low_score")


def drop_shared_axes(rows: list[dict]) -> None:
    """Where two detections measured the same pixels, keep the width of the better-scoring one.

    Boxes of a stalk hidden behind a nearer one at the set height (or a second box on one stalk)
    contain the nearer stalk's pixels there; both would report that stalk's width. The lower
    scoring row keeps its depth and position (it may still be a stalk to count) but gets status
    ``shared_axis`` and no width. Changes ``rows`` in place.
    """
    measured = [r for r in rows if r["status"] in ("ok", "no_ground")]
    measured.sort(key=lambda r: -r["score"])
    kept: list[dict] = []
    for r in measured:
        if any(_axes_coincide(r, k) for k in kept):
            r.update({f: math.nan for f in AXIS_FIELDS}, status="shared_axis")
        else:
            kept.append(r)
