"""Training and evaluation that do not lose or mislabel a user's work: weights kept while a new run
trains, resumes on changed labels refused, labels left out named, stale evaluations removed.

Tiny stand-in models (tests/test_training.py's) so every run takes seconds.
"""

from __future__ import annotations

import json

import cv2
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from constructed import write_input_folder
from phenocli.cli import _after_stop, app
from phenocli.errors import PhenoError
from phenocli.training import datasets as D
from phenocli.training import engine as E
from phenocli.training import train as T
from test_training import _labelme, stand_ins, write_coco_folder, write_cvat_export  # noqa: F401

KW = dict(batch_size=1, lr=0.005, device="cpu", progress=False, workers=0)


def stop_at(epoch: int, msgs: list | None = None):
    """A log that stops the run (as Ctrl-C would) once epoch ``epoch`` is done and checkpointed."""
    def log(msg):
        if msgs is not None:
            msgs.append(msg)
        if msg.startswith(f"epoch {epoch}/"):
            raise KeyboardInterrupt
    return log


def test_a_new_run_stopped_half_way_leaves_the_weights_that_were_there(tmp_path, stand_ins):
    data = write_coco_folder(tmp_path / "scene", 3)
    out = tmp_path / "good.pt"
    T.train_segmenter(data, out, epochs=1, log=lambda m: None, **KW)
    before = out.read_bytes()
    msgs = []
    with pytest.raises(KeyboardInterrupt):
        T.train_segmenter(data, out, epochs=3, log=stop_at(2, msgs), **KW)
    assert out.read_bytes() == before                          # untouched: the good weights are still there
    assert any("exists and is replaced by this run's weights when it ends" in m and "--resume" in m for m in msgs)
    assert torch.load(str(out) + ".ckpt", weights_only=True)["epoch"] == 1    # ... and the run can go on
    T.train_segmenter(data, out, resume=str(out) + ".ckpt", log=lambda m: None, **KW)
    assert out.read_bytes() != before and stand_ins[-1][1]["complete"] is True


def test_a_run_into_a_new_file_keeps_its_best_epoch_there_as_it_goes(tmp_path, stand_ins):
    data = write_coco_folder(tmp_path / "scene", 3)
    with pytest.raises(KeyboardInterrupt):
        T.train_segmenter(data, tmp_path / "new.pt", epochs=3, log=stop_at(2), **KW)
    assert (tmp_path / "new.pt").is_file() and stand_ins[-1][1]["complete"] is False


def test_resume_refuses_changed_labels_and_keeps_the_first_command(tmp_path, stand_ins, monkeypatch):
    data = write_coco_folder(tmp_path / "scene", 3)
    out = tmp_path / "b.pt"
    monkeypatch.setattr("sys.argv", ["phenocli", "train", "segmenter", "--epochs", "3", "--first"])
    with pytest.raises(KeyboardInterrupt):
        T.train_segmenter(data, out, epochs=3, log=stop_at(1), **KW)
    ckpt = torch.load(str(out) + ".ckpt", weights_only=True)
    assert ckpt["labels_sha256"] == T.labels_sha256(D.find_records(data).records)
    monkeypatch.setattr("sys.argv", ["phenocli", "train", "segmenter", "--resume", "b.pt.ckpt"])
    T.train_segmenter(data, out, resume=str(out) + ".ckpt", log=lambda m: None, **KW)
    meta = stand_ins[-1][1]
    assert meta["command"][-1] == "--first" and meta["resumed"][-1]["command"][-1] == "b.pt.ckpt"
    assert meta["labels_sha256"] == ckpt["labels_sha256"]
    coco = json.loads((data / "truth" / "coco.json").read_text())
    coco["annotations"] = coco["annotations"][:-1]              # a label deleted, the images the same
    (data / "truth" / "coco.json").write_text(json.dumps(coco))
    with pytest.raises(PhenoError, match="labels have changed since this checkpoint"):
        T.train_segmenter(data, out, resume=str(out) + ".ckpt", epochs=5, log=lambda m: None, **KW)


