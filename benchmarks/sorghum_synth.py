"""Width and count accuracy against generated ground truth, and seconds per frame per stage.

    .venv/bin/python benchmarks/sorghum_synth.py [--frames 16] [--seed 101] [--width 1280 --height 960]

Renders a row with `phenocli synth` (unless --scene points at one), runs the width pipeline with the
true masks as detections, and prints: width MAE / RMSE / bias (mm) for the tangent and the paper's
formula, stalks per metre per plot against the truth, seconds per frame for disparity and width,
and peak memory.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from phenocli.calibration import load_calibration
from phenocli.detections import load_detections
from phenocli.evaluate import count_errors, truth_boxes, width_errors, width_summary
from phenocli.inputs import discover
from phenocli.pipeline import load_pipeline
from phenocli.runner import RunOptions, load_pair, run_pipeline
from phenocli.stages.disparity import compute_disparity
from phenocli.stages.width import measure_frame
from phenocli.synth import write_scene


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--scene", type=Path, help="an existing synth scene instead of a new one")
    ap.add_argument("--timing-frames", type=int, default=3, help="frames timed stage by stage")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="phenocli-bench-"))
    scene = args.scene
    if scene is None:
        scene = work / "scene"
        t0 = time.perf_counter()
        write_scene(scene, frames=args.frames, seed=args.seed, width=args.width, height=args.height)
        print(f"synth: {args.frames} frames {args.width}x{args.height} in {time.perf_counter() - t0:.1f} s")
    truth_coco = scene / "truth" / "coco.json"

    # --- stage timings on a few frames --------------------------------------------------------
    disc = discover(scene)
    calib = load_calibration(scene / "calibration")
    dets = load_detections(truth_coco, {f.name for f in disc.frames})
    pipe = load_pipeline("width")
    t_disp, t_width = [], []
    for frame in disc.frames[: args.timing_frames]:
        pair = load_pair(frame, calib)
        t0 = time.perf_counter()
        disp = compute_disparity(pair[0], pair[1], pipe.params("disparity"))
        t_disp.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        measure_frame(dets.get(frame.name, []), disp, calib, pipe.params("width"))
        t_width.append(time.perf_counter() - t0)
    h, w = pair[0].shape[:2]

    # --- the whole pipeline, true masks as detections ------------------------------------------
    results = {}
    for method in ("tangent", "paper"):
        out = work / f"out-{method}"
        pipeline = load_pipeline("width", [("width", "method", method)])
        t0 = time.perf_counter()
        run_pipeline(pipeline, RunOptions(input=scene, out=out, detections=truth_coco, progress=False))
        results[method] = (out, time.perf_counter() - t0)

    truth = truth_boxes(truth_coco)
    print(f"\nscene {scene} ({len(disc.frames)} frames, {len(truth)} true stalk views)")
    print("\nwidth against the true diameters at 30.48 cm (true masks as detections)")
    print(f"{'formula':<10}{'measured':>10}{'MAE mm':>9}{'RMSE mm':>9}{'bias mm':>9}")
    for method, (out, _) in results.items():
        errs = width_errors(pd.read_csv(out / "stalks.csv"), truth)
        summ = width_summary(errs[errs["status"] == "ok"])
        print(f"{method:<10}{summ['n_measured']:>5}/{len(truth):<4}{summ['mae_mm']:>9.3f}{summ['rmse_mm']:>9.3f}{summ['bias_mm']:>9.3f}")
    out = results["tangent"][0]
    stalks = pd.read_csv(out / "stalks.csv")
    print("statuses:", dict(stalks["status"].value_counts()))

    print("\nstalks per metre per plot (views merged with frames.csv positions)")
    ce = count_errors(pd.read_csv(out / "plots.csv", dtype={"plot_id": str}), pd.read_csv(scene / "truth" / "row.csv"),
                      pd.read_csv(out / "frames.csv", dtype={"frame": str}))
    print(ce.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    ce = ce[ce["true_stalks"].notna()]
    tot_m, tot_t = ce["stalks"].sum(), ce["true_stalks"].sum()
    length = ce["length_m"].sum()   # the row the frames saw, over which both are counted
    print(f"row: {tot_m / length:.3f} stalks/m measured, {tot_t / length:.3f} true, error {100 * (tot_m - tot_t) / tot_t:+.2f} %")

    print(f"\nseconds per {w}x{h} frame (mean of {len(t_disp)}; 2-core CPU)")
    print(f"  disparity (SGBM + LR check + sub-pixel): {sum(t_disp) / len(t_disp):.2f} s")
    print(f"  width (ground plane + ellipses + mm):    {sum(t_width) / len(t_width):.3f} s")
    print(f"  whole width pipeline incl. I/O:          {results['tangent'][1] / len(disc.frames):.2f} s")
    print(f"peak memory (max RSS): {peak_rss_mb():.0f} MB")
    print(f"outputs kept in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
