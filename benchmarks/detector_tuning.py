"""Choose a lean-class detector's final score threshold and band NMS settings on validation rows.

    .venv/bin/python benchmarks/detector_tuning.py --detector build/weights/detector_lean.pt \\
        --scenes build/synth_eval/seed_2003 build/synth_eval/seed_2004 [--write weights/detector.pt]

The detector runs once per frame with band NMS switched off and a low score floor; every
combination of score threshold, band fraction and band IoU threshold is then applied to those raw
boxes and scored (P/R/F1 at IoU 0.5 against the true boxes). Prints the best combinations and the
detector's current one. ``--write`` saves a copy of the weights whose config holds the best
combination, with the grid's result in its meta (``tuning``). Use rows that are neither training
nor evaluation rows: the shipped detector was tuned on seeds 2003 and 2004 and is evaluated on
the example row (seed 2026) and seed 101.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from detector_crowding import truth_frames  # noqa: E402

from phenocli.metrics import match_boxes, precision_recall_f1  # noqa: E402
from phenocli.models.detector import LeanRoIHeads, to_tensor  # noqa: E402
from phenocli.models.lean import LEAN_OF_LABEL, band_nms  # noqa: E402
from phenocli.models.weights import load_weights, save_weights  # noqa: E402

SCORES = (0.4, 0.5, 0.6, 0.7, 0.8)
FRACTIONS = (0.25, 0.3, 0.35, 0.4, 0.45)
THRESHOLDS = (0.2, 0.25, 0.3, 0.35, 0.4, 0.5)


def raw_boxes(model, frames) -> list[tuple]:
    """(boxes, scores, leans, true boxes) per frame with band NMS off and a score floor of 0.3."""
    heads = model.roi_heads
    saved = heads.band_thresh, heads.score_thresh, heads.detections_per_img
    heads.band_thresh, heads.score_thresh, heads.detections_per_img = 1.0, 0.3, 1000
    out = []
    try:
        with torch.no_grad():
            for path, truth, _, _ in frames:
                o = model([to_tensor(cv2.imread(str(path), cv2.IMREAD_COLOR))])[0]
                leans = np.array([LEAN_OF_LABEL[int(v)] for v in o["labels"]], np.int64)
                out.append((o["boxes"].numpy(), o["scores"].numpy(), leans, truth))
    finally:
        heads.band_thresh, heads.score_thresh, heads.detections_per_img = saved
    return out


def score(raw, min_score: float, fraction: float, threshold: float) -> tuple[float, float, float]:
    """(precision, recall, F1) of the raw boxes after the score threshold and band NMS."""
    tp = fp = fn = 0
    for boxes, scores, leans, truth in raw:
        k = scores >= min_score
        keep = band_nms(boxes[k], scores[k], leans[k], threshold, fraction)
        hit, _ = match_boxes(boxes[k][keep], scores[k][keep], truth)
        tp, fp, fn = tp + int(hit.sum()), fp + int((~hit).sum()), fn + len(truth) - int(hit.sum())
    return precision_recall_f1(tp, fp, fn)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detector", required=True)
    ap.add_argument("--scenes", type=Path, nargs="+", required=True)
    ap.add_argument("--write", type=Path, default=None, help="save the weights with the best settings here")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, info = load_weights(args.detector, "detector")
    model.eval()
    if not isinstance(model.roi_heads, LeanRoIHeads):
        print(f"{args.detector}: not a lean-class detector (nothing to tune here)", file=sys.stderr)
        return 2
    frames = [f for s in args.scenes for f in truth_frames(s)]
    print(f"{len(frames)} frames, {sum(len(f[1]) for f in frames)} true stalks, from "
          f"{', '.join(str(s) for s in args.scenes)}")
    raw = raw_boxes(model, frames)
    grid = []
    for s, f, t in itertools.product(SCORES, FRACTIONS, THRESHOLDS):
        p, r, f1 = score(raw, s, f, t)
        grid.append({"score_thresh": s, "band_fraction": f, "band_nms_thresh": t,
                     "precision": p, "recall": r, "f1": f1})
    grid.sort(key=lambda g: (-g["f1"], -g["precision"]))
    print("\nbest settings (P / R / F1 at IoU 0.5):")
    for g in grid[:10]:
        print(f"  score {g['score_thresh']:.2f}  fraction {g['band_fraction']:.2f}  band IoU {g['band_nms_thresh']:.2f}:"
              f"  {g['precision']:.3f} / {g['recall']:.3f} / {g['f1']:.3f}")
    c = info["config"]
    p, r, f1 = score(raw, c["box_score_thresh"], c["band_fraction"], c["band_nms_thresh"])
    print(f"current (score {c['box_score_thresh']}, fraction {c['band_fraction']}, band IoU {c['band_nms_thresh']}): "
          f"{p:.3f} / {r:.3f} / {f1:.3f}")
    if args.write is not None:
        best = grid[0]
        config = dict(c, box_score_thresh=best["score_thresh"], band_fraction=best["band_fraction"],
                      band_nms_thresh=best["band_nms_thresh"])
        meta = dict(info["meta"], tuning={"command": list(sys.argv), "scenes": [str(s) for s in args.scenes],
                                          "chosen": best, "from": info["sha256"]})
        sha = save_weights(args.write, model, "detector", config, meta)
        print(f"wrote {args.write} (sha256 {sha})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
