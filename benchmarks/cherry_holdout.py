"""How detector and segmenter weights fine-tuned on the cherry trunks do on the held-out photos.

    .venv/bin/python benchmarks/cherry_holdout.py --detector build/weights/cherry_detector.pt \\
        --segmenter build/weights/cherry_segmenter.pt [--figure examples/figures/cherry_holdout.jpg]

The held-out photos are the ones ``phenocli train`` validated on: the split is read from each
weights file's own training settings (validation fraction, seed, colour, merge gap), so both are
scored on exactly the images their training did not use. Prints the detector's precision, recall,
F1 (at its own score threshold) and AP50 at IoU 0.5, and the segmenter's trunk pixel IoU,
precision and recall on snips of the labelled trunk boxes (as it trains), then the whole chain:
trunk pixels the segmenter marks inside the *detected* boxes, against the labelled trunk pixels
of the photo. ``--figure`` writes four held-out photos (spread over the list) side by side: labelled trunk boxes white,
detected boxes green, the segmenter's trunk pixels in the detected boxes blue.
Needs ../shared/data/trunks/cherry (or ``--data``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from phenocli.atomic import atomic_write_bytes
from phenocli.metrics import pixel_counts, pixel_metrics
from phenocli.models.weights import load_weights
from phenocli.training.datasets import cut_snip, find_records, split
from phenocli.training.engine import evaluate_detector, evaluate_segmenter, predict_boxes, predict_snip

CHERRY = Path(__file__).resolve().parents[2] / "shared" / "data" / "trunks" / "cherry"


def split_of(settings: dict, merge_gap: int | None = None) -> dict:
    """What picks a training run's held-out samples: its data options and split (``merge_gap`` in
    place of its own merge gap when given)."""
    return {"label": settings.get("label"), "colour": settings.get("colour"),
            "tolerance": settings.get("tolerance", 0), "min_area": settings.get("min_area", 64),
            "merge_gap": settings.get("merge_gap", 0) if merge_gap is None else merge_gap,
            "val_fraction": settings["val_fraction"], "seed": settings["seed"]}


def held_out(data: Path, split_key: dict) -> list[dict]:
    """The validation samples (with masks) of a training run whose :func:`split_of` is ``split_key``."""
    k = split_key
    ds = find_records(data, label=k["label"], colour=k["colour"], tolerance=k["tolerance"],
                      min_area=k["min_area"], merge_gap=k["merge_gap"])
    _, val = split(ds.records, k["val_fraction"], k["seed"])
    return [r.load(masks=True) for r in val]


def chain_masks(detector, segmenter, sample: dict, pad: int) -> tuple[np.ndarray, np.ndarray]:
    """Detected boxes (N×4, at the detector's own threshold) and the H×W bool trunk pixels the
    segmenter marks inside them."""
    boxes, _ = predict_boxes(detector, sample["image"], "cpu")
    h, w = sample["image"].shape[:2]
    marked = np.zeros((h, w), bool)
    for b in boxes:
        snip = cut_snip(sample["image"], b, pad)
        x0, y0, x1, y1 = snip["window"]
        marked[y0:y1, x0:x1] |= predict_snip(segmenter, snip["image"], "cpu") > 0
    return boxes, marked


def figure(samples: list[dict], results: list[tuple[np.ndarray, np.ndarray]], height: int = 506) -> np.ndarray:
    """The photos side by side (BGR), each scaled to ``height`` rows, with the overlay drawn in."""
    tiles = []
    for s, (boxes, marked) in zip(samples, results):
        img = cv2.cvtColor(s["image"], cv2.COLOR_RGB2BGR)
        blue = np.array([255, 96, 32], np.float32)
        img[marked] = (0.45 * img[marked] + 0.55 * blue).astype(np.uint8)
        k = height / img.shape[0]
        img = cv2.resize(img, (round(img.shape[1] * k), height), interpolation=cv2.INTER_AREA)
        for b in s["boxes"]:
            cv2.rectangle(img, *_corners(b, k), (255, 255, 255), 1)
        for b in boxes:
            cv2.rectangle(img, *_corners(b, k), (0, 220, 0), 2)
        tiles.append(img)
    return np.hstack(tiles)


def _corners(b, k: float) -> tuple[tuple[int, int], tuple[int, int]]:
    return (int(b[0] * k), int(b[1] * k)), (int(b[2] * k) - 1, int(b[3] * k) - 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--detector", type=Path, required=True)
    ap.add_argument("--segmenter", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=CHERRY)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--merge-gap", type=int, default=None,
                    help="score against trunks merged with this gap (default: each model's training setting)")
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"{a.data}: not here (see ../shared/data/README.md)", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    detector, dmeta = load_weights(a.detector, "detector")
    segmenter, smeta = load_weights(a.segmenter, "segmenter")
    detector.eval(), segmenter.eval()
    dset, sset = dmeta["meta"]["settings"], smeta["meta"]["settings"]

    det_split, seg_split = split_of(dset, a.merge_gap), split_of(sset, a.merge_gap)
    det_samples = held_out(a.data, det_split)
    # both models usually hold out the same photos: read them once
    seg_samples = det_samples if seg_split == det_split else held_out(a.data, seg_split)
    d = evaluate_detector(detector, det_samples, "cpu")
    print(f"detector {a.detector} (trained {dmeta['meta'].get('epochs_run')} epochs, merge gap "
          f"{dset.get('merge_gap', 0)} px): {len(det_samples)} held-out photos, {d['n_gt']} trunks "
          f"at merge gap {det_split['merge_gap']} px")
    print(f"  P / R / F1 {d['precision']:.3f} / {d['recall']:.3f} / {d['f1']:.3f} at score "
          f"{d['score_threshold']:.2f}, AP50 {d['ap50']:.3f}")

    pad = int(sset.get("pad", 4))
    snips = [cut_snip(s["image"], b, pad, m) for s in seg_samples for b, m in zip(s["boxes"], s["masks"])]
    g = evaluate_segmenter(segmenter, snips, "cpu", sset.get("snip_height"), sset.get("snip_max_width"))
    print(f"segmenter {a.segmenter} (trained {smeta['meta'].get('epochs_run')} epochs, merge gap "
          f"{sset.get('merge_gap', 0)} px): {len(seg_samples)} held-out photos, {len(snips)} snips of "
          f"labelled trunks at merge gap {seg_split['merge_gap']} px")
    print(f"  trunk pixel IoU {g['iou']:.3f}  precision {g['precision']:.3f}  recall {g['recall']:.3f}")

    # the chain runs on the photos both models held out
    names = {s["name"] for s in seg_samples}
    both = [s for s in det_samples if s["name"] in names]
    results = [chain_masks(detector, segmenter, s, pad) for s in both]
    tp = fp = fn = 0
    for s, (_, marked) in zip(both, results):
        a_, b_, c_ = pixel_counts(marked, s["masks"].any(axis=0))
        tp, fp, fn = tp + a_, fp + b_, fn + c_
    c = pixel_metrics(tp, fp, fn)
    print(f"chain (segmenter in detected boxes, {len(both)} photos): trunk pixel IoU {c['iou']:.3f}  "
          f"precision {c['precision']:.3f}  recall {c['recall']:.3f}")

    if a.figure is not None:
        pick = np.linspace(0, len(both) - 1, min(4, len(both))).round().astype(int)   # spread: neighbours are alike
        img = figure([both[i] for i in pick], [results[i] for i in pick])
        ok, enc = cv2.imencode(a.figure.suffix or ".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 88])
        if not ok:
            print(f"{a.figure}: cannot encode", file=sys.stderr)
            return 1
        atomic_write_bytes(a.figure, enc.tobytes())
        print(f"figure → {a.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
