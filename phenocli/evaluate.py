"""Compare a run's reports with ground truth: widths matched by box, stalks per metre per plot.

Truth comes as the generator writes it (COCO with ``diameter_mm`` per annotation, ``row.csv`` with
the row's stalks) or as a user's own labels in the same form.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from .detections import Detection, stalk_categories
from .errors import PhenoError
from .inputs import frame_name_of
from .metrics import box_iou, detection_metrics, pixel_counts, pixel_metrics
from .stages.count import frame_intervals, on_stretches, seen_stretches


OUTPUTS = ("metrics.csv", "width_errors.csv", "plots.csv", "width_scatter.png", "width_errors.png",
           "counts_per_plot.png", "evaluation.json")
SCORED = ("stalks.csv", "detections.json", "frames.csv", "plots.csv", "row_stalks.csv")   # the run's files it reads


def _scored_sha256(run_dir: Path) -> dict[str, str]:
    from .reports import sha256_file
    return {name: sha256_file(Path(run_dir) / name) for name in SCORED if (Path(run_dir) / name).is_file()}


def clear_stale_evaluation(run_dir: Path, redone: bool) -> str | None:
    """Remove ``run_dir``/evaluation/ (the figures ``phenocli evaluate`` writes there by default)
    when the run's files it scored have changed since (``redone``: frames were processed again, for
    an evaluation that predates the record of those files); return the warning to give, or None.
    Figures of an earlier run's outputs must not pass for this run's."""
    folder = Path(run_dir) / "evaluation"
    record = folder / "evaluation.json"
    if not record.is_file():
        return None
    try:
        scored = json.loads(record.read_text()).get("scored_sha256")
    except (OSError, ValueError):
        scored = None
    if scored is None and not redone or scored is not None and scored == _scored_sha256(run_dir):
        return None
    for name in OUTPUTS:
        (folder / name).unlink(missing_ok=True)
    return (f"{folder}: removed the evaluation of this run's earlier outputs, which have changed since "
            "(run phenocli evaluate again)")


def check_truth_coco(path: Path) -> dict:
    """The parsed COCO truth; PhenoError naming ``path`` unless the evaluation can read it (images
    with id, file_name, width and height; annotations with a bbox on a listed image)."""
    from .errors import PhenoError
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "truth file not found")
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PhenoError(path, f"not a COCO JSON file: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) \
            or not isinstance(data.get("annotations"), list):
        raise PhenoError(path, "not a COCO file: it needs lists 'images' and 'annotations'")
    ids = set()
    for i, im in enumerate(data["images"]):
        missing = [k for k in ("id", "file_name", "width", "height") if not isinstance(im, dict) or k not in im]
        if missing:
            raise PhenoError(path, f"images[{i}] has no {', '.join(missing)}")
        ids.add(im["id"])
    for i, a in enumerate(data["annotations"]):
        bbox = a.get("bbox") if isinstance(a, dict) else None
        if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(v, (int, float)) for v in bbox)):
            got = "has no bbox" if bbox is None else f"has bbox {json.dumps(bbox)[:60]}, not"
            raise PhenoError(path, f"annotations[{i}] {got} [x, y, width, height]")
        if not isinstance(a.get("image_id"), (int, str)) or a.get("image_id") not in ids:
            raise PhenoError(path, f"annotations[{i}] is on image_id {a.get('image_id')!r}, which images does not list")
        if "id" not in a:
            raise PhenoError(path, f"annotations[{i}] has no id")
        d = a.get("diameter_mm")
        if d is not None and not (isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d) and d > 0):
            raise PhenoError(path, f"annotations[{i}] has diameter_mm {d!r}: give a width in mm > 0, or null "
                                   "for a stalk not measured")
    return data


def read_truth_row(path: Path) -> pd.DataFrame:
    """The row's true stalks (a CSV with a numeric position_m column, metres along the row)."""
    from .errors import PhenoError
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "row truth file not found")
    try:
        row = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise PhenoError(path, f"not a CSV file: {str(exc).splitlines()[0]}") from None
    if "position_m" not in row.columns:
        raise PhenoError(path, "has no position_m column (the stalks' places along the row, metres)")
    pos = pd.to_numeric(row["position_m"], errors="coerce")
    if pos.isna().any():
        raise PhenoError(path, f"position_m is not a number on line {int(pos.isna().to_numpy().argmax()) + 2}")
    return row.assign(position_m=pos)


