"""phenocli evaluate against figures known by construction."""

import json
import math

import numpy as np
import pytest

from phenocli.detections import Detection, encode_rle
from phenocli.evaluate import detection_figures, evaluate_run, r_squared


def box_mask(h, w, x1, y1, x2, y2):
    m = np.zeros((h, w), bool)
    m[y1:y2, x1:x2] = True
    return m


def test_detection_and_mask_figures():
    H, W = 100, 100
    truth = {"f": [Detection(1, 10, 0, 20, 100, rle=encode_rle(box_mask(H, W, 10, 0, 20, 100))),
                   Detection(2, 40, 0, 50, 100, rle=encode_rle(box_mask(H, W, 40, 0, 50, 100))),
                   Detection(3, 70, 0, 80, 100, rle=encode_rle(box_mask(H, W, 70, 0, 80, 100)))]}
    # one exact hit, one hit whose mask is 2 columns short, one false positive, one stalk missed
    pred = {"f": [Detection(1, 10, 0, 20, 100, 0.9, rle=encode_rle(box_mask(H, W, 10, 0, 20, 100))),
                  Detection(2, 40, 0, 50, 100, 0.8, rle=encode_rle(box_mask(H, W, 40, 0, 48, 100))),
                  Detection(3, 85, 0, 95, 100, 0.7, rle=encode_rle(box_mask(H, W, 85, 0, 95, 100)))]}
    f = detection_figures(pred, truth, {"f": (H, W)})
    assert (f["det_tp"], f["det_fp"], f["det_fn"]) == (2, 1, 1)
    assert f["det_precision"] == pytest.approx(2 / 3) and f["det_recall"] == pytest.approx(2 / 3)
    assert f["det_ap50"] == pytest.approx(2 / 3)  # both hits rank above the false positive
    # masks over the two matched pairs: 1800 px right, 200 px missed, none extra
    assert f["mask_recall"] == pytest.approx(1800 / 2000)
    assert f["mask_precision"] == pytest.approx(1.0)
    assert f["mask_iou"] == pytest.approx(0.9)


def test_boxes_only_give_unknown_mask_figures():
    truth = {"f": [Detection(1, 10, 0, 20, 100, rle=encode_rle(box_mask(100, 100, 10, 0, 20, 100)))]}
    pred = {"f": [Detection(1, 10, 0, 20, 100, 0.9)]}
    f = detection_figures(pred, truth, {"f": (100, 100)})
    assert f["det_f1"] == 1.0 and math.isnan(f["mask_iou"])


def test_r_squared():
    assert r_squared([1, 2, 3], [1, 2, 3]) == 1.0
    assert r_squared([2, 2, 2], [1, 2, 3]) == pytest.approx(0.0)
    assert r_squared([1, 3, 2], [1, 2, 3]) == pytest.approx(0.0)


