"""The four stem methods on generated night scenes that training never saw: the paper's Table 2.

    .venv/bin/python benchmarks/stems_synth.py [--count 36] [--seed 7] [--timing 5]
                                               [--maskrcnn weights/stems_maskrcnn.pt] [--cascade weights/stems_cascade.pt]

Renders ``count`` 640x480 night scenes (both lighting set-ups, 300/450/600 mm, equally) with a
seed the shipped weights were not trained on, runs `phenocli stems` with all four methods, and
prints pixel precision, recall and F1 per method and lighting set-up, pooled over the images,
then seconds per 640x480 image for each method alone on this CPU (one torch thread).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

from phenocli.stems.methods import METHODS, StemModels, needed_models, recognise_stems, stem_regions
from phenocli.stems.nightsynth import write_night_scenes
from phenocli.stems.stage import _load, _weights, run_stems


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=36)
    ap.add_argument("--seed", type=int, default=7, help="scene seed (training used other seeds)")
    ap.add_argument("--timing", type=int, default=5, help="images to time each method on")
    ap.add_argument("--maskrcnn", type=Path, default=None)
    ap.add_argument("--cascade", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = Path(tempfile.mkdtemp(prefix="phenocli-stems-"))
    scenes = work / "scenes"
    write_night_scenes(scenes, args.count, seed=args.seed)
    res = run_stems(scenes / "images", work / "out", list(METHODS), truth=scenes / "masks",
                    maskrcnn=args.maskrcnn, cascade=args.cascade)
    metrics = pd.read_csv(work / "out" / "metrics.csv")
    info = pd.read_csv(scenes / "scenes.csv")
    per = metrics[metrics["frame"] != "ALL"].merge(info.rename(columns={"name": "frame"}), on="frame")
    print(f"{res.images} generated night scenes, 640x480, seed {args.seed} (never used in training)")
    print("pixel-level precision / recall / F1 (%), pooled over the images")
    rows = []
    for lighting, grp in list(per.groupby("lighting")) + [("all", per)]:
        for m in METHODS:
            g = grp[grp["method"] == m]
            tp, fp, fn = g["tp"].sum(), g["fp"].sum(), g["fn"].sum()
            p = tp / max(tp + fp, 1)
            r = tp / max(tp + fn, 1)
            rows.append({"lighting": lighting, "method": m, "P": 100 * p, "R": 100 * r,
                         "F1": 100 * 2 * tp / max(2 * tp + fp + fn, 1)})
    table = pd.DataFrame(rows)
    print(table.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    by_distance = []
    for dist, grp in per.groupby("distance_mm"):
        for m in METHODS:
            g = grp[grp["method"] == m]
            tp, fp, fn = g["tp"].sum(), g["fp"].sum(), g["fn"].sum()
            by_distance.append({"distance_mm": dist, "method": m, "F1": 100 * 2 * tp / max(2 * tp + fp + fn, 1)})
    print("\nF1 (%) by camera distance")
    print(pd.DataFrame(by_distance).pivot(index="method", columns="distance_mm", values="F1")
          .reindex(list(METHODS)).to_string(float_format=lambda v: f"{v:.1f}"))

    stems = pd.read_csv(work / "out" / "stems.csv")
    has_main = stems[stems["kind"] == "main"].groupby("method")["frame"].nunique()
    truth_main = sum(any(r["kind"] == "main" for r in stem_regions(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 127))
                     for p in sorted((scenes / "masks").glob("*.png")))
    print(f"\nimages with a main stem in stems.csv (of {res.images}): truth masks {truth_main}, "
          + ", ".join(f"{m} {int(has_main.get(m, 0))}" for m in METHODS))

    images = [cv2.imread(str(p)) for p in sorted((scenes / "images").glob("*.png"))[: args.timing]]
    print(f"\nseconds per 640x480 image, each method alone (mean of {len(images)}, 1 torch thread)")
    for m in METHODS:
        models = StemModels()
        for k in needed_models([m]):
            setattr(models, k, _load(_weights(args.maskrcnn if k == "maskrcnn" else args.cascade, k), 0.5, k)[0])
        recognise_stems(images[0], [m], models)   # warm-up
        t = time.perf_counter()
        for img in images:
            recognise_stems(img, [m], models)
        print(f"  {m:<9} {(time.perf_counter() - t) / len(images):.3f} s")
    masks = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 127 for p in sorted((scenes / "masks").glob("*.png"))[: args.timing]]
    t = time.perf_counter()
    for mk in masks:
        stem_regions(mk)
    print(f"  stems.csv's regions (main stems split from their laterals): {(time.perf_counter() - t) / len(masks):.3f} s "
          "a mask, for each method")
    print(f"outputs kept in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
