"""Stalk counts per frame, per metre of row and per plot.

Without frame positions, each frame's count is divided by its stereo footprint at the stalks'
depth (image width · Z / f − B: the left image's first f·B/Z columns have no match in the right
one, so no stalk there gets a depth or is counted). With positions (frames.csv), observations of the same stalk in overlapping
frames are merged by their along-row position (frame position + stereo X) and depth, and the row's
unique stalks are counted per plot over the length of row the frames actually covered.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .width import FULL_VIEW_STATUSES

DEFAULTS = {
    "merge_tol_m": 0.03,        # two views of one stalk agree this closely along the row (metres)
    "merge_depth_tol_m": 0.08,  # ... and in depth (metres)
    "same_frame_tol_m": 0.0,    # > 0: two boxes of one frame this close along the row (metres) ...
    "same_frame_depth_tol_m": 0.01,  # ... and in depth are one stalk boxed twice. 0 keeps every box: the
                                # shipped detector rarely boxes a stalk twice (benchmarks/count_tuning.py)
    "min_score": 0.0,           # ignore detections scoring below this
    "row_depth_tol_m": 0.2,     # count stalks within this of the row's median depth: not the rows behind
    "camera_looks": "left",     # side of the direction of travel the camera faces: left = image x grows with position_m
}

FRAME_COLUMNS = ["frame", "position_m", "n_stalks", "n_duplicates", "depth_m", "footprint_m", "stalks_per_m",
                 "start_m", "end_m"]
PLOT_COLUMNS = ["plot_id", "start_m", "end_m", "covered_from_m", "covered_to_m", "length_m", "stalks", "stalks_per_m", "n_measured",
                "width_mm_mean", "width_mm_median", "width_mm_std"]
TRACK_COLUMNS = ["row_stalk_id", "position_m", "depth_m", "n_views", "width_mm", "frames"]


def validate_params(p: dict) -> list[str]:
    errs = []
    if not float(p.get("merge_tol_m", 0)) > 0:
        errs.append("merge_tol_m must be > 0")
    if not float(p.get("merge_depth_tol_m", 0)) > 0:
        errs.append("merge_depth_tol_m must be > 0")
    for key in ("same_frame_tol_m", "same_frame_depth_tol_m"):
        if not float(p.get(key, 0)) >= 0:
            errs.append(f"{key} must be >= 0")
    if not float(p.get("row_depth_tol_m", 0)) > 0:
        errs.append("row_depth_tol_m must be > 0")
    try:
        score = float(p.get("min_score", 0.0))
    except (TypeError, ValueError):
        score = math.nan
    if not 0 <= score <= 1:
        errs.append(f"min_score is a detection score, between 0 and 1, not {p.get('min_score')!r}")
    if p.get("camera_looks") not in ("left", "right"):
        errs.append(f"camera_looks must be 'left' or 'right', not {p.get('camera_looks')!r}")
    return errs


def row_depth_m(depths: np.ndarray, tol_m: float) -> float:
    """Depth (m) of the row being counted: the ±tol window holding most stalks, the nearest on a tie."""
    z = np.sort(depths[np.isfinite(depths)])
    if z.size == 0:
        return math.nan
    counts = np.searchsorted(z, z + 2 * tol_m, side="right") - np.arange(z.size)
    best = int(np.argmax(counts))  # argmax takes the first, i.e. the nearest, of equal windows
    return float(np.median(z[best:best + counts[best]]))


def along_row_sign(camera_looks: str) -> float:
    """+1 when the camera's X axis points the way the robot travels (camera facing left of travel), else −1.

    OpenCV's X = Y × Z: with Y down and Z to the left of travel, X points forward.
    """
    return 1.0 if camera_looks == "left" else -1.0


def same_frame_duplicates(stalks: pd.DataFrame, tol_m: float, depth_tol_m: float) -> np.ndarray:
    """Boolean per row of ``stalks`` (frame, x_m, depth_m, score, status): True for a second box on a stalk.

    Boxes of one frame whose stereo positions agree within ``tol_m`` along the row and
    ``depth_tol_m`` in depth (metres) are taken as one stalk boxed twice, as a detector does beside a
    nearer stalk: two stalks side by side stand a diameter apart. Two that touch one behind the other
    can come as close, so the tolerances trade removed duplicates against joined real stalks; pick
    them for a detector on rows of their own (benchmarks/count_tuning.py: 5 mm / 1 cm suited the
    detector shipped before, off suits the shipped one). The box kept is a
    measured one (status ok) before an unmeasured one, then the higher scoring. Either tolerance 0
    marks nothing.
    """
    dup = np.zeros(len(stalks), bool)
    if tol_m <= 0 or depth_tol_m <= 0 or len(stalks) == 0:
        return dup
    measured = (stalks["status"] == "ok").to_numpy() if "status" in stalks else np.zeros(len(stalks), bool)
    score = stalks["score"].fillna(1.0).to_numpy()
    xs, zs = stalks["x_m"].to_numpy(), stalks["depth_m"].to_numpy()
    for idx in stalks.groupby("frame", sort=False).indices.values():
        kept: list[int] = []
        for i in sorted(idx, key=lambda i: (not measured[i], -score[i])):
            if any(abs(xs[i] - xs[k]) <= tol_m and abs(zs[i] - zs[k]) <= depth_tol_m for k in kept):
                dup[i] = True
            else:
                kept.append(i)
    return dup


def frame_table(stalks: pd.DataFrame, frames: pd.DataFrame, fx: float, cx: float, baseline_m: float,
                row_depth_m: float, sign: float = 1.0, n_duplicates: dict | None = None,
                blind: set | None = None) -> pd.DataFrame:
    """Per-frame counts. ``frames`` has frame, image_width, position_m (NaN when unknown).

    footprint_m is the width of row the frame sees in stereo at the stalks' median depth Z in that frame
    (or at the row's median depth when the frame has none): image width · Z / f − B, since the left
    image's first f·B/Z columns have no match in the right one and their stalks get no depth, so
    stalks_per_m counts and measures over the same stretch. start_m/end_m place that part on the row
    when the position is known.
    n_duplicates (frame -> boxes dropped as a second box on a stalk) fills the column of that name.
    Frames in ``blind`` had boxes but no stalk with a depth (no usable disparity): they saw no row
    in stereo, so they cover none (start_m/end_m and stalks_per_m NaN) rather than an empty stretch.
    """
    n_dup = n_duplicates or {}
    blind = blind or set()
    out = []
    for fr in frames.itertuples(index=False):
        if fr.frame in blind:
            out.append({"frame": fr.frame, "position_m": fr.position_m, "n_stalks": 0,
                        "n_duplicates": int(n_dup.get(fr.frame, 0)), "depth_m": math.nan, "footprint_m": math.nan,
                        "stalks_per_m": math.nan, "start_m": math.nan, "end_m": math.nan})
            continue
        s = stalks[stalks["frame"] == fr.frame]
        z = float(np.nanmedian(s["depth_m"])) if s["depth_m"].notna().any() else row_depth_m
        foot = fr.image_width * z / fx - baseline_m if math.isfinite(z) else math.nan
        left = (fx * baseline_m / row_depth_m - 0.5 - cx) * row_depth_m / fx
        right = (fr.image_width - 0.5 - cx) * row_depth_m / fx
        pos = fr.position_m
        a, b = sorted((pos + sign * left, pos + sign * right)) if math.isfinite(pos) else (math.nan, math.nan)
        out.append({
            "frame": fr.frame, "position_m": pos, "n_stalks": len(s), "n_duplicates": int(n_dup.get(fr.frame, 0)),
            "depth_m": z, "footprint_m": foot,
            "stalks_per_m": len(s) / foot if math.isfinite(foot) and foot > 0 else math.nan,
            "start_m": a, "end_m": b,
        })
    return pd.DataFrame(out, columns=FRAME_COLUMNS)


def merge_views(obs: pd.DataFrame, tol_m: float, depth_tol_m: float,
                full_view: np.ndarray | None = None) -> tuple[pd.DataFrame, np.ndarray]:
    """Group observations (frame, world_x_m, depth_m, width_mm) of the same physical stalk.

    Greedy in order along the row: an observation joins the nearest open group within the tolerances
    that has no observation from the same frame (one frame never sees one stalk twice). A group's
    position is the mean of its views seen in full (``full_view``; default: those with a width) where it
    has any. Returns the groups (TRACK_COLUMNS, position and depth in m, width in mm) and, per
    observation, its group's id.
    """
    order = np.argsort(obs["world_x_m"].to_numpy(), kind="stable")
    xs, zs = obs["world_x_m"].to_numpy(), obs["depth_m"].to_numpy()
    frames = obs["frame"].to_numpy()
    groups: list[dict] = []
    # A group's mean lies at or behind its latest member (the observations come in order along the
    # row), so once that member is more than tol behind, no later observation can join the group.
    # Groups are kept while they can; their means move as members join, so they are not in order.
    active: list[dict] = []
    label = np.full(len(obs), -1)
    for i in order:
        active = [g for g in active if xs[i] - g["last"] <= tol_m]
        best, best_dx = None, math.inf
        for g in reversed(active):   # the newest first: on a tie it wins, as before
            dx = abs(xs[i] - g["x"])
            if dx <= tol_m and abs(zs[i] - g["z"]) <= depth_tol_m and frames[i] not in g["frames"] and dx < best_dx:
                best, best_dx = g, dx
        if best is None:
            best = {"members": [], "frames": set(), "x": xs[i], "z": zs[i]}
            groups.append(best)
            active.append(best)
        best["last"] = xs[i]
        best["members"].append(i)
        best["frames"].add(frames[i])
        best["x"] = float(np.mean(xs[best["members"]]))
        best["z"] = float(np.mean(zs[best["members"]]))
    rows = []
    widths = obs["width_mm"].to_numpy() if "width_mm" in obs else np.full(len(obs), np.nan)
    if full_view is None:
        full_view = np.isfinite(widths)
    for gid, g in enumerate(sorted(groups, key=lambda g: g["x"])):
        m = g["members"]
        label[m] = gid
        wv = widths[m]
        full = full_view[m]
        # views measured in full locate the stalk best: a partly hidden view's centre is off to one side
        x = float(np.mean(xs[np.asarray(m)[full]])) if full.any() else g["x"]
        wv = wv[np.isfinite(wv)]
        rows.append({"row_stalk_id": gid, "position_m": x, "depth_m": g["z"], "n_views": len(m),
                     "width_mm": float(np.median(wv)) if wv.size else math.nan,
                     "frames": ";".join(sorted(map(str, g["frames"])))})
    return pd.DataFrame(rows, columns=TRACK_COLUMNS), label


def covered_length(intervals: list[tuple[float, float]], start: float, end: float) -> float:
    """Length in metres of [start, end] covered by the union of ``intervals``."""
    clipped = sorted((max(a, start), min(b, end)) for a, b in intervals if min(b, end) > max(a, start))
    total, cur_a, cur_b = 0.0, None, None
    for a, b in clipped:
        if cur_b is None or a > cur_b:
            if cur_b is not None:
                total += cur_b - cur_a
            cur_a, cur_b = a, b
        else:
            cur_b = max(cur_b, b)
    if cur_b is not None:
        total += cur_b - cur_a
    return total


def frame_intervals(frames: pd.DataFrame) -> list[tuple[float, float]]:
    """The stretches of row (start_m, end_m), metres, that the frames of a frames table saw in stereo."""
    return [(a, b) for a, b in zip(frames["start_m"], frames["end_m"]) if math.isfinite(a) and math.isfinite(b)]


def seen_stretches(intervals: list[tuple[float, float]], start: float, end: float) -> list[tuple[float, float]]:
    """``intervals`` clipped to [start, end] (metres), dropping those outside it; they may overlap."""
    return [(max(a, start), min(b, end)) for a, b in intervals if min(b, end) > max(a, start)]


def on_stretches(pos: np.ndarray, stretches: list[tuple[float, float]]) -> np.ndarray:
    """Boolean per position (metres along the row): inside one of ``stretches`` (start inclusive)."""
    pos = np.asarray(pos, float)
    inside = np.zeros(pos.shape, bool)
    for a, b in stretches:
        inside |= (pos >= a) & (pos < b)
    return inside


def plot_table(tracks: pd.DataFrame, frames: pd.DataFrame, plots: pd.DataFrame) -> pd.DataFrame:
    """Per plot: unique stalks, stalks per metre of covered row, and width statistics (mm)."""
    intervals = frame_intervals(frames)
    rows = []
    for pl in plots.itertuples(index=False):
        length = covered_length(intervals, pl.start_m, pl.end_m)
        seen = seen_stretches(intervals, pl.start_m, pl.end_m)
        # count only the stalks on the stretch of row the frames saw in stereo, as the length does
        inside = tracks[on_stretches(tracks["position_m"].to_numpy(), seen)]
        w = inside["width_mm"].dropna()
        rows.append({
            "plot_id": pl.plot_id, "start_m": pl.start_m, "end_m": pl.end_m,
            "covered_from_m": min(a for a, _ in seen) if seen else math.nan,
            "covered_to_m": max(b for _, b in seen) if seen else math.nan, "length_m": length,
            "stalks": len(inside), "stalks_per_m": len(inside) / length if length > 0 else math.nan,
            "n_measured": len(w), "width_mm_mean": float(w.mean()) if len(w) else math.nan,
            "width_mm_median": float(w.median()) if len(w) else math.nan,
            "width_mm_std": float(w.std()) if len(w) > 1 else math.nan,
        })
    return pd.DataFrame(rows, columns=PLOT_COLUMNS)


def count(stalks: pd.DataFrame, frames: pd.DataFrame, plots: pd.DataFrame | None, fx: float, cx: float,
          baseline_m: float, params: dict) -> dict[str, pd.DataFrame]:
    """Return {'frames': ..., 'row_stalks': ..., 'plots': ...}; the last two only when positions are known.

    ``stalks`` are stalks.csv rows; ``frames`` has frame, image_width, position_m (NaN if unknown).
    Without plots.csv, the whole covered row is one plot named 'row'.
    """
    p = {**DEFAULTS, **params}
    # frames whose boxes all lack a depth saw no stalk in stereo: they cover no row
    blind = set(stalks["frame"]) - set(stalks.loc[stalks["depth_m"].notna(), "frame"])
    s = stalks[(stalks["score"].fillna(1.0) >= p["min_score"]) & stalks["depth_m"].notna()]
    row_depth = row_depth_m(s["depth_m"].to_numpy(), p["row_depth_tol_m"])
    # the row in front of the camera; stalks of the rows behind, or with a wrong depth, are not counted
    s = s[(s["depth_m"] - row_depth).abs() <= p["row_depth_tol_m"]]
    dup = same_frame_duplicates(s, float(p["same_frame_tol_m"]), float(p["same_frame_depth_tol_m"]))
    n_dup = s.loc[dup, "frame"].value_counts().to_dict()
    s = s[~dup]
    row_depth = float(np.median(s["depth_m"])) if len(s) else math.nan
    sign = along_row_sign(p["camera_looks"])
    ft = frame_table(s, frames, fx, cx, baseline_m, row_depth, sign, n_dup, blind)
    result = {"frames": ft}
    positioned = frames[frames["position_m"].notna()]
    if len(positioned) == 0 or not math.isfinite(row_depth):
        return result
    pos = dict(zip(positioned["frame"], positioned["position_m"]))
    obs = s[s["frame"].isin(pos)].copy()
    obs["world_x_m"] = obs["frame"].map(pos) + sign * obs["x_m"]
    obs = obs[obs["world_x_m"].notna()].reset_index(drop=True)
    width = obs["width_mm"].where(obs["status"] == "ok")
    full = obs["status"].isin(FULL_VIEW_STATUSES).to_numpy()   # includes widths left out for a low score
    tracks, _ = merge_views(obs.assign(width_mm=width), p["merge_tol_m"], p["merge_depth_tol_m"], full)
    result["row_stalks"] = tracks
    if plots is None:
        lo, hi = ft["start_m"].min(), ft["end_m"].max()
        plots = pd.DataFrame([{"plot_id": "row", "start_m": lo, "end_m": hi}])
    result["plots"] = plot_table(tracks, ft, plots)
    return result