def test_evaluate_run_writes_metrics_and_charts(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["width", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    metrics = evaluate_run(tmp_path / "out", coco, None, tmp_path / "eval")
    got = dict(zip(metrics["metric"], metrics["value"]))
    assert got["det_f1"] == 1.0 and got["width_n_measured"] == 3
    assert got["width_mae"] < 1.0  # the constructed stalk is 20 mm wide
    for name in ("metrics.csv", "width_errors.csv", "width_scatter.png", "width_errors.png"):
        assert (tmp_path / "eval" / name).stat().st_size > 0


def _plots(rows):
    import pandas as pd
    cols = ["plot_id", "start_m", "end_m", "covered_from_m", "covered_to_m", "length_m", "stalks", "stalks_per_m"]
    return pd.DataFrame(rows, columns=cols)


def test_count_errors_count_the_truth_only_where_the_frames_looked():
    import pandas as pd

    from phenocli.evaluate import count_errors
    # two frames see [0, 1) and [1.5, 2.5): plot A spans the gap, B has no true stalk, C no frame
    frames = pd.DataFrame({"frame": ["f0", "f1"], "start_m": [0.0, 1.5], "end_m": [1.0, 2.5]})
    plots = _plots([("A", 0.0, 2.0, 0.0, 2.0, 1.5, 2, 4 / 3),
                    ("B", 2.0, 2.5, 2.0, 2.5, 0.5, 1, 2.0),
                    ("C", 3.0, 4.0, math.nan, math.nan, 0.0, 0, math.nan)])
    truth = pd.DataFrame({"position_m": [0.5, 1.2, 1.8, 3.5]})      # 1.2 lies in the gap, 3.5 in C
    ce = count_errors(plots, truth, frames).set_index("plot_id")
    assert ce.loc["A", "true_stalks"] == 2                            # 0.5 and 1.8, not the unseen 1.2
    assert ce.loc["A", "true_stalks_per_m"] == pytest.approx(2 / 1.5)
    assert ce.loc["A", "error_pct"] == pytest.approx(0.0)
    assert ce.loc["B", "true_stalks"] == 0 and math.isnan(ce.loc["B", "error_pct"])   # not inf
    assert pd.isna(ce.loc["C", "true_stalks"]) and math.isnan(ce.loc["C", "true_stalks_per_m"])
    # without the frames the gap's place is unknown: A is not scored (its truth over the covered span
    # per metre of the seen length would read 2.0/m against the 1.33/m true where the frames looked);
    # B, seen without a gap, is scored over its span
    alone = count_errors(plots, truth).set_index("plot_id")
    assert pd.isna(alone.loc["A", "true_stalks"]) and math.isnan(alone.loc["A", "error_pct"])
    assert alone.loc["B", "true_stalks"] == 0 and alone.loc["B", "stalks_per_m"] == pytest.approx(2.0)


def test_a_measured_box_keeps_its_true_stalk_against_an_unmeasured_one():
    import pandas as pd

    from phenocli.evaluate import width_errors
    truth = pd.DataFrame({"frame": ["f"], "ann_id": [1], "x1": [0.0], "y1": [0.0], "x2": [10.0], "y2": [100.0],
                          "diameter_mm": [12.0], "stalk_id": [7]})
    stalks = pd.DataFrame({"frame": ["f", "f"], "stalk_id": [0, 1], "status": ["shared_axis", "ok"],
                           "x1": [0.0, 0.0], "y1": [0.0, 0.0], "x2": [10.0, 8.0], "y2": [100.0, 100.0],  # IoU 1.0, 0.8
                           "width_mm": [math.nan, 13.0], "width_mm_paper": [math.nan, 13.5], "x_m": [0.1, 0.1]})
    errs = width_errors(stalks, truth)
    assert list(errs["status"]) == ["ok"] and errs["error_mm"].tolist() == [pytest.approx(1.0)]
    # the run's own stalk id (its stalks.csv row), and the truth's beside it
    assert errs.iloc[0][["stalk_id", "truth_stalk_id", "truth_ann_id"]].tolist() == [1, 7, 1]


def test_evaluate_with_a_truth_file_without_annotations(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["width", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    empty = json.loads(coco.read_text())
    empty["annotations"] = []
    (tmp_path / "empty.json").write_text(json.dumps(empty))
    got = dict(zip(*evaluate_run(tmp_path / "out", tmp_path / "empty.json", None, tmp_path / "eval")[["metric", "value"]]
                   .to_numpy().T))
    assert got["det_precision"] == 0.0 and got["width_n_measured"] == 0 and math.isnan(got["width_mae"])


@pytest.mark.parametrize("truth_text, row_text, expected", [
    (None, None, "truth file not found"),
    ("nope", None, "not a COCO JSON file"),
    ('{"images": []}', None, "needs lists 'images' and 'annotations'"),
    ('{"images": [{"id": 1, "file_name": "f0.png"}], "annotations": []}', None, "images[0] has no width, height"),
    ('{"images": [], "annotations": [{"id": 1, "image_id": 3, "bbox": [0, 0, 1, 1]}]}', None, "image_id 3"),
    ('{"images": [], "annotations": [{"id": 1, "image_id": 3, "bbox": "abc"}]}', None,
     'annotations[0] has bbox "abc", not [x, y, width, height]'),
    ("good", "a,b\n1,2\n", "has no position_m column"),
    ("good", "position_m\n0.1\nx\n", "position_m is not a number on line 3"),
])
def test_bad_truth_files_are_one_line_errors_before_anything_is_written(tmp_path, truth_text, row_text, expected):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["count", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    truth = tmp_path / "truth.json"
    if truth_text is not None:
        truth.write_text(coco.read_text() if truth_text == "good" else truth_text)
    args = ["evaluate", str(tmp_path / "out"), "--truth", str(truth), "--out", str(tmp_path / "eval")]
    if row_text is not None:
        (tmp_path / "row.csv").write_text(row_text)
        args += ["--row", str(tmp_path / "row.csv")]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2 and expected in r.output and "Traceback" not in r.output
    assert str(tmp_path / ("row.csv" if row_text else "truth.json")) in r.output
    assert not (tmp_path / "eval").exists()


def test_a_second_evaluation_leaves_no_figure_of_the_first_and_records_its_inputs(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    from phenocli.reports import sha256_file
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["count", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    row = tmp_path / "row.csv"
    row.write_text("position_m\n0.0\n")
    evaluate_run(tmp_path / "out", coco, row, tmp_path / "eval")
    assert (tmp_path / "eval" / "plots.csv").exists()
    evaluate_run(tmp_path / "out", coco, None, tmp_path / "eval")       # no counts asked for this time
    assert not (tmp_path / "eval" / "plots.csv").exists() and not (tmp_path / "eval" / "counts_per_plot.png").exists()
    prov = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    assert prov["truth_sha256"] == sha256_file(coco) and prov["row"] is None
    assert prov["run_json_sha256"] == sha256_file(tmp_path / "out" / "run.json")


@pytest.fixture
def measured(tmp_path):
    """A width run (widths and counts) over the constructed three-frame folder (one 20 mm stalk a frame):
    (run, truth, row)."""
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["width", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    row = tmp_path / "row.csv"
    row.write_text("position_m\n0.0\n")
    return tmp_path / "out", coco, row


def test_evaluate_refuses_an_out_that_would_overwrite_what_it_reads(measured):
    from typer.testing import CliRunner

    from phenocli.cli import app
    run, coco, row = measured
    before = (run / "plots.csv").read_bytes()
    # the run's own plots.csv has the name of the evaluation's per-plot table
    r = CliRunner().invoke(app, ["evaluate", str(run), "--truth", str(coco), "--row", str(row), "--out", str(run)])
    assert r.exit_code == 2 and "would overwrite" in r.output and str(run / "plots.csv") in r.output
    assert (run / "plots.csv").read_bytes() == before and not (run / "metrics.csv").exists()
    # the folder the run read its frames from holds the user's plots.csv
    inp = run.parent / "in"
    (inp / "plots.csv").write_text("plot_id,start_m,end_m\nP1,0,1\n")
    r = CliRunner().invoke(app, ["evaluate", str(run), "--truth", str(coco), "--out", str(inp)])
    assert r.exit_code == 2 and "the folder the run read its frames from" in r.output
    assert (inp / "plots.csv").read_text() == "plot_id,start_m,end_m\nP1,0,1\n"
    # a run without plots.csv may be evaluated into itself: nothing of it is overwritten
    (run / "plots.csv").unlink()
    r = CliRunner().invoke(app, ["evaluate", str(run), "--truth", str(coco), "--out", str(run)])
    assert r.exit_code == 0 and (run / "metrics.csv").exists()


def test_truth_of_other_frames_is_an_error_not_a_perfect_score(measured, tmp_path):
    from phenocli.errors import PhenoError
    run, coco, _ = measured
    data = json.loads(coco.read_text())
    for im in data["images"]:
        im["file_name"] = im["file_name"].replace("f", "other_f")
    other = tmp_path / "other.json"
    other.write_text(json.dumps(data))
    evaluate_run(run, coco, None, tmp_path / "eval")
    with pytest.raises(PhenoError, match="names none of the run's 3 frame"):
        evaluate_run(run, other, None, tmp_path / "eval")
    assert (tmp_path / "eval" / "metrics.csv").exists()      # the earlier evaluation is untouched


def test_a_run_whose_frames_all_failed_is_no_perfect_score(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    from phenocli.errors import PhenoError
    coco = write_input_folder(tmp_path / "in")
    for npy in (tmp_path / "in" / "disparity").glob("*.npy"):
        np.save(npy, np.zeros((5, 5), np.float32))           # every frame fails
    r = CliRunner().invoke(app, ["width", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 1
    with pytest.raises(PhenoError, match="no processed frame to score"):
        evaluate_run(tmp_path / "out", coco, None, tmp_path / "eval")


def test_labels_without_calipers_widths_give_detection_figures_and_no_width_error(measured, tmp_path):
    run, coco, _ = measured
    data = json.loads(coco.read_text())
    for a in data["annotations"]:
        a.pop("diameter_mm", None)
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(data))
    m = evaluate_run(run, bare, None, tmp_path / "eval")
    got = dict(zip(m["metric"], m["value"]))
    assert got["det_f1"] == 1.0 and got["det_n_frames"] == 3 and got["width_n_measured"] == 0
    assert math.isnan(got["width_mae"]) and "no diameter_mm" in m.attrs["notes"][0]
    assert not (tmp_path / "eval" / "width_scatter.png").exists()
    # calipers on one stalk of three: the error is over that one
    data["annotations"][0]["diameter_mm"] = 25.0
    bare.write_text(json.dumps(data))
    m = evaluate_run(run, bare, None, tmp_path / "eval")
    got = dict(zip(m["metric"], m["value"]))
    assert got["width_n_measured"] == 1 and got["width_bias"] == pytest.approx(-5.0, abs=1.0)
    data["annotations"][0]["diameter_mm"] = "20"
    bare.write_text(json.dumps(data))
    from phenocli.errors import PhenoError
    with pytest.raises(PhenoError, match=r"annotations\[0\] has diameter_mm '20'"):
        evaluate_run(run, bare, None, tmp_path / "eval")


def test_a_frame_where_a_width_only_run_found_nothing_counts_its_misses(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    dets = json.loads(coco.read_text())
    f2 = next(im["id"] for im in dets["images"] if im["file_name"].endswith("f2.png"))
    dets["annotations"] = [a for a in dets["annotations"] if a["image_id"] != f2]   # the run misses f2's stalk
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    pipe = tmp_path / "widths.yaml"
    pipe.write_text("stages:\n  - width: {}\n")                  # no count: no frames.csv, no detections.json
    r = CliRunner().invoke(app, ["run", str(pipe), str(tmp_path / "in"), "-d", str(tmp_path / "dets.json"),
                                 "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    assert not (tmp_path / "out" / "frames.csv").exists() and not (tmp_path / "out" / "detections.json").exists()
    got = dict(zip(*evaluate_run(tmp_path / "out", coco, None, tmp_path / "eval")[["metric", "value"]].to_numpy().T))
    assert got["det_n_frames"] == 3 and got["det_fn"] == 1 and got["det_recall"] == pytest.approx(2 / 3)


def test_frames_named_like_missing_values_stay_names(tmp_path):
    from phenocli.evaluate import _read_names_csv
    (tmp_path / "frames.csv").write_text("frame,position_m,n_stalks\nNA,0.0,3\nnull,,4\nnan,0.5,\n")
    t = _read_names_csv(tmp_path / "frames.csv", "frame")
    assert list(t["frame"]) == ["NA", "null", "nan"]
    assert math.isnan(t["position_m"][1]) and math.isnan(t["n_stalks"][2]) and t["n_stalks"][0] == 3


def test_evaluate_names_a_missing_run_folder_and_a_stems_run_and_says_what_it_wrote(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "nope"), "--truth", str(coco)])
    assert r.exit_code == 2 and r.output == f"phenocli: {tmp_path / 'nope'}: run folder does not exist\n"
    (tmp_path / "st").mkdir()
    (tmp_path / "st" / "stems.csv").write_text("frame\n")
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "st"), "--truth", str(coco)])
    assert r.exit_code == 2 and "it is a `phenocli stems` run: score stems with `phenocli stems --truth`" in r.output
    (tmp_path / "cut" / ".phenocli").mkdir(parents=True)
    (tmp_path / "cut" / ".phenocli" / "state.json").write_text("{}")        # a run stopped before its reports
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "cut"), "--truth", str(coco)])
    assert r.exit_code == 2 and "a run into it has not finished: run it again to finish, and then evaluate" in r.output
    r = CliRunner().invoke(app, ["width", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    nodiam = json.loads(coco.read_text())
    for a in nodiam["annotations"]:
        a.pop("diameter_mm", None)
    (tmp_path / "nodiam.json").write_text(json.dumps(nodiam))
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "out"), "--truth", str(tmp_path / "nodiam.json"),
                                 "--out", str(tmp_path / "ev")])
    assert r.exit_code == 0, r.output
    said = r.output.strip().splitlines()[-1]
    assert said == f"wrote metrics.csv, width_errors.csv, evaluation.json to {tmp_path / 'ev'}"
    assert sorted(p.name for p in (tmp_path / "ev").iterdir()) == ["evaluation.json", "metrics.csv", "width_errors.csv"]


def test_evaluate_notes_another_measuring_height_and_refuses_truth_at_another_size(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["count", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q",
                                 "--set", "width.height_cm=25"])
    assert r.exit_code == 0, r.output
    data = json.loads(coco.read_text())
    data["info"] = {"diameter_height_cm": 30.48}
    (tmp_path / "truth.json").write_text(json.dumps(data))
    metrics = evaluate_run(tmp_path / "out", tmp_path / "truth.json", None, tmp_path / "ev")
    assert ("the run measured at 25 cm above the ground, the truth's diameters are at 30.48 cm: the width errors "
            "include the stalks' taper between the two") in metrics.attrs["notes"]
    prov = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert (prov["run_height_cm"], prov["truth_height_cm"]) == (25.0, 30.48)
    for im in data["images"]:
        im["width"], im["height"] = im["width"] // 2, im["height"] // 2
    (tmp_path / "half.json").write_text(json.dumps(data))
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "out"), "--truth", str(tmp_path / "half.json")])
    assert r.exit_code == 2 and r.output == (f"phenocli: {tmp_path / 'half.json'}: labels f0 at 320×300, the run's "
                                             "frames are 640×600: is it the truth of images at another size?\n")


def test_truth_of_several_categories_is_scored_on_the_stalks_label(tmp_path):
    from typer.testing import CliRunner

    from constructed import write_input_folder
    from phenocli.cli import app
    coco = write_input_folder(tmp_path / "in")
    r = CliRunner().invoke(app, ["width", str(tmp_path / "in"), "-d", str(coco), "-o", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0, r.output
    plain = dict(zip(*evaluate_run(tmp_path / "out", coco, None, tmp_path / "e0")[["metric", "value"]].to_numpy().T))
    data = json.loads(coco.read_text())
    data["categories"].append({"id": 7, "name": "leaf"})
    data["annotations"].append(dict(data["annotations"][0], id=999, category_id=7, bbox=[300, 10, 60, 30]))
    (tmp_path / "mixed.json").write_text(json.dumps(data))
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "out"), "--truth", str(tmp_path / "mixed.json")])
    assert r.exit_code == 2 and "labels objects of 2 categories" in r.output and "--label NAME" in r.output
    name = data["categories"][0]["name"]
    got = dict(zip(*evaluate_run(tmp_path / "out", tmp_path / "mixed.json", None, tmp_path / "e1", label=name)
                   [["metric", "value"]].to_numpy().T))
    assert got["det_n_gt"] == plain["det_n_gt"] and got["det_f1"] == plain["det_f1"]     # the leaf is not a stalk
    assert json.loads((tmp_path / "e1" / "evaluation.json").read_text())["truth_label"] == name
