"""The whole width/count chain on generated rows, with the true masks as detections.

Ground truth is known by construction: the generator's true diameters at 30.48 cm and the row's
true stalk positions.
"""

from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from phenocli.cli import app
from phenocli.evaluate import count_errors, truth_boxes, width_errors, width_summary
from phenocli.stages.width import STATUSES
from phenocli.synth import write_scene

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sorghum_row"


def run_width(scene: Path, out: Path, *extra) -> None:
    r = CliRunner().invoke(app, ["width", str(scene), "--detections", str(scene / "truth" / "coco.json"),
                                 "--out", str(out), "-q", *extra])
    assert r.exit_code == 0, r.output


def check_accuracy(scene: Path, out: Path, max_mae_mm: float, max_count_err_pct: float, min_measured: float):
    truth = truth_boxes(scene / "truth" / "coco.json")
    errs = width_errors(pd.read_csv(out / "stalks.csv"), truth)
    stalks = pd.read_csv(out / "stalks.csv")
    assert len(stalks) == len(truth)                            # one row per detection, none lost
    assert set(stalks["status"]) <= set(STATUSES)
    summary = width_summary(errs[errs["status"] == "ok"])
    assert summary["n_measured"] >= min_measured * len(truth)   # most were measured
    assert summary["mae_mm"] <= max_mae_mm
    plots = pd.read_csv(out / "plots.csv", dtype={"plot_id": str})
    ce = count_errors(plots, pd.read_csv(scene / "truth" / "row.csv"))
    row_err = 100 * abs(ce["stalks"].sum() - ce["true_stalks"].sum()) / ce["true_stalks"].sum()
    assert row_err <= max_count_err_pct
    return summary, ce


def test_shipped_example_meets_the_width_and_count_targets(tmp_path):
    run_out = tmp_path / "out"
    run_width(EXAMPLE, run_out)
    summary, _ = check_accuracy(EXAMPLE, run_out, 0.5, 3.0, 0.5)
    # the tangent diameter corrects the paper's off-axis widening
    stalks = pd.read_csv(run_out / "stalks.csv")
    errs = width_errors(stalks, truth_boxes(EXAMPLE / "truth" / "coco.json"))
    ok = errs[errs["status"] == "ok"]
    paper_mae = (ok["width_mm_paper"] - ok["true_mm"]).abs().mean()
    assert summary["mae_mm"] < paper_mae


def test_fresh_scene_from_the_generator(tmp_path):
    scene = tmp_path / "scene"
    write_scene(scene, frames=3, seed=5, width=1280, height=960, truth_disparity=False)
    run_width(scene, tmp_path / "out")
    check_accuracy(scene, tmp_path / "out", 0.5, 3.0, 0.45)


def test_paper_formula_reads_wider_off_axis(tmp_path):
    run_width(EXAMPLE, tmp_path / "paper", "--method", "paper")
    errs = width_errors(pd.read_csv(tmp_path / "paper" / "stalks.csv"), truth_boxes(EXAMPLE / "truth" / "coco.json"))
    ok = errs[errs["status"] == "ok"]
    assert (ok["width_mm"] == ok["width_mm_paper"]).all()
    # stalks far off the optical axis read too wide by ~1/cos of the viewing angle
    far = ok[ok["x_m"].abs() > 0.25]
    assert len(far) >= 3 and far["error_mm"].mean() > 0.5


@pytest.mark.parametrize("same_frame_merge", [True, False])
def test_count_gives_the_width_runs_counts(tmp_path, same_frame_merge):
    extra = ["--set", f"count.same_frame_tol_m={0.005 if same_frame_merge else 0}"]
    dets = ["--detections", str(EXAMPLE / "truth" / "coco.json")]
    for cmd in ("count", "width"):
        r = CliRunner().invoke(app, [cmd, str(EXAMPLE), *dets, "--out", str(tmp_path / cmd), "-q", *extra])
        assert r.exit_code == 0, r.output
    # one definition of a stalk's depth and place: the same frames, plots and row stalks either way
    for name in ("stalks", "frames", "plots", "row_stalks"):
        pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "count" / f"{name}.csv"),
                                      pd.read_csv(tmp_path / "width" / f"{name}.csv"))
    ce = count_errors(pd.read_csv(tmp_path / "count" / "plots.csv", dtype={"plot_id": str}),
                      pd.read_csv(EXAMPLE / "truth" / "row.csv"))
    err = abs(ce["stalks"].sum() - ce["true_stalks"].sum())
    if same_frame_merge:
        # true boxes have no duplicates; the merge could only join stalks that touch, one behind the
        # other: the row has two such pairs (stalks 35/36, 0.5 mm apart along the row and 22 mm in
        # depth, and 43/44, 2.7 mm and 15 mm), which its 1 cm depth tolerance keeps apart
        assert err == 0
    else:
        assert err <= 0.03 * ce["true_stalks"].sum()
