"""Choose a lean-class detector's final score threshold and band NMS settings on validation rows.

    .venv/bin/python benchmarks/detector_tuning.py --detector build/weights/detector_lean.pt \\
        --scenes build/synth_eval/seed_2003 build/synth_eval/seed_2004 [--write weights/detector.pt]

The detector runs once per frame (and, unless ``--no-mirror``, once more on its mirror, as the
detect stage does with ``mirror: true``; its default is false) with band NMS switched off and a low score floor; every combination of score threshold, band
fraction and band IoU threshold is then applied to those raw boxes as the detect stage would
(band NMS per pass, the two passes fused, the score threshold, band NMS) and scored (P/R/F1 at
IoU 0.5 against the true boxes). ``--no-mirror`` tunes for the single pass the detect stage runs by default; ``--proposals N`` scores
N region proposals per image, as the detect stage's ``proposals`` setting does; ``--image-size N``
runs the detector at shorter side N px inside the model instead of its file's ``min_size`` (the
longer-side cap set as ``phenocli train --image-size`` sets it), and ``--write`` then stores that size. Only band settings that
keep at least ``--min-ceiling`` (0.98) of the *true* boxes through band NMS are admitted: on a
few validation rows the settings that suppress hardest can score best by luck, and they then
delete real stalks on more crowded rows. Prints the best combinations and the
detector's current one. ``--write`` saves a copy of the weights whose config holds the best
combination, with the grid's result in its meta (``tuning``). Use rows that are neither training
nor evaluation rows: the shipped detector was tuned on seeds 2003, 2004 and 3001-3012 (the
count's tuning rows) and is evaluated on the example row (seed 2026), seed 101 and seeds
1021-1040 and 4001-4012.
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
from detector_crowding import band_ceiling, truth_frames  # noqa: E402

from phenocli.metrics import match_boxes, precision_recall_f1  # noqa: E402
from phenocli.models.detector import LeanRoIHeads, final_nms_off, mirrored_pass, one_pass, proposals_limited  # noqa: E402
from phenocli.models import tta  # noqa: E402
from phenocli.models.lean import band_nms  # noqa: E402
from phenocli.models.weights import load_weights, save_weights  # noqa: E402
from phenocli.training.train import detector_config  # noqa: E402

SCORES = (0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9)
FRACTIONS = (0.25, 0.3, 0.35, 0.4, 0.45)
THRESHOLDS = (0.2, 0.25, 0.3, 0.35, 0.4, 0.5)


def sized_config(config: dict, image_size: int) -> dict:
    """The detector config with its internal resize at shorter side ``image_size`` px and the
    longer-side cap that ``phenocli train --image-size`` gives it (so a 4:3 frame is not capped back)."""
    return detector_config({k: v for k, v in config.items() if k != "max_size"}, image_size)


def set_image_size(model, config: dict) -> None:
    """Make ``model`` resize its input as ``config`` (min_size, max_size) says."""
    model.transform.min_size = (int(config["min_size"]),)
    model.transform.max_size = int(config["max_size"])


def raw_boxes(model, frames, mirror: bool) -> list[tuple]:
    """(pass, mirrored pass or None, true boxes) per frame, band NMS off, score floor tta.SCORE_FLOOR;
    a pass is (boxes, scores, leans), the mirrored one already mapped back to the image."""
    out = []
    with final_nms_off(model, tta.SCORE_FLOOR):
        for path, truth, _, _ in frames:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            out.append((one_pass(model, img), mirrored_pass(model, img) if mirror else None, truth))
    return out


def _nms(p: tuple, fraction: float, threshold: float, min_score: float = 0.0) -> tuple:
    b, s, lean = p
    k = np.flatnonzero(s >= min_score)
    keep = k[band_nms(b[k], s[k], lean[k], threshold, fraction)]
    return b[keep], s[keep], lean[keep]


def score(raw, min_score: float, fraction: float, threshold: float) -> tuple[float, float, float]:
    """(precision, recall, F1) of the raw boxes after what the detect stage does with them."""
    tp = fp = fn = 0
    for first, second, truth in raw:
        if second is None:
            boxes, scores, _ = _nms(first, fraction, threshold, min_score)
        else:
            fused = tta.fuse_passes(_nms(first, fraction, threshold), _nms(second, fraction, threshold))
            boxes, scores, _ = _nms(fused, fraction, threshold, min_score)
        hit, _ = match_boxes(boxes, scores, truth)
        tp, fp, fn = tp + int(hit.sum()), fp + int((~hit).sum()), fn + len(truth) - int(hit.sum())
    return precision_recall_f1(tp, fp, fn)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detector", required=True)
    ap.add_argument("--scenes", type=Path, nargs="+", required=True)
    ap.add_argument("--write", type=Path, default=None, help="save the weights with the best settings here")
    ap.add_argument("--no-mirror", action="store_true", help="tune for detect.mirror: false (one pass)")
    ap.add_argument("--proposals", type=int, default=0,
                    help="region proposals scored per image, as the detect stage's `proposals` (0: the weights' own)")
    ap.add_argument("--min-ceiling", type=float, default=0.98,
                    help="admit band settings that keep at least this share of the true boxes")
    ap.add_argument("--image-size", type=int, default=0,
                    help="shorter image side inside the model, px (default: the file's min_size)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model, info = load_weights(args.detector, "detector")
    model.eval()
    if not isinstance(model.roi_heads, LeanRoIHeads):
        print(f"{args.detector}: not a lean-class detector (nothing to tune here)", file=sys.stderr)
        return 2
    c = dict(info["config"])
    if args.image_size:
        c = sized_config(c, args.image_size)
        set_image_size(model, c)
    frames = [f for s in args.scenes for f in truth_frames(s)]
    print(f"{len(frames)} frames, {sum(len(f[1]) for f in frames)} true stalks, from "
          f"{', '.join(str(s) for s in args.scenes)}")
    with proposals_limited(model, args.proposals):
        raw = raw_boxes(model, frames, mirror=not args.no_mirror)
    print(f"detection: {'one pass' if args.no_mirror else 'image and mirror, fused (detect.mirror: true)'}, "
          f"{args.proposals or model.rpn._post_nms_top_n['testing']} proposals per image, "
          f"shorter side {c['min_size']} px inside the model")
    ceilings = {(f, t): band_ceiling(frames, t, f) for f, t in itertools.product(FRACTIONS, THRESHOLDS)}
    admitted = {k for k, v in ceilings.items() if v >= args.min_ceiling}
    print(f"band settings keeping >= {args.min_ceiling:.0%} of the true boxes: "
          f"{', '.join(f'{f:.2f}/{t:.2f}' for f, t in sorted(admitted))}")
    grid = []
    for s, f, t in itertools.product(SCORES, FRACTIONS, THRESHOLDS):
        if (f, t) not in admitted:
            continue
        p, r, f1 = score(raw, s, f, t)
        grid.append({"score_thresh": s, "band_fraction": f, "band_nms_thresh": t,
                     "precision": p, "recall": r, "f1": f1, "true_box_ceiling": ceilings[(f, t)]})
    grid.sort(key=lambda g: (-g["f1"], -g["precision"]))
    print("\nbest settings (P / R / F1 at IoU 0.5):")
    for g in grid[:10]:
        print(f"  score {g['score_thresh']:.2f}  fraction {g['band_fraction']:.2f}  band IoU {g['band_nms_thresh']:.2f}:"
              f"  {g['precision']:.3f} / {g['recall']:.3f} / {g['f1']:.3f}   (true boxes kept {g['true_box_ceiling']:.3f})")
    p, r, f1 = score(raw, c["box_score_thresh"], c["band_fraction"], c["band_nms_thresh"])
    print(f"current (score {c['box_score_thresh']}, fraction {c['band_fraction']}, band IoU {c['band_nms_thresh']}): "
          f"{p:.3f} / {r:.3f} / {f1:.3f}")
    if args.write is not None:
        best = grid[0]
        config = dict(c, box_score_thresh=best["score_thresh"], band_fraction=best["band_fraction"],
                      band_nms_thresh=best["band_nms_thresh"])
        meta = dict(info["meta"], tuning={"command": list(sys.argv), "scenes": [str(s) for s in args.scenes],
                                          "chosen": best, "mirror": not args.no_mirror,
                                          "from": info["sha256"]})
        sha = save_weights(args.write, model, "detector", config, meta)
        print(f"wrote {args.write} (sha256 {sha})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