def test_a_tie_keeps_the_later_epoch():
    assert E.is_better(0.5, 0.5) and E.is_better(0.6, 0.5) and not E.is_better(0.4, 0.5)
    assert E.is_better(0.0, None) and not E.is_better(float("nan"), 0.1)


def test_labels_left_out_by_label_are_named_with_their_counts(tmp_path):
    _labelme(tmp_path / "lm", "a", ["stalk", "Stalk ", "stem"])
    _labelme(tmp_path / "lm", "b", ["stalk", "stem"])
    ds = D.find_records(tmp_path / "lm", label="stalk")
    assert [len(r.shapes) for r in ds.records] == [1, 1]
    note = [n for n in ds.notes if "labelled otherwise than 'stalk'" in n]
    assert len(note) == 1 and "'stem' (2)" in note[0] and "'Stalk ' (1)" in note[0]
    coco = write_coco_folder(tmp_path / "coco", 2)
    d = json.loads((coco / "truth" / "coco.json").read_text())
    d["categories"].append({"id": 2, "name": "leaf"})
    d["annotations"].append({**d["annotations"][0], "id": 99, "category_id": 2})
    (coco / "truth" / "coco.json").write_text(json.dumps(d))
    ds = D.find_records(coco, label="stalk")
    assert any("labelled otherwise than 'stalk'" in n and "'leaf' (1)" in n for n in ds.notes)


def test_crowd_only_labels_with_label_say_crowd_and_a_short_polygon_says_so(tmp_path):
    folder = write_cvat_export(tmp_path / "export")
    with pytest.raises(PhenoError, match=r"no object is labelled 'stalk' but crowd annotations \(1\).*--crowd"):
        D.find_records(folder, label="stalk")
    assert len(D.find_records(folder, label="stalk", crowd=True).records[0].shapes) == 1
    _labelme(tmp_path / "lm", "a", ["stalk", "stalk"])
    j = json.loads((tmp_path / "lm" / "a.json").read_text())
    j["shapes"][1]["points"] = j["shapes"][1]["points"][:2]
    (tmp_path / "lm" / "a.json").write_text(json.dumps(j))
    ds = D.find_records(tmp_path / "lm")
    assert any("1 polygon(s) skipped: a polygon needs at least 3 points" in n for n in ds.notes)


def test_a_stopped_training_run_says_how_to_go_on():
    assert "--resume w/a.pt.ckpt" in _after_stop(["train", "detector", "--data", "d", "--out", "w/a.pt"])
    assert "--resume w/a.pt.ckpt" in _after_stop(["train", "segmenter", "--out=w/a.pt"])
    assert "a rerun goes on from there" in _after_stop(["width", "in", "-o", "out"])
    assert _after_stop(["synth", "x"]) == ""


# ---------------------------------------------------------------------------------------- evaluation

