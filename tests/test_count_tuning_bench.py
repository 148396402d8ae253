"""benchmarks/count_tuning.py recounts a finished run exactly as the count stage did."""

import importlib.util
from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

from phenocli.cli import app
from phenocli.evaluate import count_errors

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "sorghum_row"


def test_recount_matches_the_run_and_follows_its_settings(tmp_path):
    spec = importlib.util.spec_from_file_location("count_tuning", REPO / "benchmarks" / "count_tuning.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    runs = {}
    for tol in (0.008, 0.0):
        out = tmp_path / f"tol{tol}"
        r = CliRunner().invoke(app, ["count", str(EXAMPLE), "--detections", str(EXAMPLE / "truth" / "coco.json"),
                                     "--out", str(out), "-q", "--set", f"count.same_frame_tol_m={tol}",
                                     "--set", "count.same_frame_depth_tol_m=0.04"])
        assert r.exit_code == 0, r.output
        ce = count_errors(pd.read_csv(out / "plots.csv", dtype={"plot_id": str}), pd.read_csv(EXAMPLE / "truth" / "row.csv"),
                          pd.read_csv(out / "frames.csv", dtype={"frame": str}))
        runs[tol] = (out, 100.0 * (ce["stalks"].sum() - ce["true_stalks"].sum()) / ce["true_stalks"].sum())
    # the merge run recounted with the merge off gives the other run's figure, and the other way round
    out_on, err_on = runs[0.008]
    out_off, err_off = runs[0.0]
    assert err_on != err_off
    on = {"same_frame_tol_m": 0.008, "same_frame_depth_tol_m": 0.04}
    assert bench.row_error_pct(out_on, EXAMPLE, on) == err_on
    assert bench.row_error_pct(out_on, EXAMPLE, {}) == err_off                 # the default: off
    assert bench.row_error_pct(out_on, EXAMPLE, {"same_frame_tol_m": 0.0}) == err_off
    assert bench.row_error_pct(out_off, EXAMPLE, {"same_frame_tol_m": 0.008, "same_frame_depth_tol_m": 0.04}) == err_on
