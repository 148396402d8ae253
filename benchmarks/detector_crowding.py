"""How crowding limits box detection on generated rows: the NMS cap, and the detector against it.

    .venv/bin/python benchmarks/detector_crowding.py SCENE [SCENE ...] [--detector weights/detector.pt]
                                                    [--nms 0.2 0.3 0.5] [--sizes 480 640]

Stalks that lean and cross have boxes that overlap: a final NMS at IoU t removes one of any two
boxes overlapping by more than t, however good the detector. The first table runs the *true*
boxes through NMS (larger visible area first) and prints the recall that survives: the ceiling
for any box detector at that threshold; beside it the same for band NMS (phenocli.models.lean),
with each true box's lean read from its true mask. A line after it does the same for an NMS on
the stalks' true centre lines (:func:`axis_nms`): how exactly a detector that predicted each
stalk's axis, not its box, would have to place it. The second runs the detector at each
threshold (box NMS for a one-class detector, band NMS for a lean-class one) and internal image
size and prints P/R/F1 at IoU 0.5, so the gap to the ceiling is visible. Before it, a line runs the
detector with its final NMS off and prints, per score floor, the fraction of true boxes that some
candidate at that score covers at IoU 0.5: the recall a perfect duplicate remover could reach
there. Where it is far above the detector's recall, the stalks are lost to duplicate removal;
where it is close, to scoring.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torchvision

from phenocli.detections import rasterize_polygons
from phenocli.metrics import box_iou, match_boxes, precision_recall_f1
from phenocli.models.detector import LeanRoIHeads, detect, final_nms_off
from phenocli.models.lean import band_nms, lean_of_mask
from phenocli.models.weights import sha256_file
from phenocli.stages.detect import load_model, weights_path


def true_stalks(scene: Path, lines: bool = True) -> list[tuple]:
    """Per frame of a synth scene: (image path, true boxes x1 y1 x2 y2 px, visible areas px, leans,
    centre lines N×3 slope, intercept, thickness px (:func:`centre_line`); without ``lines`` the
    first four only). The COCO file is read once and each stalk's mask rasterised once for both
    its lean and its line."""
    coco = json.loads((scene / "truth" / "coco.json").read_text())
    by_image: dict[int, list[dict]] = {}
    for a in coco["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    out = []
    for im in coco["images"]:
        anns = by_image.get(im["id"], [])
        masks = [rasterize_polygons(a["segmentation"], im["height"], im["width"]) for a in anns]
        boxes = np.array([[a["bbox"][0], a["bbox"][1], a["bbox"][0] + a["bbox"][2], a["bbox"][1] + a["bbox"][3]]
                          for a in anns], np.float64).reshape(-1, 4)
        frame = (scene / im["file_name"], boxes, np.array([a["area"] for a in anns], np.float64),
                 np.array([lean_of_mask(m) for m in masks], np.int64))
        if lines:
            frame += (np.array([centre_line(m) for m in masks], np.float64).reshape(-1, 3),)
        out.append(frame)
    return out


def truth_frames(scene: Path) -> list[tuple[Path, np.ndarray, np.ndarray, np.ndarray]]:
    """(image path, true boxes x1 y1 x2 y2 px, visible areas px, leans) per frame of a synth scene."""
    return true_stalks(scene, lines=False)


def nms_ceiling(frames, threshold: float) -> float:
    """Fraction of true boxes that survive NMS at ``threshold`` when the true boxes are the input."""
    kept = total = 0
    for _, boxes, areas, _ in frames:
        if len(boxes):
            kept += len(torchvision.ops.nms(torch.from_numpy(boxes).float(), torch.from_numpy(areas).float(),
                                            threshold))
        total += len(boxes)
    return kept / max(total, 1)


def band_ceiling(frames, threshold: float, fraction: float) -> float:
    """Fraction of true boxes that survive band NMS at ``threshold`` (true leans, larger area first)."""
    kept = sum(len(band_nms(b, a, lean, threshold, fraction)) for _, b, a, lean in frames)
    return kept / max(sum(len(b) for _, b, _, _ in frames), 1)


def centre_line(mask: np.ndarray) -> tuple[float, float, float]:
    """(slope, intercept, thickness) of a stalk's centre line from its bool mask: the least-squares
    line x = slope·y + intercept (px) through the mean column of each mask row, and the mean
    number of mask pixels per row (px). (0, x, n) for a mask of one row; NaNs for an empty one."""
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return float("nan"), float("nan"), float("nan")
    rows, inv = np.unique(ys, return_inverse=True)
    centres = np.bincount(inv, weights=xs) / np.bincount(inv)
    thickness = xs.size / rows.size
    if rows.size < 2:
        return 0.0, float(centres[0]), float(thickness)
    slope, intercept = np.polyfit(rows.astype(np.float64), centres, 1)
    return float(slope), float(intercept), float(thickness)


def axis_nms(boxes: np.ndarray, lines: np.ndarray, scores: np.ndarray, distance: float) -> np.ndarray:
    """Indices kept, best score first, by a greedy NMS on stalk centre lines instead of boxes: a box
    is a duplicate of a kept one when their vertical extents overlap by at least half the shorter
    one and, over that overlap, their centre lines (``lines`` N×3 slope, intercept, thickness) lie
    on average closer than ``distance`` × the thicker stalk's thickness."""
    keep: list[int] = []
    for i in np.argsort(-np.asarray(scores, np.float64), kind="stable"):
        dup = False
        for j in keep:
            y0, y1 = max(boxes[i, 1], boxes[j, 1]), min(boxes[i, 3], boxes[j, 3])
            if y1 - y0 < 0.5 * min(boxes[i, 3] - boxes[i, 1], boxes[j, 3] - boxes[j, 1]):
                continue
            y = np.linspace(y0, y1, 9)
            gap = np.abs((lines[i, 0] - lines[j, 0]) * y + lines[i, 1] - lines[j, 1]).mean()
            if gap < distance * max(lines[i, 2], lines[j, 2]):
                dup = True
                break
        if not dup:
            keep.append(int(i))
    return np.array(keep, np.int64)