def truth_boxes(coco_path: Path, data: dict | None = None) -> pd.DataFrame:
    """Truth annotations as a table: frame, ann_id, x1, y1, x2, y2 and any extra keys (diameter_mm, …).
    ``data``: the file already parsed (it is then not read again)."""
    data = json.loads(Path(coco_path).read_text()) if data is None else data
    names = {im["id"]: frame_name_of(im["file_name"]) for im in data["images"]}
    rows = []
    for a in data["annotations"]:
        x, y, w, h = a["bbox"]
        extra = {k: v for k, v in a.items() if k not in ("bbox", "segmentation", "image_id", "id", "category_id", "iscrowd")}
        rows.append({"frame": names[a["image_id"]], "ann_id": a["id"], "x1": x, "y1": y, "x2": x + w, "y2": y + h, **extra})
    # the columns even without annotations (a labelled set with no stalk in it)
    return pd.DataFrame(rows, columns=None if rows else ["frame", "ann_id", "x1", "y1", "x2", "y2"])


def match_by_box(pred: pd.DataFrame, truth: pd.DataFrame, min_iou: float = 0.5) -> pd.DataFrame:
    """Greedy one-to-one matching per frame by IoU. Returns pairs: pred_index, truth_index, iou."""
    pairs = []
    cols = ["x1", "y1", "x2", "y2"]
    for frame, t in truth.groupby("frame"):
        p = pred[pred["frame"] == frame]
        if p.empty:
            continue
        iou = box_iou(p[cols].to_numpy(float), t[cols].to_numpy(float))
        used_p, used_t = set(), set()
        for flat in np.argsort(-iou, axis=None):
            i, j = np.unravel_index(flat, iou.shape)
            if iou[i, j] < min_iou:
                break
            if i in used_p or j in used_t:
                continue
            used_p.add(i), used_t.add(j)
            pairs.append((p.index[i], t.index[j], float(iou[i, j])))
    return pd.DataFrame(pairs, columns=["pred_index", "truth_index", "iou"])


def width_errors(stalks: pd.DataFrame, truth: pd.DataFrame, min_iou: float = 0.5) -> pd.DataFrame:
    """Per stalk box matched to a true box: frame, stalk_id (the run's, as in its stalks.csv),
    truth_stalk_id and truth_ann_id (the truth annotation's stalk_id and id, where it has them), status,
    width_mm, true_mm, error_mm (measured − true), mm;
    true_mm and error_mm are NaN for a true box without ``diameter_mm`` (a stalk not measured by hand).

    Boxes with a width (status ok) are matched first, so a box left unmeasured on the same stalk (a
    duplicate, a shared axis) cannot take the true box from the measured one; the rest are then
    matched to the true boxes left.
    """
    ok = (stalks["status"] == "ok").to_numpy()
    first = match_by_box(stalks[ok], truth, min_iou)
    rest = match_by_box(stalks[~ok], truth.drop(index=first["truth_index"]), min_iou)
    pairs = pd.concat([first, rest], ignore_index=True).sort_values("pred_index") if len(rest) else first
    rows = []
    for pr in pairs.itertuples(index=False):
        s, t = stalks.loc[pr.pred_index], truth.loc[pr.truth_index]
        true_mm = t.get("diameter_mm")      # labels without calipers' widths: NaN, no error
        true_mm = math.nan if true_mm is None or pd.isna(true_mm) else float(true_mm)
        rows.append({"frame": s["frame"], "stalk_id": s.get("stalk_id"), "truth_stalk_id": t.get("stalk_id"),
                     "truth_ann_id": t.get("ann_id"), "status": s["status"],
                     "width_mm": s["width_mm"], "true_mm": true_mm,
                     "error_mm": s["width_mm"] - true_mm, "width_mm_paper": s["width_mm_paper"],
                     "x_m": s["x_m"]})
    return pd.DataFrame(rows, columns=["frame", "stalk_id", "truth_stalk_id", "truth_ann_id", "status", "width_mm",
                                       "true_mm", "error_mm", "width_mm_paper", "x_m"])


