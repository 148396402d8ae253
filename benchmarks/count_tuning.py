"""Recount finished runs with other count settings, against each row's truth: how the same-frame merge was tuned.

    .venv/bin/python benchmarks/count_tuning.py --runs OUT1 OUT2 ... --scenes SCENE1 SCENE2 ...
                                                [--tol 0 0.005 0.008 0.01 0.015] [--depth-tol 0.01 0.015 0.02]

Each run folder (from `phenocli width` or `benchmarks/sorghum_learned.py`) is paired with the
generated scene it ran on, in order. The count stage is rerun on the run's stalks.csv for every
pair of same-frame tolerances (count.same_frame_tol_m, count.same_frame_depth_tol_m; the other
count settings stay at their defaults) and the row's stalks per metre is compared with the truth.
Prints, per setting, how many rows come within 5 %, the mean and the mean absolute error (%), and
the pooled error: all rows' counted stalks against all their true ones.
Nothing is detected again, so a sweep over 20 rows takes seconds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from phenocli.calibration import load_calibration
from phenocli.evaluate import count_errors
from phenocli.inputs import discover, read_frame_positions, read_plots
from phenocli.reports import read_stalks_csv
from phenocli.runner import image_size
from phenocli.stages.count import count


def load_run(run: Path, scene: Path) -> dict:
    """What the count stage needs from a finished run and its scene, and the row's truth, read once."""
    disc, calib = discover(scene), load_calibration(scene / "calibration")
    frames = pd.DataFrame({"frame": pd.read_csv(run / "frames.csv", dtype={"frame": str})["frame"],
                           "image_width": image_size(calib, disc.frames)[1]})
    frames["position_m"] = frames["frame"].map(read_frame_positions(disc.frames_csv)).astype(float)
    return {"stalks": read_stalks_csv(run / "stalks.csv"), "frames": frames, "calib": calib,
            "plots": read_plots(disc.plots_csv) if disc.plots_csv else None,
            "truth": pd.read_csv(scene / "truth" / "row.csv")}


def recount(loaded: dict, params: dict) -> tuple[int, int]:
    """(stalks counted, true stalks) on the covered row when the count stage reruns with ``params``
    on a :func:`load_run` result; both over the same covered length, so their ratio is that of
    stalks per metre."""
    c = loaded["calib"]
    res = count(loaded["stalks"], loaded["frames"], loaded["plots"], c.fx, c.cx, c.baseline_m, params)
    ce = count_errors(res["plots"], loaded["truth"], res["frames"])
    return int(ce["stalks"].sum()), int(ce["true_stalks"].sum())


def row_error_pct(run: Path, scene: Path, params: dict) -> float:
    """Row stalks-per-metre error (%) of the count stage rerun with ``params`` on ``run``'s stalks."""
    counted, true = recount(load_run(run, scene), params)
    return 100.0 * (counted - true) / true


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=Path, nargs="+", required=True)
    ap.add_argument("--scenes", type=Path, nargs="+", required=True)
    ap.add_argument("--tol", type=float, nargs="+", default=[0.0, 0.005, 0.008, 0.01, 0.015])
    ap.add_argument("--depth-tol", type=float, nargs="+", default=[0.01, 0.015, 0.02])
    args = ap.parse_args()
    if len(args.runs) != len(args.scenes):
        ap.error(f"{len(args.runs)} run folders but {len(args.scenes)} scenes: give one scene per run")
    loaded = [load_run(r, s) for r, s in zip(args.runs, args.scenes)]
    print(f"{len(args.runs)} rows; row stalks/m error against the truth when recounted with")
    print(f"{'same_frame_tol_m':>17} {'depth_tol_m':>12} {'within 5 %':>11} {'mean':>8} {'mean |e|':>9} {'pooled':>7}  per row (%)")
    for tol in args.tol:
        for dtol in (args.depth_tol if tol > 0 else [0.0]):
            params = {"same_frame_tol_m": tol, "same_frame_depth_tol_m": dtol}
            n = np.array([recount(run, params) for run in loaded], float)
            e = 100.0 * (n[:, 0] - n[:, 1]) / n[:, 1]
            pooled = 100.0 * (n[:, 0].sum() - n[:, 1].sum()) / n[:, 1].sum()
            print(f"{tol:>17.3f} {dtol:>12.3f} {int((np.abs(e) <= 5).sum()):>5} of {len(e):<3} {e.mean():>+8.1f} "
                  f"{np.abs(e).mean():>9.1f} {pooled:>+7.1f}  {' '.join(f'{v:+.0f}' for v in e)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