def axis_ceiling(frames, lines: list[np.ndarray], distance: float) -> float:
    """Fraction of true boxes that survive :func:`axis_nms` on their true centre lines (larger
    visible area first): the ceiling for a detector that placed every stalk's axis exactly."""
    kept = sum(len(axis_nms(b, ln, a, distance)) for (_, b, a, _), ln in zip(frames, lines))
    return kept / max(sum(len(b) for _, b, _, _ in frames), 1)


def candidate_coverage(truths: list[np.ndarray], candidates: list[np.ndarray], floors) -> list[float]:
    """Per score floor, the fraction of true boxes (x1 y1 x2 y2 px, one array per frame) overlapped at
    IoU >= 0.5 by at least one candidate (x1 y1 x2 y2 score rows) scoring at least that floor."""
    n = sum(len(t) for t in truths)
    out = []
    for floor in floors:
        covered = 0
        for t, c in zip(truths, candidates):
            c = c[c[:, 4] >= floor]
            if len(t) and len(c):
                covered += int((box_iou(t, c[:, :4]) >= 0.5).any(axis=1).sum())
        out.append(covered / max(n, 1))
    return out


def raw_candidates(model, images: list[np.ndarray], floor: float = 0.05) -> list[np.ndarray]:
    """The detector's raw candidates (:func:`phenocli.models.detector.final_nms_off`) scoring at least
    ``floor``: N×5 (x1 y1 x2 y2 score) per image."""
    with final_nms_off(model, floor):
        return [np.asarray(detect(model, img), np.float64).reshape(-1, 5) for img in images]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", type=Path, nargs="+")
    ap.add_argument("--detector", default="")
    ap.add_argument("--nms", type=float, nargs="*", default=[0.2, 0.3, 0.5])
    ap.add_argument("--sizes", type=int, nargs="*", default=[480, 640])
    ap.add_argument("--mirror", action="store_true", help="detect on each image and its mirror, fused (detect.mirror)")
    ap.add_argument("--fraction", type=float, default=None,
                    help="band width / box width for band NMS (default: a lean detector's own, else 0.3)")
    args = ap.parse_args()
    torch.set_num_threads(2)

    stalks = [f for s in args.scenes for f in true_stalks(s)]
    frames, lines = [f[:4] for f in stalks], [f[4] for f in stalks]
    model, _ = load_model(args.detector, "detector", threads=2)
    lean = isinstance(model.roi_heads, LeanRoIHeads)
    if args.fraction is None:
        args.fraction = model.roi_heads.band_fraction if lean else 0.3
    n_true = sum(len(f[1]) for f in frames)
    others = []
    for _, boxes, _, _ in frames:
        iou = box_iou(boxes, boxes)
        np.fill_diagonal(iou, 0.0)
        others += list(iou.max(axis=1)) if len(boxes) > 1 else [0.0] * len(boxes)
    others = np.asarray(others)
    print(f"{len(frames)} frames, {n_true} true stalk boxes; with another true box overlapping at "
          f"IoU > 0.2: {np.mean(others > 0.2):.1%}, > 0.5: {np.mean(others > 0.5):.1%}")
    leans = np.concatenate([f[3] for f in frames])
    print(f"true leans: upright {np.mean(leans == 0):.1%}, down-right {np.mean(leans == 1):.1%}, "
          f"down-left {np.mean(leans == -1):.1%}")
    print(f"\nceiling: recall of the true boxes themselves after box NMS / band NMS (band fraction {args.fraction})")
    for t in sorted(set(args.nms) | {0.2, 0.3, 0.4, 0.5, 0.6}):
        print(f"  IoU {t:.1f}: box {nms_ceiling(frames, t):.3f}   band {band_ceiling(frames, t, args.fraction):.3f}")

    print("ceiling with an NMS on the true centre lines (duplicates closer than d x the stalk's thickness): "
          + "  ".join(f"d {d}: {axis_ceiling(frames, lines, d):.3f}" for d in (0.25, 0.5, 0.75, 1.0)))

    path = weights_path(args.detector, "detector")
    print(f"\ndetector {path} (sha256 {sha256_file(path)[:12]}), P/R/F1 at IoU 0.5, score >= "
          f"{model.roi_heads.score_thresh}{', image and mirror fused' if args.mirror else ''}")
    print(f"final NMS: {'band NMS (lean classes), band fraction ' + str(args.fraction) if lean else 'box NMS'}")
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p, _, _, _ in frames]
    floors = [0.3, 0.5, 0.7, 0.8, 0.9]
    cover = candidate_coverage([f[1] for f in frames], raw_candidates(model, images), floors)
    print("true boxes covered (IoU >= 0.5) by a candidate before final NMS, per score floor: "
          + "  ".join(f"{fl:.1f}: {c:.3f}" for fl, c in zip(floors, cover)))
    for size in args.sizes:
        model.transform.min_size, model.transform.max_size = (size,), int(round(size * 4 / 3))
        for t in args.nms:
            if lean:
                model.roi_heads.band_thresh, model.roi_heads.band_fraction = t, args.fraction
            else:
                model.roi_heads.nms_thresh = t
            tp = fp = fn = 0
            for img, (_, boxes, _, _) in zip(images, frames):
                d = np.asarray(detect(model, img, mirror=args.mirror), np.float64).reshape(-1, 5)
                hit, _ = match_boxes(d[:, :4], d[:, 4], boxes)
                tp, fp, fn = tp + int(hit.sum()), fp + int((~hit).sum()), fn + len(boxes) - int(hit.sum())
            p, r, f1 = precision_recall_f1(tp, fp, fn)
            cap = band_ceiling(frames, t, args.fraction) if lean else nms_ceiling(frames, t)
            print(f"  size {size}  NMS {t:.1f}:  P {p:.3f}  R {r:.3f}  F1 {f1:.3f}   (ceiling R {cap:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