def test_a_rerun_with_other_outputs_removes_the_evaluation_and_an_unchanged_one_keeps_it(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    run = CliRunner()
    assert run.invoke(app, ["width", str(inp), "-d", str(coco), "-o", str(out), "-q"]).exit_code == 0
    r = run.invoke(app, ["evaluate", str(out), "--truth", str(coco)])
    assert r.exit_code == 0, r.output
    ev = json.loads((out / "evaluation" / "evaluation.json").read_text())
    assert set(ev["scored_sha256"]) >= {"stalks.csv", "detections.json"} and "weights" in ev
    assert run.invoke(app, ["width", str(inp), "-d", str(coco), "-o", str(out), "-q"]).exit_code == 0
    assert (out / "evaluation" / "metrics.csv").is_file()      # nothing changed: the figures stand
    r = run.invoke(app, ["width", str(inp), "-d", str(coco), "-o", str(out), "-q", "--set", "width.height_cm=20"])
    assert r.exit_code == 0 and "removed the evaluation of this run's earlier outputs" in r.output
    assert not (out / "evaluation" / "metrics.csv").exists() and not (out / "evaluation" / "evaluation.json").exists()
    warnings = json.loads((out / "run.json").read_text())["result"]["warnings"]
    assert any("removed the evaluation" in w for w in warnings)


def test_truth_with_one_frame_at_another_size_names_the_truth(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    run = CliRunner()
    assert run.invoke(app, ["width", str(inp), "-d", str(coco), "-o", str(out), "-q"]).exit_code == 0
    truth = json.loads(coco.read_text())
    truth["images"][1].update(width=2 * truth["images"][1]["width"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(truth))
    r = run.invoke(app, ["evaluate", str(out), "--truth", str(bad)])
    assert r.exit_code == 2 and r.output.startswith(f"phenocli: {bad}: labels ") and "1 of the 3 frames" in r.output


def test_a_pipeline_warns_of_weights_whose_training_did_not_finish(tmp_path):
    from phenocli.models.weights import load_weights, read_weights, save_weights
    model, info = load_weights("weights/segmenter.pt", "segmenter")
    half = tmp_path / "half.pt"
    save_weights(half, model, "segmenter", info["config"],
                 {**read_weights("weights/segmenter.pt")["meta"], "complete": False, "epochs_run": 2, "epochs": 8})
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    boxes = json.loads(coco.read_text())
    for a in boxes["annotations"]:
        a.pop("segmentation", None)                             # boxes only: the segmenter makes the masks
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    r = CliRunner().invoke(app, ["width", str(inp), "-d", str(tmp_path / "boxes.json"), "-o", str(out), "-q",
                                 "--segmenter", str(half)])
    assert r.exit_code == 0, r.output
    assert "training run that stopped after epoch 2 of 8 (complete: false)" in r.output and "--resume" in r.output
    warnings = json.loads((out / "run.json").read_text())["result"]["warnings"]
    assert any("complete: false" in w for w in warnings)


def test_threads_limits_torch_and_zero_is_refused(tmp_path, stand_ins, capsys):
    data = write_coco_folder(tmp_path / "scene", 3)
    was = torch.get_num_threads()
    try:
        assert T.main(["segmenter", "--data", str(data), "--out", str(tmp_path / "s.pt"), "--epochs", "1",
                       "--workers", "0", "--threads", "1", "-q"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(was)
    assert T.main(["segmenter", "--data", str(data), "--out", str(tmp_path / "t.pt"), "--threads", "0", "-q"]) == 2
    assert "--threads must be >= 1" in capsys.readouterr().err


def test_another_folders_truth_with_the_same_frame_names_gets_a_note(tmp_path):
    run = CliRunner()
    coco_a = write_input_folder(tmp_path / "row_a")
    coco_c = write_input_folder(tmp_path / "row_c")
    for f in (tmp_path / "row_c" / "left").glob("*.png"):        # another row's images under the same names
        cv2.imwrite(str(f), 255 - cv2.imread(str(f)))
    (tmp_path / "row_a" / "truth").mkdir()
    truth_a = tmp_path / "row_a" / "truth" / "coco.json"        # beside its images, as phenocli synth lays it
    truth_a.write_text(coco_a.read_text())
    assert run.invoke(app, ["width", str(tmp_path / "row_c"), "-d", str(coco_c), "-o", str(tmp_path / "out"),
                            "-q"]).exit_code == 0
    r = run.invoke(app, ["evaluate", str(tmp_path / "out"), "--truth", str(truth_a)])
    assert r.exit_code == 0 and "is it another folder's truth?" in r.output, r.output
    (tmp_path / "row_c" / "truth").mkdir()
    truth_c = tmp_path / "row_c" / "truth" / "coco.json"
    truth_c.write_text(coco_c.read_text())
    r = run.invoke(app, ["evaluate", str(tmp_path / "out"), "--truth", str(truth_c)])
    assert r.exit_code == 0 and "another folder's truth" not in r.output, r.output