def width_summary(errors: pd.DataFrame) -> dict:
    """MAE, RMSE and bias in mm over stalks with a measured width, and how many were measured."""
    e = errors["error_mm"].dropna()
    return {"n_matched": len(errors), "n_measured": len(e),
            "mae_mm": float(e.abs().mean()) if len(e) else math.nan,
            "rmse_mm": float(np.sqrt((e ** 2).mean())) if len(e) else math.nan,
            "bias_mm": float(e.mean()) if len(e) else math.nan}


def _read_names_csv(path: Path, key: str) -> pd.DataFrame:
    """A run's table keyed by names (frame, plot_id): a frame named "NA" or "null" is a name, not a gap;
    only empty cells are missing, as the run writes them."""
    return pd.read_csv(path, dtype={key: str}, keep_default_na=False, na_values=[""])


def count_errors(plots: pd.DataFrame, truth_row: pd.DataFrame, frames: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per plot: measured and true stalks, both per metre of the row the frames saw, and the relative error (%).

    The truth is counted over the same stretches of row as the run counted: with ``frames`` (the
    run's frames.csv, start_m/end_m per frame) the union of the frames' stretches inside the plot,
    so a stalk in a gap no frame saw is not held against the count; without it, covered_from_m to
    covered_to_m, for plots the frames saw without a gap (length_m the whole covered span): where the
    span is longer, the gaps' places are unknown, and counting the truth over the span but per metre of
    the seen length would hold the gaps' stalks against the count. Such a plot, and a plot no frame
    saw, has NaN true stalks; the error is NaN where no stalk is true.
    """
    out = plots[["plot_id", "start_m", "end_m", "covered_from_m", "covered_to_m", "length_m", "stalks"]].copy()
    pos = truth_row["position_m"].to_numpy(float)
    if frames is not None:
        intervals = frame_intervals(frames)
        stretches = [seen_stretches(intervals, a, b) for a, b in zip(out["start_m"], out["end_m"])]
    else:
        stretches = [[(a, b)] if b > a else [] for a, b in zip(out["covered_from_m"], out["covered_to_m"])]
    length = out["length_m"].to_numpy(float)
    seen = np.isfinite(length) & (length > 0) & np.array([bool(s) for s in stretches])
    if frames is None:
        span = (out["covered_to_m"] - out["covered_from_m"]).to_numpy(float)
        seen &= np.abs(length - span) <= 1e-4    # m: the CSV keeps lengths to 0.01 mm; gaps are wider
    out["stalks_per_m"] = np.where(seen, out["stalks"] / np.where(seen, length, 1.0), np.nan)
    true = np.array([np.count_nonzero(on_stretches(pos, s)) if ok else np.nan for s, ok in zip(stretches, seen)], float)
    out["true_stalks"] = pd.array([int(t) if ok else None for t, ok in zip(true, seen)], dtype="Int64")
    out["true_stalks_per_m"] = np.where(seen, true / np.where(seen, length, 1.0), np.nan)
    true_rate = np.where(true > 0, out["true_stalks_per_m"], np.nan)
    out["error_pct"] = 100.0 * (out["stalks_per_m"] - true_rate) / true_rate
    return out


def load_coco_detections(path: Path, data: dict | None = None) -> dict[str, list[Detection]]:
    """{frame: detections} of any COCO file (scores default to 1), without checking against a folder;
    ``data``: the file already parsed."""
    data = json.loads(Path(path).read_text()) if data is None else data
    names = {im["id"]: frame_name_of(im["file_name"]) for im in data["images"]}
    out: dict[str, list[Detection]] = {n: [] for n in names.values()}
    for a in data["annotations"]:
        x, y, w, h = a["bbox"]
        seg = a.get("segmentation")
        out[names[a["image_id"]]].append(Detection(
            a["id"], x, y, x + w, y + h, 1.0 if a.get("score") is None else float(a["score"]),
            seg if isinstance(seg, list) and seg else None, seg if isinstance(seg, dict) else None, Path(path)))
    return out


def _mask(det: Detection, h: int, w: int) -> np.ndarray:
    m = det.mask(h, w)
    return m if m is not None else np.zeros((h, w), bool)


def detection_figures(pred: dict[str, list[Detection]], truth: dict[str, list[Detection]], sizes: dict[str, tuple],
                      iou: float = 0.5, score_threshold: float = 0.5) -> dict:
    """Box precision, recall, F1 and AP at ``iou``; pixel IoU/precision/recall/F1 of the masks of matched boxes.

    ``sizes`` gives each frame's (height, width). Mask figures pool pixels over matched pairs, so a
    missed stalk costs recall in the box figures, not here.
    """
    from .metrics import match_boxes
    triples, tp, n_pairs = [], [0, 0, 0], 0
    for name, gts in truth.items():
        ps = [d for d in pred.get(name, [])]
        pb = np.array([[d.x1, d.y1, d.x2, d.y2] for d in ps]).reshape(-1, 4)
        sc = np.array([d.score for d in ps])
        gb = np.array([[d.x1, d.y1, d.x2, d.y2] for d in gts]).reshape(-1, 4)
        triples.append((pb, sc, gb))
        keep = sc >= score_threshold
        hit, match = match_boxes(pb[keep], sc[keep], gb, iou)
        h, w = sizes[name]
        kept = [d for d, k in zip(ps, keep) if k]
        for d, ok, j in zip(kept, hit, match):
            if ok and (d.polygons or d.rle is not None) and (gts[j].polygons or gts[j].rle is not None):
                c = pixel_counts(_mask(d, h, w), _mask(gts[j], h, w))
                tp = [a + b for a, b in zip(tp, c)]
                n_pairs += 1
    out = {f"det_{k}": v for k, v in detection_metrics(triples, iou, score_threshold).items()}
    # no predicted masks at all (boxes only): mask figures are unknown, not perfect
    out.update({f"mask_{k}": (v if n_pairs else math.nan) for k, v in pixel_metrics(*tp).items()})
    return out


def r_squared(measured, truth) -> float:
    """Coefficient of determination of ``measured`` against ``truth`` (1 − SS_res / SS_tot)."""
    m, t = np.asarray(measured, float), np.asarray(truth, float)
    ss_tot = float(((t - t.mean()) ** 2).sum())
    return 1.0 - float(((m - t) ** 2).sum()) / ss_tot if ss_tot > 0 else math.nan


def _run_record(run_dir: Path) -> dict:
    """The run's run.json, read once for what the evaluation takes from it ({} without one)."""
    try:
        run = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return {}
    return run if isinstance(run, dict) else {}


def _run_input_folder(run: dict) -> Path | None:
    """The input folder a run's run.json (``run``, parsed) names (None without one)."""
    folder = (run.get("inputs") or {}).get("folder") if isinstance(run.get("inputs"), dict) else None
    return Path(folder) if isinstance(folder, str) else None


def _image_beside(folders: list[Path], rel: str) -> Path | None:
    return next((f / rel for f in folders if (f / rel).is_file()), None)


def other_images(source: Path | None, truth_coco: Path, data: dict, names: list[str], tries: int = 3) -> str | None:
    """A note when the truth's images are not the run's frames although they share names: frame
    names such as frame_0000 repeat from row to row and task to task, so another row's truth
    would be scored by name alone. Compares the first ``tries`` scored frames whose image is found
    both beside the truth (as its file_name says) and in the run's input folder (``source``)."""
    if source is None:
        return None
    truth_dir = Path(truth_coco).parent
    beside = [truth_dir.parent, truth_dir, truth_dir / "images"]
    by_name = {frame_name_of(im["file_name"]): str(im["file_name"]).replace("\\", "/") for im in data["images"]}
    looked = compared = differ = 0
    example = None
    for name in names:
        t = _image_beside(beside, by_name.get(name, ""))
        if t is None:       # (a cheap test: the input folder is globbed only for frames the truth has beside it)
            continue
        r = next((p for pat in (f"left/{name}.*", f"{name}_left.*", f"images/{name}.*", f"{name}.*")
                  for p in sorted(Path(source).glob(pat)) if p.is_file()), None)
        looked += 1
        if r is not None:
            compared += 1
            if t.resolve() != r.resolve() and (t.stat().st_size != r.stat().st_size or t.read_bytes() != r.read_bytes()):
                differ += 1
                example = example or (t, r)
        if looked == tries:
            break
    if compared and differ == compared:
        return (f"the truth's images are not the run's frames, though their names agree (e.g. {example[0]} and "
                f"{example[1]} differ): is it another folder's truth? The figures compare other images")
    return None


def _run_height_cm(run: dict) -> float | None:
    """The height (cm above the ground) a run measured widths at, from its run.json (``run``,
    parsed); None unknown."""
    try:
        stages = run["config"]["stages"]
        return float(next(st["width"]["height_cm"] for st in stages if "width" in st))
    except (ValueError, KeyError, TypeError, StopIteration):
        return None


def _truth_height_cm(truth_coco: Path, data: dict) -> float | None:
    """The height (cm) the truth's diameter_mm were taken at: the COCO info's ``diameter_height_cm``,
    else the ``measure_height_cm`` of a scene.json beside it (as ``phenocli synth`` writes); None unknown."""
    info = data.get("info") if isinstance(data.get("info"), dict) else {}
    try:
        if info.get("diameter_height_cm") is not None:
            return float(info["diameter_height_cm"])
        return float(json.loads((Path(truth_coco).parent / "scene.json").read_text())["measure_height_cm"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _check_sizes(run_dets: dict | None, truth_coco: Path, data: dict) -> None:
    """PhenoError naming the truth when it labels one of the run's frames (``run_dets``: its
    detections.json, parsed) at another image size: its boxes would match none of the run's there,
    and the figures would read as a failed detector (or, for every frame, truth of other images)."""
    try:
        ran = {frame_name_of(im["file_name"]): (im["width"], im["height"]) for im in run_dets["images"]}
    except (KeyError, TypeError):
        return
    both = [(n, (im.get("width"), im.get("height")), ran[n]) for im in data["images"]
            if (n := frame_name_of(im["file_name"])) in ran]
    wrong = [b for b in both if b[1] != b[2]]
    if wrong:
        name, (tw, th), (rw, rh) = wrong[0]
        every = len(wrong) == len(both)
        raise PhenoError(Path(truth_coco), f"labels {name} at {tw}×{th}, "
                         + (f"the run's frames are {rw}×{rh}: is it the truth of images at another size?" if every else
                            f"the run's frame is {rw}×{rh} ({len(wrong)} of the {len(both)} frames both list "
                            "differ so): fix its images' width and height"))


def _runs_inside(folder: Path) -> str:
    """' (it holds the runs of a batch: a, b, …; evaluate one)' for a batch's OUT, else ''."""
    runs = sorted(p.name for p in folder.iterdir()
                  if p.is_dir() and ((p / "stalks.csv").exists() or (p / "detections.json").exists()))
    return f" (it holds the runs of a batch: {', '.join(runs[:3])}{', …' if len(runs) > 3 else ''}; evaluate one)" \
        if runs else ""


def evaluate_run(run_dir: Path, truth_coco: Path, row_csv: Path | None, out: Path,
                 label: str | None = None) -> pd.DataFrame:
    """Compare a run's outputs with the truth and write OUT/metrics.csv, the per-item tables and PNG charts.

    Returns the metrics in long format (metric, value, unit), with ``attrs["notes"]`` naming figures
    left out for want of truth (no ``diameter_mm``, no plots.csv). Detections come from the run's
    detections.json when it has one (learned boxes and masks), else from its stalks.csv boxes.
    Only frames both the run and the truth list are scored (``det_n_frames``); truth naming none of
    the run's frames, or an ``out`` that would overwrite an input, is a PhenoError.
    """
    import cv2

    from .atomic import atomic_write_bytes, check_out_folder
    from .errors import PhenoError
    from .plots import histogram, paired_bars, scatter_vs_truth
    from .reports import atomic_write_csv, read_stalks_csv

    from . import __version__
    from .reports import atomic_write_json, sha256_file

    run_dir, out = Path(run_dir), Path(out)
    stalks_path = run_dir / "stalks.csv"
    if not run_dir.is_dir():
        raise PhenoError(run_dir, "run folder does not exist" if not run_dir.exists() else "is a file, not a run folder")
    if not (run_dir / "detections.json").exists() and not stalks_path.exists():
        what = (" (it is a `phenocli stems` run: score stems with `phenocli stems --truth`)"
                if (run_dir / "stems.csv").exists() else
                " (a run into it has not finished: run it again to finish, and then evaluate)"
                if (run_dir / ".phenocli" / "state.json").exists() else _runs_inside(run_dir))
        raise PhenoError(run_dir, f"not a phenocli run folder: no detections.json or stalks.csv{what}")
    # every input checked, and every figure made, before anything in OUT is removed or written
    data = check_truth_coco(truth_coco)
    # the truth's stalks: a labelled set with leaves beside them must not score leaves as missed stalks
    keep = stalk_categories(data, Path(truth_coco), label)
    if keep is not None:
        data = {**data, "annotations": [a for a in data["annotations"] if a.get("category_id") in keep]}
    det_path = run_dir / "detections.json"
    # parsed once: it can hold every frame's masks
    run_dets = json.loads(det_path.read_text()) if det_path.exists() else None
    _check_sizes(run_dets, truth_coco, data)
    run = _run_record(run_dir)
    run_h, truth_h = _run_height_cm(run), _truth_height_cm(truth_coco, data)
    truth_row = read_truth_row(row_csv) if row_csv is not None else None
    check_out_folder(out)
    inputs = [Path(truth_coco)] + ([Path(row_csv)] if row_csv is not None else []) + [
        run_dir / n for n in ("stalks.csv", "detections.json", "plots.csv", "frames.csv", "run.json")]
    written = {(out / name).resolve() for name in OUTPUTS}
    clash = next((p for p in inputs if p.exists() and p.resolve() in written), None)
    if clash is not None:
        raise PhenoError(out, f"--out would overwrite {clash}, which the evaluation reads: give another folder "
                              "(the default is RUN/evaluation)")
    source = _run_input_folder(run)
    if source is not None and source.resolve() == out.resolve():
        raise PhenoError(out, "--out is the folder the run read its frames from: its plots.csv would be "
                              "replaced; give another folder (the default is RUN/evaluation)")
    truth = load_coco_detections(truth_coco, data)
    sizes = {frame_name_of(im["file_name"]): (im["height"], im["width"]) for im in data["images"]}
    stalks = read_stalks_csv(stalks_path) if stalks_path.exists() else None   # read once: boxes and widths
    if run_dets is not None:
        pred = load_coco_detections(det_path, run_dets)
    else:
        s = stalks
        frames_csv = run_dir / "frames.csv"
        if frames_csv.exists():
            done = list(_read_names_csv(frames_csv, "frame")["frame"])
        else:   # the per-frame tables: a frame with no stalk found is scored too (its misses count)
            failures = run_dir / "failures.csv"
            failed = set(_read_names_csv(failures, "frame")["frame"]) if failures.exists() else set()
            done = sorted({p.stem for p in (run_dir / "stalks").glob("*.csv")} - failed) or list(s["frame"])
        pred = {name: [] for name in done}
        for r in s.itertuples(index=False):
            pred.setdefault(r.frame, []).append(Detection(r.det_id, r.x1, r.y1, r.x2, r.y2, r.score))
    # score only the frames this run processed (a run over part of a labelled set is common)
    truth = {k: v for k, v in truth.items() if k in pred}
    if not pred:
        raise PhenoError(run_dir, "the run holds no processed frame to score (did every frame fail? see "
                                  "failures.csv)")
    if not truth:
        raise PhenoError(Path(truth_coco), f"names none of the run's {len(pred)} frame(s) (the run has "
                                           f"{sorted(pred)[0]!r}, the truth {sorted(sizes)[0] if sizes else 'no image'!r}): "
                                           "is it the truth of another folder?")
    rows = [(k, v, "") for k, v in detection_figures(pred, truth, sizes).items()]
    rows.append(("det_n_frames", len(truth), ""))
    files: dict[str, object] = {}     # name in OUT -> DataFrame (CSV) or PNG image
    notes = []
    if (other := other_images(source, truth_coco, data, sorted(truth))) is not None:
        notes.append(other)
    if stalks is not None:
        tb = truth_boxes(truth_coco, data)
        tb = tb[tb["frame"].isin(list(pred))]
        errs = width_errors(stalks, tb)
        ok = errs[errs["status"] == "ok"]
        summ = width_summary(ok)
        rows += [("width_mae", summ["mae_mm"], "mm"), ("width_rmse", summ["rmse_mm"], "mm"),
                 ("width_bias", summ["bias_mm"], "mm"), ("width_n_measured", summ["n_measured"], ""),
                 ("width_n_matched", len(errs), "")]
        files["width_errors.csv"] = errs
        if run_h is not None and truth_h is not None and abs(run_h - truth_h) > 0.5:
            notes.append(f"the run measured at {run_h:g} cm above the ground, the truth's diameters are at "
                         f"{truth_h:g} cm: the width errors include the stalks' taper between the two")
        if "diameter_mm" in tb.columns and tb["diameter_mm"].notna().any():
            scored = ok[ok["true_mm"].notna()]
            files["width_scatter.png"] = scatter_vs_truth(scored["true_mm"], scored["width_mm"], "stalk width", "mm")
            files["width_errors.png"] = histogram(scored["error_mm"], "width error (measured - true)", "mm")
        elif len(tb):
            notes.append("no width figures: the truth's annotations on these frames have no diameter_mm")
    if truth_row is not None and not (run_dir / "plots.csv").exists():
        notes.append("no count figures: the run has no plots.csv (run count or width with frames.csv)")
    if truth_row is not None and (run_dir / "plots.csv").exists():
        frames_csv = run_dir / "frames.csv"
        frames = _read_names_csv(frames_csv, "frame") if frames_csv.exists() else None
        ce = count_errors(_read_names_csv(run_dir / "plots.csv", "plot_id"), truth_row, frames)
        files["plots.csv"] = ce
        gaps = ce["true_stalks"].isna() & (ce["length_m"] > 0)
        if frames is None and gaps.any():
            notes.append(f"{int(gaps.sum())} plot(s) not scored for counts: the run has no frames.csv to say "
                         "where the gaps between its frames lie")
        seen = ce[ce["true_stalks"].notna()]   # plots no frame saw have nothing to compare
        seen = seen.assign(true_stalks=seen["true_stalks"].astype(int))
        tot_m, tot_t, length = int(seen["stalks"].sum()), int(seen["true_stalks"].sum()), float(seen["length_m"].sum())
        rows += [("row_stalks_per_m", tot_m / length if length > 0 else math.nan, "stalks/m"),
                 ("row_true_stalks_per_m", tot_t / length if length > 0 else math.nan, "stalks/m"),
                 ("row_count_error", 100.0 * (tot_m - tot_t) / tot_t if tot_t else math.nan, "%"),
                 ("plot_count_mae", float((seen["stalks"] - seen["true_stalks"]).abs().mean()) if len(seen) else math.nan,
                  "stalks"),
                 ("plot_count_r2", r_squared(seen["stalks"], seen["true_stalks"]) if len(seen) else math.nan, "")]
        files["counts_per_plot.png"] = paired_bars(list(seen["plot_id"]), seen["stalks"], seen["true_stalks"],
                                                   "stalks per plot (filled: measured)", "stalks")
    metrics = pd.DataFrame(rows, columns=["metric", "value", "unit"])
    run_json = run_dir / "run.json"
    record = {
        "phenocli_version": __version__, "run_dir": str(run_dir),
        "run_json_sha256": sha256_file(run_json) if run_json.exists() else None,
        "truth": str(truth_coco), "truth_sha256": sha256_file(Path(truth_coco)),
        "row": str(row_csv) if row_csv is not None else None,
        "row_sha256": sha256_file(Path(row_csv)) if row_csv is not None else None,
        "truth_label": label,
        "run_height_cm": run_h, "truth_height_cm": truth_h,
        "match_iou": 0.5, "det_score_threshold": 0.5,   # detection_figures and width_errors as called above
        "frames_scored": len(truth), "notes": notes,
        "scored_sha256": _scored_sha256(run_dir),    # a rerun whose outputs differ removes this evaluation
        "weights": run.get("weights"),
    }
    for name in OUTPUTS:   # figures of an earlier evaluation in this folder must not pass for this one's
        (out / name).unlink(missing_ok=True)
    for name, item in files.items():
        if isinstance(item, pd.DataFrame):
            atomic_write_csv(item, out / name)
        else:
            atomic_write_bytes(out / name, cv2.imencode(".png", item)[1].tobytes())
    atomic_write_csv(metrics, out / "metrics.csv")
    atomic_write_json(record, out / "evaluation.json")
    metrics.attrs["notes"] = notes
    metrics.attrs["written"] = ["metrics.csv", *files, "evaluation.json"]
    return metrics
