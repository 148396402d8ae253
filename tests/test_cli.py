"""The command line end to end on a constructed input folder: reports, reruns, bad input."""

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from constructed import write_input_folder
from phenocli import __version__
from phenocli.cli import app
from phenocli.pipeline import shipped
from phenocli.reports import sha256_file

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def folder(tmp_path):
    coco = write_input_folder(tmp_path / "in")
    return tmp_path / "in", coco, tmp_path / "out"


def test_width_writes_reports_with_units_and_provenance(folder):
    inp, coco, out = folder
    r = invoke("width", inp, "--detections", coco, "--out", out, "--overlays", "-q")
    assert r.exit_code == 0, r.output
    stalks = pd.read_csv(out / "stalks.csv")
    for col in ("frame", "stalk_id", "x1", "y1", "x2", "y2", "width_px", "width_mm", "depth_m", "height_cm", "status"):
        assert col in stalks.columns
    assert (stalks["status"] == "ok").all()
    assert stalks["width_mm"].to_numpy() == pytest.approx(20.0, abs=1.0)
    frames = pd.read_csv(out / "frames.csv")
    assert list(frames["n_stalks"]) == [1, 1, 1]
    plots = pd.read_csv(out / "plots.csv")
    assert plots.loc[0, "n_measured"] >= 1 and plots.loc[0, "width_mm_median"] == pytest.approx(20.0, abs=1.0)
    run = json.loads((out / "run.json").read_text())
    assert run["phenocli_version"] == __version__
    assert run["calibration"]["sha256"] and run["inputs"]["listing_sha256"] and run["inputs"]["detections_sha256"]
    stages = {k: v for st in run["config"]["stages"] for k, v in st.items()}
    assert stages["width"]["height_cm"] == 30.48
    assert run["weights"] == {}  # the masks came with the detections: no network was used
    assert (out / "overlays" / "f0.png").exists()
    assert pd.read_csv(out / "failures.csv").empty
    assert not list(out.rglob("*.tmp"))


def test_rerun_skips_finished_frames_and_force_redoes(folder):
    inp, coco, out = folder
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0
    per_frame = out / "stalks" / "f1.csv"
    stamp = per_frame.stat().st_mtime_ns
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert "0 frame(s) processed, 3 already done" in r.output
    assert per_frame.stat().st_mtime_ns == stamp
    # a changed parameter makes earlier outputs stale
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--height-cm", "25")
    assert "3 frame(s) processed" in r.output
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--height-cm", "25", "--force")
    assert "3 frame(s) processed" in r.output


def test_one_bad_frame_is_recorded_and_the_batch_goes_on(folder):
    inp, coco, out = folder
    (inp / "left" / "f1.png").write_bytes(b"\x89PNG truncated")
    cv2.imwrite(str(inp / "right" / "f2.png"), np.zeros((10, 10, 3), np.uint8))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    assert f"wrote {out / 'failures.csv'}" in r.output and f"wrote {out / 'run.json'}" in r.output
    fail = pd.read_csv(out / "failures.csv")
    by = dict(zip(fail["frame"], fail["problem"]))
    assert "cannot read image" in by["f1"] and fail.loc[fail["frame"] == "f1", "file"].iloc[0].endswith("left/f1.png")
    assert "is 10×10 but the left image is 640×600" in by["f2"]
    assert list(pd.read_csv(out / "stalks.csv")["frame"]) == ["f0"]


def test_disparity_of_wrong_shape_names_the_file(folder):
    inp, coco, out = folder
    np.save(inp / "disparity" / "f0.npy", np.zeros((5, 5), np.float32))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert fail.loc[0, "file"].endswith("disparity/f0.npy")


def test_outputs_of_another_phenocli_version_are_redone(folder, monkeypatch):
    import phenocli
    inp, coco, out = folder
    assert "3 frame(s) processed" in invoke("width", inp, "-d", coco, "-o", out, "-q").output
    monkeypatch.setattr(phenocli, "__version__", "99.0.0")     # an upgrade
    assert "3 frame(s) processed" in invoke("width", inp, "-d", coco, "-o", out, "-q").output
    assert "0 frame(s) processed, 3 already done" in invoke("width", inp, "-d", coco, "-o", out, "-q").output


def test_a_stopped_run_keeps_the_frames_it_finished(folder, monkeypatch):
    import phenocli.runner as runner
    inp, coco, out = folder
    monkeypatch.setattr(runner, "STATE_SAVE_S", 1e9)      # no save during the run: only the final one
    real, seen = runner.Run._width, []

    def width_then_stop(self, frame, *a):
        if seen:
            raise KeyboardInterrupt                       # Ctrl-C in the second frame
        seen.append(frame.name)
        return real(self, frame, *a)
    monkeypatch.setattr(runner.Run, "_width", width_then_stop)
    with pytest.raises(KeyboardInterrupt):
        from phenocli.pipeline import load_pipeline
        runner.run_pipeline(load_pipeline("width"), runner.RunOptions(input=inp, out=out, detections=coco,
                                                                      progress=False))
    monkeypatch.setattr(runner.Run, "_width", real)
    saves, write = [], runner.atomic_write_json
    monkeypatch.setattr(runner, "atomic_write_json",
                        lambda obj, path: (saves.append(path.name), write(obj, path))[1])
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0 and "2 frame(s) processed, 1 already done" in r.output
    assert saves.count("state.json") == 1      # once for the run, not once a frame


def test_a_sigterm_stops_a_run_as_ctrl_c_does(folder, monkeypatch, capsys):
    import os
    import signal

    import phenocli.runner as runner
    from phenocli.cli import exit_on_sigterm
    from phenocli.pipeline import load_pipeline
    inp, coco, out = folder
    monkeypatch.setattr(runner, "STATE_SAVE_S", 1e9)
    real, seen = runner.Run._width, []

    def width_then_term(self, frame, *a):
        if seen:
            os.kill(os.getpid(), signal.SIGTERM)          # cron's timeout, in the second frame
        seen.append(frame.name)
        return real(self, frame, *a)
    monkeypatch.setattr(runner.Run, "_width", width_then_term)
    before = signal.getsignal(signal.SIGTERM)
    try:
        exit_on_sigterm()
        with pytest.raises(SystemExit) as stopped:
            runner.run_pipeline(load_pipeline("width"), runner.RunOptions(input=inp, out=out, detections=coco,
                                                                          progress=False))
    finally:
        signal.signal(signal.SIGTERM, before)
    assert stopped.value.code == 143
    monkeypatch.setattr(runner.Run, "_width", real)
    # the console script says so on stderr, for Ctrl-C too
    import sys

    from phenocli import cli
    for raised, said in ((SystemExit(143), "SIGTERM"), (KeyboardInterrupt(), "Ctrl-C (SIGINT)")):
        monkeypatch.setattr(runner.Run, "_width", lambda *a, exc=raised: (_ for _ in ()).throw(exc))
        monkeypatch.setattr(sys, "argv", ["phenocli", "width", str(inp), "-d", str(coco), "-o", str(out), "-q",
                                          "--force"])
        try:
            with pytest.raises(SystemExit) as stopped:
                cli.main_entry()
        finally:
            signal.signal(signal.SIGTERM, before)
        assert stopped.value.code == {"SIGTERM": 143}.get(said, 130)
        assert capsys.readouterr().err.endswith(f"phenocli: stopped by {said}: what was finished is kept, and a "
                                                "rerun goes on from there\n")
    # a command that resumes nothing promises nothing
    monkeypatch.setattr(cli, "app", lambda: (_ for _ in ()).throw(SystemExit(143)))
    monkeypatch.setattr(sys, "argv", ["phenocli", "evaluate", str(out), "--truth", str(coco)])
    with pytest.raises(SystemExit):
        cli.main_entry()
    signal.signal(signal.SIGTERM, before)
    assert capsys.readouterr().err == "phenocli: stopped by SIGTERM\n"
    monkeypatch.setattr(runner.Run, "_width", real)
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0 and "2 frame(s) processed, 1 already done" in r.output


def test_detections_that_the_run_would_replace_are_refused(folder):
    inp, coco, out = folder
    out.mkdir()
    (out / "detections.json").write_bytes(coco.read_bytes())
    for cmd in ("width", "segment"):
        r = invoke(cmd, inp, "-d", out / "detections.json", "-o", out, "-q")
        assert r.exit_code == 2 and "is the file this run writes" in r.output, r.output
    assert (out / "detections.json").read_bytes() == coco.read_bytes()


def test_no_overlay_is_left_showing_other_widths_than_the_reports(folder):
    inp, coco, out = folder
    assert invoke("width", inp, "-d", coco, "-o", out, "--overlays", "-q").exit_code == 0
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["f0.png", "f1.png", "f2.png"]
    # new settings without --overlays: the old drawings are of the 30.48 cm widths
    assert invoke("width", inp, "-d", coco, "-o", out, "-q", "--height-cm", "20").exit_code == 0
    assert not list((out / "overlays").glob("*.png"))
    assert invoke("width", inp, "-d", coco, "-o", out, "--overlays", "-q").exit_code == 0
    (inp / "right" / "f2.png").unlink()       # a frame gone from the run takes its drawing with it
    assert invoke("width", inp, "-d", coco, "-o", out, "--overlays", "-q").exit_code == 1
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["f0.png", "f1.png"]


def test_the_disparity_stage_checks_an_inputs_own_disparity_once(folder):
    inp, coco, out = folder
    np.save(inp / "disparity" / "f0.npy", np.zeros((5, 5), np.float32))
    r = invoke("disparity", inp, "-o", out, "-q")
    # nothing is computed for frames that bring their own, but a wrong one is no "already done"
    assert r.exit_code == 1 and "2 frame(s) processed, 0 already done" in r.output
    fail = pd.read_csv(out / "failures.csv")
    assert list(fail["frame"]) == ["f0"] and fail.loc[0, "file"].endswith("disparity/f0.npy")
    assert not (out / "disparity").exists()
    r = invoke("disparity", inp, "-o", out, "-q")
    assert "0 frame(s) processed, 2 already done" in r.output and r.exit_code == 1   # f0 is checked again
    np.save(inp / "disparity" / "f0.npy", np.full((600, 640), 20.0, np.float32))
    r = invoke("disparity", inp, "-o", out, "-q")
    assert r.exit_code == 0 and "1 frame(s) processed, 2 already done" in r.output


@pytest.mark.parametrize("breakage, expected", [
    ("no_calibration", "no calibration found"),
    ("ghost_image", "names image 'ghost'"),
    ("bad_calibration", "calib.yaml"),
])
def test_fatal_input_problems_are_one_line_and_exit_2(folder, breakage, expected):
    inp, coco, out = folder
    if breakage == "no_calibration":
        (inp / "calibration" / "calib.yaml").unlink()
    elif breakage == "ghost_image":
        data = json.loads(coco.read_text())
        data["images"][0]["file_name"] = "left/ghost.png"
        coco.write_text(json.dumps(data))
    else:
        (inp / "calibration" / "calib.yaml").write_text("fx: 1000\nfy: 1000\n")
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 2
    line = r.output.strip()
    assert expected in line and "\n" not in line and "Traceback" not in line
    assert not (out / "stalks.csv").exists()


def test_dry_run_lists_work_and_skips(folder):
    inp, coco, out = folder
    (inp / "left" / "orphan.png").write_bytes(b"x")
    r = invoke("width", inp, "-d", coco, "-o", out, "--dry-run")
    assert r.exit_code == 1, r.output          # as the run's would be: an input is skipped
    assert "process  f0" in r.output and "orphan.png: no right image" in r.output
    assert "f0  [disparity from input, 1 detection(s)]" in r.output
    assert not out.exists()
    # a pipeline without the disparity stage and no disparity files: the dry run says the frames will fail
    shutil.rmtree(inp / "disparity")
    nodisp = out.parent / "nodisp.yaml"
    nodisp.write_text("stages:\n  - width: {}\n  - count: {}\n")
    (inp / "left" / "orphan.png").unlink()
    r = invoke("run", nodisp, inp, "-d", coco, "-o", out, "--dry-run")
    assert r.exit_code == 1 and "f0  [no disparity: will fail" in r.output
    # the detect stage reads no disparity: none is mentioned, and nothing would fail
    r = invoke("detect", inp, "-o", out, "--dry-run")
    assert r.exit_code == 0 and "disparity" not in r.output.split("\n", 1)[1]


def test_config_template_and_check(tmp_path):
    t = tmp_path / "mine.yaml"
    assert invoke("config", "--template", t).exit_code == 0
    r = invoke("config", "--check", t)
    assert r.exit_code == 0 and "disparity → detect → segment → width → count" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("stages:\n  - width: {height_cm: -1, min_stalk_share: 1.5, nope: 1}\n")
    r = invoke("config", "--check", bad)
    assert r.exit_code == 2 and "height_cm must be between" in r.output and "unknown parameter 'nope'" in r.output
    assert "min_stalk_share must be between 0 and 1" in r.output


def test_depth_png_input_replaces_stereo_matching(folder):
    inp, coco, out = folder
    from constructed import CAM
    for npy in sorted((inp / "disparity").glob("*.npy")):
        d = np.load(npy)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth_mm = np.where(np.isfinite(d) & (d > 0), CAM.fx * CAM.baseline_m / d * 1000.0, 0)
        (inp / "depth").mkdir(exist_ok=True)
        cv2.imwrite(str(inp / "depth" / f"{npy.stem}.png"), np.round(depth_mm).astype(np.uint16))
        npy.unlink()
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    stalks = pd.read_csv(out / "stalks.csv")
    assert (stalks["status"] == "ok").all()
    assert stalks["width_mm"].to_numpy() == pytest.approx(20.0, abs=1.0)


def test_disparity_stage_on_its_own_and_its_rerun(tmp_path):
    from phenocli.synth import write_scene
    scene = tmp_path / "scene"
    write_scene(scene, frames=2, seed=3, width=320, height=240)
    out = tmp_path / "out"
    r = invoke("disparity", scene, "-o", out, "-q", "--set", "disparity.num_disparities=64")
    assert r.exit_code == 0, r.output
    d = np.load(out / "disparity" / "frame_0000.npy")
    truth = np.load(scene / "truth" / "disparity" / "frame_0000.npy")
    assert d.shape == (240, 320) and d.dtype == np.float32
    assert np.isnan(d[:, :5]).all()  # no match possible at the left border
    ok = np.isfinite(d)
    assert np.median(np.abs(d[ok] - truth[ok])) < 0.5
    r = invoke("disparity", scene, "-o", out, "-q", "--set", "disparity.num_disparities=64")
    assert "0 frame(s) processed, 2 already done" in r.output
    # after the disparity, a width run's dry run says the disparity is reused (an exact truth COCO
    # gives the boxes), and after that run, a new height keeps everything but the widths
    coco = scene / "truth" / "coco.json"
    args = ("width", scene, "-d", coco, "-o", out, "--set", "disparity.num_disparities=64")
    r = invoke(*args, "--dry-run")
    assert "process  frame_0000  [disparity of an earlier run, 9 detection(s)]" in r.output, r.output
    assert invoke(*args, "-q").exit_code == 0
    r = invoke(*args, "--height-cm", "25", "--dry-run")
    assert "process  frame_0000  [width (reusing segment), disparity of an earlier run, 9 detection(s)]" in r.output, r.output


# ---- regressions: inputs a field drive really holds ------------------------------------------------

def test_a_frame_without_detections_is_counted_as_zero(folder):
    inp, coco, out = folder
    data = json.loads(coco.read_text())
    data["annotations"] = [a for a in data["annotations"] if a["image_id"] != 2]
    coco.write_text(json.dumps(data))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    frames = pd.read_csv(out / "frames.csv")
    assert list(frames["n_stalks"]) == [1, 1, 0]
    assert (out / "plots.csv").exists() and (out / "run.json").exists()


def test_a_coco_file_for_other_image_sizes_or_without_a_frame(folder):
    inp, coco, out = folder
    data = json.loads(coco.read_text())
    assert {(im["width"], im["height"]) for im in data["images"]} == {(640, 600)}
    small = json.loads(json.dumps(data))
    for im in small["images"]:
        im["width"], im["height"] = 320, 300
    (inp.parent / "small.json").write_text(json.dumps(small))
    r = invoke("width", inp, "-d", inp.parent / "small.json", "-o", out, "-q")
    assert r.exit_code == 2 and not out.exists()
    assert r.output == (f"phenocli: {inp.parent / 'small.json'}: is for 320×300 images (f0), the frames are 640×600: "
                        "its boxes would be on the wrong pixels (scale them, or export at the frames' size)\n")
    # one frame at another size, and one not listed: those two fail, the third is measured
    one = json.loads(json.dumps(data))
    one["images"][0]["width"] = 320
    gone = one["images"][2]["id"]
    one["images"] = one["images"][:2]
    one["annotations"] = [a for a in one["annotations"] if a["image_id"] != gone]
    (inp.parent / "one.json").write_text(json.dumps(one))
    r = invoke("width", inp, "-d", inp.parent / "one.json", "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv").set_index("frame")
    assert fail.loc["f0", "problem"] == "lists this frame at 320×600, the image the run sees is 640×600"
    assert fail.loc["f2", "problem"].startswith("does not list this frame in its images: the tool that made it did "
                                                "not look at it")
    assert fail.loc["f2", "file"] == str(inp.parent / "one.json") and fail.loc["f2", "stage"] == "detect"
    assert list(pd.read_csv(out / "frames.csv")["frame"]) == ["f1"]
    r = invoke("width", inp, "-d", inp.parent / "one.json", "-o", out, "--dry-run")
    assert "f2  [disparity from input, not in the detections file's images: will fail]" in r.output, r.output


def test_weights_a_run_does_not_use_are_named_in_a_warning(folder):
    inp, coco, out = folder
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--detector", "weights/detector.pt", "--set",
               "segment.keep_existing=true", "--segmenter", "weights/segmenter.pt")
    assert r.exit_code == 0, r.output
    warnings = json.loads((out / "run.json").read_text())["result"]["warnings"]
    assert f"weights/detector.pt: detector weights not used, since the boxes come from {coco}" in warnings
    assert (f"weights/segmenter.pt: segmenter weights not used, since every box of {coco} has its mask and "
            "segment.keep_existing is true") in warnings


def test_swapped_left_and_right_images_are_refused_before_any_work(tmp_path):
    from phenocli.synth import write_scene
    scene = tmp_path / "scene"
    write_scene(scene, frames=2, seed=3, width=320, height=240)
    assert invoke("disparity", scene, "-o", tmp_path / "ok", "-q", "--dry-run").exit_code == 0
    (scene / "left").rename(scene / "l")
    (scene / "right").rename(scene / "left")
    (scene / "l").rename(scene / "right")
    r = invoke("disparity", scene, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 2 and not (tmp_path / "out").exists()
    assert r.output.startswith(f"phenocli: {scene / 'left' / 'frame_0000.png'}: the stereo pair matches far better "
                               "with left and right swapped (")
    assert r.output.rstrip().endswith("are the left/ and right/ images (or the bag's --left/--right topics) swapped?")


def test_a_coco_file_of_several_categories_needs_the_stalks_label(folder):
    inp, coco, out = folder
    data = json.loads(coco.read_text())
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0
    plain = pd.read_csv(out / "stalks.csv")
    cat = data["categories"][0]
    data["categories"].append({"id": 7, "name": "leaf"})
    leaf = dict(data["annotations"][0], id=999, category_id=7, bbox=[10, 10, 50, 30])
    leaf.pop("segmentation", None)
    data["annotations"].append(leaf)
    mixed = inp.parent / "mixed.json"
    mixed.write_text(json.dumps(data))
    r = invoke("width", inp, "-d", mixed, "-o", inp.parent / "o1", "-q")
    assert r.exit_code == 2 and r.output == (f"phenocli: {mixed}: labels objects of 2 categories (leaf, {cat['name']}): "
                                             "give the stalks' with --label NAME\n")
    for label in (cat["name"], cat["name"][:2] + "*"):
        r = invoke("width", inp, "-d", mixed, "--label", label, "-o", inp.parent / f"o_{len(label)}", "-q")
        assert r.exit_code == 0, r.output
        got = pd.read_csv(inp.parent / f"o_{len(label)}" / "stalks.csv")
        assert got[["frame", "width_mm"]].equals(plain[["frame", "width_mm"]])      # the leaf is not a stalk
    # another label is another run: the frames are redone, and run.json says which label it was
    r = invoke("width", inp, "-d", mixed, "--label", "leaf", "-o", inp.parent / f"o_{len(cat['name'])}", "-q")
    assert r.exit_code == 0 and "0 frame(s) processed" not in r.output, r.output
    run = json.loads((inp.parent / f"o_{len(cat['name'])}" / "run.json").read_text())
    assert run["inputs"]["detections_label"] == "leaf" and run["inputs"]["detections_sha256"] == sha256_file(mixed)
    # a label the file declares but no annotation uses: no stalk, not an error (an empty drive)
    only_leaves = dict(data, annotations=[leaf])
    (inp.parent / "leaves.json").write_text(json.dumps(only_leaves))
    r = invoke("width", inp, "-d", inp.parent / "leaves.json", "--label", cat["name"], "-o", inp.parent / "o4", "-q")
    assert r.exit_code == 0 and len(pd.read_csv(inp.parent / "o4" / "stalks.csv")) == 0
    r = invoke("width", inp, "-d", mixed, "--label", "Stalk_X", "-o", inp.parent / "o2", "-q")
    assert r.exit_code == 2 and f"no category matches --label 'Stalk_X' (its annotations are of: leaf, {cat['name']})" in r.output
    (inp.parent / "boxes.csv").write_text("frame,x1,y1,x2,y2\nf0,1,1,20,200\n")
    r = invoke("width", inp, "-d", inp.parent / "boxes.csv", "--label", "stalk", "-o", inp.parent / "o3", "-q")
    assert r.exit_code == 2 and "a CSV of boxes has no categories" in r.output


def test_numeric_frame_names_keep_their_zeros(tmp_path):
    coco = write_input_folder(tmp_path / "in", frames=("0001", "0002", "0003"))
    r = invoke("width", tmp_path / "in", "-d", coco, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 0, r.output
    assert list(pd.read_csv(tmp_path / "out" / "frames.csv", dtype={"frame": str})["frame"]) == ["0001", "0002", "0003"]
    assert (tmp_path / "out" / "plots.csv").exists()  # positions from frames.csv were found


def test_an_out_folder_a_run_did_not_make_is_never_overwritten(folder, tmp_path):
    inp, coco, out = folder
    other = tmp_path / "day2"                       # another frame folder, with its positions
    write_input_folder(other, frames=("g0",))
    before = {p.name: p.read_bytes() for p in other.glob("*.csv")}
    assert "frames.csv" in before
    r = invoke("width", inp, "-d", coco, "-o", other, "-q")
    assert r.exit_code == 2 and r.output.count("\n") == 1
    assert r.output.startswith(f"phenocli: {other / 'frames.csv'}: not written by a phenocli run into this folder")
    assert {p.name: p.read_bytes() for p in other.glob("*.csv")} == before
    truth = tmp_path / "truth"
    (truth / "stalks").mkdir(parents=True)
    (truth / "stalks" / "f0.csv").write_text("mine\n")
    r = invoke("count", inp, "-d", coco, "-o", truth, "-q")
    assert r.exit_code == 2 and f"{truth / 'stalks'}: holds files not written by a phenocli run" in r.output
    assert (truth / "stalks" / "f0.csv").read_text() == "mine\n"
    # a run's own folder, and one killed before its first save, are the run's
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0
    (out / ".phenocli" / "state.json").write_text("{}")
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0


def test_a_frames_csv_that_names_none_of_the_frames_is_refused(folder):
    inp, coco, out = folder
    (inp / "frames.csv").write_text("frame,position_m\nf_0,0.0\nf_1,0.1\n")        # a typo
    r = invoke("count", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 2 and not out.exists()
    assert r.output == (f"phenocli: {inp / 'frames.csv'}: names none of the input's 3 frame(s) (it has 'f_0', the "
                        "input 'f0'): is it another folder's?\n")
    (inp / "frames.csv").write_text("frame,position_m\nf0,0.0\nf_1,0.1\n")          # one placed: a warning
    r = invoke("count", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0 and "no position for 2 frame(s), e.g. f1" in r.output


def test_out_folder_named_like_a_pipeline(folder, monkeypatch):
    inp, coco, out = folder
    monkeypatch.chdir(out.parent)
    for _ in range(2):
        r = invoke("width", inp, "-d", coco, "-o", "width", "-q")
        assert r.exit_code == 0, r.output


def test_missing_right_image_of_a_named_frame_is_a_per_frame_failure(folder):
    inp, coco, out = folder
    (inp / "right" / "f2.png").unlink()
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert fail.loc[0, "frame"] == "f2" and "no right image" in fail.loc[0, "problem"]
    assert len(pd.read_csv(out / "stalks.csv")) == 2


def test_calibration_for_another_image_size_is_fatal_before_work(folder):
    inp, coco, out = folder
    calib = inp / "calibration" / "calib.yaml"
    calib.write_text(calib.read_text().replace("image_width: 640", "image_width: 1280"))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 2 and "is for 1280×600 images" in r.output
    assert not (out / "stalks.csv").exists()


def test_new_detections_keep_disparity_and_replaced_inputs_are_redone(tmp_path):
    from phenocli.synth import write_scene
    scene = tmp_path / "scene"
    write_scene(scene, frames=2, seed=4, width=320, height=240, truth_disparity=False)
    out = tmp_path / "out"
    coco = scene / "truth" / "coco.json"
    args = ("width", scene, "-d", coco, "-o", out, "-q", "--set", "disparity.num_disparities=64")
    assert invoke(*args).exit_code == 0
    disp = out / "disparity" / "frame_0000.npy"
    stamp = disp.stat().st_mtime_ns
    data = json.loads(coco.read_text())
    data["annotations"] = data["annotations"][:-1]
    coco.write_text(json.dumps(data))
    r = invoke(*args)
    assert "2 frame(s) processed" in r.output           # widths redone for the new detections ...
    assert disp.stat().st_mtime_ns == stamp             # ... on the disparity already computed
    left = scene / "left" / "frame_0001.png"
    left.write_bytes(left.read_bytes())                 # the same frame name, new data
    r = invoke(*args)
    assert "1 frame(s) processed, 1 already done" in r.output



def test_a_new_depth_unit_redoes_only_the_frames_given_depth_pngs(tmp_path, monkeypatch):
    from phenocli import disparity_io
    from phenocli.calibration import load_calibration
    from phenocli.synth import write_scene
    scene = tmp_path / "scene"
    write_scene(scene, frames=2, seed=4, width=320, height=240)
    cal = load_calibration(scene / "calibration")
    truth = np.load(scene / "truth" / "disparity" / "frame_0000.npy")
    depth_mm = np.where(np.isfinite(truth) & (truth > 0), cal.fx * cal.baseline_m * 1000.0 / truth, 0)
    (scene / "depth").mkdir()
    cv2.imwrite(str(scene / "depth" / "frame_0000.png"), np.round(depth_mm).astype(np.uint16))
    shutil.rmtree(scene / "truth" / "disparity")
    out = tmp_path / "out"
    args = ("width", scene, "-d", scene / "truth" / "coco.json", "-o", out, "-q",
            "--set", "disparity.num_disparities=64")
    r = invoke(*args)
    assert r.exit_code == 0, r.output
    matched = out / "disparity" / "frame_0001.npy"            # frame_0001 has no depth PNG
    assert matched.exists() and not (out / "disparity" / "frame_0000.npy").exists()
    stamps = {p.name: p.stat().st_mtime_ns for p in (matched, out / "stalks" / "frame_0001.csv")}
    before = pd.read_csv(out / "stalks" / "frame_0000.csv")
    r = invoke(*args, "--set", "disparity.depth_png_unit_mm=1.05")
    assert r.exit_code == 2 and r.output.rstrip().endswith("not at the 1.05 mm set: --set disparity.depth_png_unit_mm=1")
    # a pair that cannot tell (as an untextured one cannot) lets the set unit through
    monkeypatch.setattr(disparity_io, "better_depth_unit", lambda errors, unit_mm: None)
    r = invoke(*args, "--set", "disparity.depth_png_unit_mm=1.05")
    assert r.exit_code == 0, r.output
    assert "1 frame(s) processed, 1 already done" in r.output
    assert {p.name: p.stat().st_mtime_ns for p in (matched, out / "stalks" / "frame_0001.csv")} == stamps
    after = pd.read_csv(out / "stalks" / "frame_0000.csv")
    ok = before["depth_m"].notna() & after["depth_m"].notna()
    ratio = after["depth_m"][ok] / before["depth_m"][ok]
    # the scene grows by the unit's 5 %; the row read at the set height moves with it, so a leaning
    # stalk's depth there may grow a little more
    assert ok.sum() >= 5 and ratio.min() > 1.049 and ratio.median() == pytest.approx(1.05, abs=0.005)
    assert "0 frame(s) processed, 2 already done" in invoke(*args, "--set", "disparity.depth_png_unit_mm=1.05").output

def test_stale_reports_do_not_survive_a_rerun(folder):
    inp, coco, out = folder
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0
    assert (out / "plots.csv").exists()
    (inp / "frames.csv").unlink()
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0
    assert not (out / "plots.csv").exists() and not (out / "row_stalks.csv").exists()


@pytest.mark.parametrize("edit, expected", [
    (lambda a: a.update(score=None), None),
    (lambda a: a.update(bbox=["a", 1, 2, 3]), "bbox is not a number"),
    (lambda a: a.update(bbox=[1, 2, 0, 3]), "width and height must be > 0"),
    (lambda a: a.update(segmentation={"size": [5], "counts": []}), "RLE 'size'"),
    (lambda a: a.update(segmentation={"size": [5, 5], "counts": [3, 4]}), "do not describe a 5×5 mask"),
    (lambda a: a.update(segmentation=[[1, 2, 3]]), "even number"),
])
def test_malformed_detections(folder, edit, expected):
    inp, coco, out = folder
    data = json.loads(coco.read_text())
    edit(data["annotations"][0])
    coco.write_text(json.dumps(data))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    if expected is None:
        assert r.exit_code == 0, r.output   # a null score means "no score": 1
    else:
        assert r.exit_code == 2 and expected in r.output and "annotation 100" in r.output


def test_rle_of_another_size_fails_that_frame_only(folder):
    inp, coco, out = folder
    data = json.loads(coco.read_text())
    data["annotations"][0]["segmentation"] = {"size": [10, 10], "counts": [40, 20, 40]}   # a mask, of another image
    coco.write_text(json.dumps(data))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert fail.loc[0, "frame"] == "f0" and "RLE mask is 10×10 but the image is 640×600" in fail.loc[0, "problem"]


def test_sixteen_bit_and_grey_images_are_read_by_their_bit_depth(folder):
    inp, coco, out = folder
    left = cv2.imread(str(inp / "left" / "f0.png"))
    cv2.imwrite(str(inp / "left" / "f0.png"), left.astype(np.uint16) << 4)     # 12-bit data in a 16-bit PNG
    cv2.imwrite(str(inp / "right" / "f0.png"), cv2.cvtColor(left, cv2.COLOR_BGR2GRAY))
    from phenocli.imagefiles import read_image
    img = read_image(inp / "left" / "f0.png")
    assert img.dtype == np.uint8 and np.array_equal(img, left)
    assert read_image(inp / "right" / "f0.png").shape == left.shape
    # a pair of one 16-bit and one 8-bit view: each by its own depth (the 16-bit one was cut to its low byte)
    from phenocli.calibration import load_calibration
    from phenocli.inputs import discover
    from phenocli.runner import load_pair
    frame = next(f for f in discover(inp).frames if f.name == "f0")
    gl, _ = load_pair(frame, load_calibration(inp / "calibration"))
    assert np.array_equal(gl, left)
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0


@pytest.mark.parametrize("args, expected", [
    (["--set", "width.height_cm.x=1"], "is not a group"),
    (["--set", "width.height_cm=[1"], "not valid YAML"),
])
def test_bad_overrides_are_one_line_errors(folder, args, expected):
    inp, coco, out = folder
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", *args)
    assert r.exit_code == 2 and expected in r.output and "Traceback" not in r.output


def test_out_that_is_a_file_and_run_on_a_folder(folder, tmp_path):
    inp, coco, out = folder
    f = tmp_path / "afile"
    f.write_text("x")
    r = invoke("width", inp, "-d", coco, "-o", f, "-q")
    assert r.exit_code == 2 and "is not a folder" in r.output
    r = invoke("run", tmp_path, inp, "-o", out)
    assert r.exit_code == 2 and "is a folder, not a pipeline file" in r.output


def test_skipped_input_makes_the_exit_code_say_so(folder):
    inp, coco, out = folder
    cv2.imwrite(str(inp / "left" / "extra.png"), np.zeros((600, 640, 3), np.uint8))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    assert "extra" in set(pd.read_csv(out / "failures.csv")["frame"])


def test_baseline_in_millimetres_is_refused(folder):
    inp, coco, out = folder
    calib = inp / "calibration" / "calib.yaml"
    calib.write_text(calib.read_text().replace("baseline_m: 0.1", "baseline_m: 100"))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 2 and "looks like millimetres" in r.output


def test_an_unexpected_error_is_one_line_with_its_own_exit_code(monkeypatch, capsys):
    import phenocli.cli as cli

    def boom():
        raise RuntimeError("disk on fire")
    monkeypatch.setattr(cli, "app", boom)
    monkeypatch.delenv("PHENOCLI_DEBUG", raising=False)
    with pytest.raises(SystemExit) as e:
        cli.main_entry()
    assert e.value.code == 3
    err = capsys.readouterr().err.strip()
    assert err == "phenocli: unexpected error: RuntimeError: disk on fire (set PHENOCLI_DEBUG=1 for details)"


def test_every_frame_failing_still_writes_the_reports(folder):
    inp, coco, out = folder
    for p in (inp / "left").glob("*.png"):
        p.write_bytes(b"not a png")
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert len(pd.read_csv(out / "failures.csv")) == 3
    assert pd.read_csv(out / "stalks.csv").empty and (out / "run.json").exists()


def test_a_jpeg_cut_short_is_a_failed_frame_not_an_empty_one(folder):
    inp, coco, out = folder
    for side in ("left", "right"):
        for name in ("f0", "f1", "f2"):
            img = cv2.imread(str(inp / side / f"{name}.png"))
            (inp / side / f"{name}.png").unlink()
            cv2.imwrite(str(inp / side / f"{name}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    whole = (inp / "left" / "f1.jpg").read_bytes()
    (inp / "left" / "f1.jpg").write_bytes(whole[: len(whole) * 2 // 3])    # a card pulled mid-write
    from phenocli.imagefiles import jpeg_is_complete
    assert jpeg_is_complete(whole) and jpeg_is_complete(whole + b"\0" * 16)  # padding after the end is fine
    assert not jpeg_is_complete(whole[: len(whole) * 2 // 3])
    coco.write_text(coco.read_text().replace(".png", ".jpg"))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert list(fail["frame"]) == ["f1"] and "truncated JPEG" in fail.loc[0, "problem"]
    assert sorted(pd.read_csv(out / "frames.csv")["frame"]) == ["f0", "f2"]      # not counted as 0 stalks


def test_out_may_not_be_the_input_folder_or_under_a_file(folder, tmp_path):
    inp, coco, out = folder
    before = {p.name: p.read_bytes() for p in inp.iterdir() if p.is_file()}
    r = invoke("width", inp, "-d", coco, "-o", inp, "-q")
    assert r.exit_code == 2 and "--out is the input folder" in r.output
    assert {p.name: p.read_bytes() for p in inp.iterdir() if p.is_file()} == before
    (tmp_path / "afile").write_text("x")
    r = invoke("width", inp, "-d", coco, "-o", tmp_path / "afile" / "sub", "-q")
    assert r.exit_code == 2 and "is a file, not a folder" in r.output and "Traceback" not in r.output


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc, where no folder can be made")
def test_an_out_that_cannot_be_made_is_found_before_any_work(folder, tmp_path):
    from phenocli.atomic import check_out_folder
    inp, coco, out = folder
    r = invoke("width", inp, "-d", coco, "-o", "/proc/phenocli-test/out", "-q")
    assert r.exit_code == 2 and "/proc/phenocli-test/out: cannot create or write --out" in r.output
    assert "unexpected error" not in r.output
    check_out_folder(tmp_path / "new" / "deeper")        # writable: fine, and the test leaves no folder
    assert not (tmp_path / "new").exists()
    check_out_folder(tmp_path / "x" / ".." / "y")         # made as resolved: no x/ either
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    # a dry run writes nothing, so it may look at a folder it could not write
    r = invoke("width", inp, "-d", coco, "-o", "/proc/phenocli-test/out", "-q", "--dry-run")
    assert r.exit_code == 0 and "process  f0" in r.output, r.output


def test_one_gain_for_both_views_of_a_sixteen_bit_pair(folder):
    inp, coco, out = folder
    from phenocli.runner import load_pair
    from phenocli.calibration import load_calibration
    from phenocli.inputs import discover
    left, right = cv2.imread(str(inp / "left" / "f0.png")), cv2.imread(str(inp / "right" / "f0.png"))
    l16, r16 = left.astype(np.uint16) << 2, right.astype(np.uint16) << 2     # 10-bit data
    r16[0, 0] = 4095                                                        # one hot pixel in the right view
    cv2.imwrite(str(inp / "left" / "f0.png"), l16)
    cv2.imwrite(str(inp / "right" / "f0.png"), r16)
    frame = next(f for f in discover(inp).frames if f.name == "f0")
    gl, gr = load_pair(frame, load_calibration(inp / "calibration"))
    # both views scaled as 12-bit: the left is not brightened against the right
    assert np.array_equal(gl, (l16 >> 4).astype(np.uint8))
    assert np.array_equal(gr[1:, 1:], (r16 >> 4).astype(np.uint8)[1:, 1:])


def test_one_odd_sized_first_frame_is_skipped_not_fatal(folder):
    inp, coco, out = folder
    for side in ("left", "right"):
        img = cv2.imread(str(inp / side / "f0.png"))
        cv2.imwrite(str(inp / side / "f0.png"), cv2.resize(img, (320, 300)))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert list(fail["frame"]) == ["f0"] and "is 320×300" in fail.loc[0, "problem"]
    assert len(pd.read_csv(out / "frames.csv")) == 2


def _disparity_run_then_a_widths_pipeline(tmp_path, frames: int):
    """A generated scene whose disparity a `phenocli disparity` run made into OUT, and a pipeline
    without the disparity stage that reads it: (scene, out, truth coco, pipeline file)."""
    from phenocli.synth import write_scene
    scene = tmp_path / "scene"
    write_scene(scene, frames=frames, seed=4, width=320, height=240, truth_disparity=False)
    out, coco = tmp_path / "out", scene / "truth" / "coco.json"
    assert invoke("disparity", scene, "-o", out, "-q", "--set", "disparity.num_disparities=64").exit_code == 0
    pipe = tmp_path / "widths.yaml"
    pipe.write_text("stages:\n  - width: {}\n  - count: {}\n")
    return scene, out, coco, pipe


def test_cached_disparity_is_reused_only_for_the_images_it_was_made_from(tmp_path):
    scene, out, coco, pipe = _disparity_run_then_a_widths_pipeline(tmp_path, 2)
    r = invoke("run", pipe, scene, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    prov = json.loads((out / "run.json").read_text())
    assert prov["disparity_reused"]["params"][0]["num_disparities"] == 64     # what the widths rest on
    left = scene / "left" / "frame_0001.png"
    left.write_bytes(left.read_bytes())                 # new data under the same name
    r = invoke("run", pipe, scene, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert list(fail["frame"]) == ["frame_0001"] and "stale" in fail.loc[0, "problem"]


def test_cached_disparity_of_another_phenocli_version_is_stale(tmp_path, monkeypatch):
    import phenocli
    scene, out, coco, pipe = _disparity_run_then_a_widths_pipeline(tmp_path, 1)
    monkeypatch.setattr(phenocli, "__version__", "99.0.0")
    r = invoke("run", pipe, scene, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    problem = pd.read_csv(out / "failures.csv").loc[0, "problem"]
    assert "made by phenocli 0.1.0, this is 99.0.0" in problem


def test_reports_of_stages_a_run_does_not_have_are_removed(folder):
    inp, coco, out = folder
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 0
    assert (out / "stalks.csv").exists()
    assert invoke("disparity", inp, "-o", out, "-q").exit_code == 0
    # run.json now describes the disparity run: no widths or counts of the earlier one pass for it
    assert not any((out / n).exists() for n in ("stalks.csv", "plots.csv", "frames.csv", "detections.json"))
    assert json.loads((out / "run.json").read_text())["config"]["name"] == "disparity"


def test_places_along_a_long_row_keep_their_hundredth_of_a_millimetre(tmp_path):
    from phenocli.reports import atomic_write_csv
    t = pd.DataFrame({"position_m": [1234.567891, 0.0442344, np.nan], "width_mm": [9.2325412, 1.0, 2.0]})
    atomic_write_csv(t, tmp_path / "t.csv")
    back = pd.read_csv(tmp_path / "t.csv")
    assert back["position_m"].iloc[0] == pytest.approx(1234.56789, abs=1e-6)     # 6 digits would give 1234.57
    assert back["position_m"].iloc[1] == pytest.approx(0.0442344, abs=1e-9) and np.isnan(back["position_m"].iloc[2])
    assert (tmp_path / "t.csv").read_text().splitlines()[1] == "1234.56789,9.23254"


def test_large_whole_numbers_keep_every_digit(tmp_path):
    from phenocli.reports import atomic_write_csv
    # metrics.csv holds counts and figures in one float column
    t = pd.DataFrame({"metric": ["det_n_gt", "det_f1", "big"], "value": [1234567.0, 0.94915261, 2.5e7 + 0.5]})
    atomic_write_csv(t, tmp_path / "m.csv")
    lines = (tmp_path / "m.csv").read_text().splitlines()
    assert lines[1:] == ["det_n_gt,1234567", "det_f1,0.949153", "big,2.5e+07"]


def test_a_calibration_without_size_takes_the_frames_common_size_not_the_first(folder):
    inp, coco, out = folder
    calib = inp / "calibration" / "calib.yaml"
    calib.write_text("\n".join(l for l in calib.read_text().splitlines() if not l.startswith("image_")) + "\n")
    for side in ("left", "right"):                     # a preview shot that sorts before the real frames
        cv2.imwrite(str(inp / side / "a_preview.png"), np.zeros((300, 320, 3), np.uint8))
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1
    fail = pd.read_csv(out / "failures.csv")
    assert list(fail["frame"]) == ["a_preview"] and "is 320×300" in fail.loc[0, "problem"]
    assert len(pd.read_csv(out / "stalks.csv")) == 3


@pytest.mark.parametrize("args, expected", [
    (("width", "--height-cm", "-5"), "phenocli: --height-cm -5.0: height_cm must be between 0 and 500"),
    (("width", "--method", "ray"), "phenocli: --method ray: method must be 'tangent' or 'paper', not 'ray'"),
    (("count", "--merge-tol-m", "0"), "phenocli: --merge-tol-m 0.0: merge_tol_m must be > 0"),
])
def test_a_bad_option_is_blamed_on_the_option(folder, args, expected):
    inp, coco, out = folder
    r = invoke(args[0], inp, "-d", coco, "-o", out, "-q", *args[1:])
    assert r.exit_code == 2 and r.output.strip() == expected and not out.exists()


def test_an_option_and_a_set_of_one_setting_must_agree_and_an_option_is_blamed_by_name(folder, tmp_path):
    inp, coco, out = folder
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--height-cm", "25", "--set", "width.height_cm=40")
    assert r.exit_code == 2 and not out.exists()
    assert r.output.strip() == ("phenocli: --height-cm 25.0 and --set width.height_cm=40 set the same thing to two "
                                "values: give one")
    # the same value twice is no conflict
    assert invoke("width", inp, "-d", coco, "-o", out, "-q", "--height-cm", "25", "--set",
                  "width.height_cm=25").exit_code == 0
    # an option for a stage that the pipeline file lacks names the option, not --set
    (tmp_path / "p.yaml").write_text("stages:\n  - disparity: {}\n")
    r = invoke("width", inp, "-d", coco, "-o", tmp_path / "o2", "-q", "--config", tmp_path / "p.yaml",
               "--height-cm", "25")
    assert r.exit_code == 2 and r.output.strip().startswith("phenocli: --height-cm 25.0: this pipeline has no stage 'width'")


def test_a_calibration_passed_over_in_its_folder_is_named(folder):
    inp, coco, out = folder
    cal = inp / "calibration"
    (cal / "stereo.yaml").write_text((cal / "calib.yaml").read_text())   # stereo.yaml wins over calib.yaml
    r = invoke("width", inp, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    run = json.loads((out / "run.json").read_text())
    assert run["calibration"]["files"] == [str(cal / "stereo.yaml")]
    assert any(w.endswith("using stereo.yaml; calib.yaml beside it not read (keep one calibration per folder, "
                          "or pass the file with --calib)") for w in run["result"]["warnings"])


def test_provenance_records_absolute_paths_for_a_run_given_relative_ones(folder, monkeypatch):
    inp, coco, out = folder
    monkeypatch.chdir(inp.parent)
    (inp.parent / "mine.yaml").write_text(shipped("width").read_text())
    r = invoke("width", "in", "-d", os.path.relpath(coco, inp.parent), "-o", "out", "-q", "--config", "mine.yaml")
    assert r.exit_code == 0, r.output
    run = json.loads((out / "run.json").read_text())
    assert run["inputs"]["detections"] == str(coco.resolve())
    assert run["calibration"]["files"] == [str((inp / "calibration" / "calib.yaml").resolve())]
    assert run["config"]["source"] == str((inp.parent / "mine.yaml").resolve())


def test_depth_pngs_in_another_unit_are_refused_naming_the_unit_that_fits(tmp_path):
    from constructed import CAM, depth_unit_pair
    from phenocli.disparity_io import depth_to_disparity
    inp = tmp_path / "in"
    coco = write_input_folder(inp, frames=("f0",), x_offsets=(0.0,))
    shutil.rmtree(inp / "disparity")
    left, right, raw = depth_unit_pair(unit_mm=0.1)     # as a RealSense D405 stores depth
    cv2.imwrite(str(inp / "left" / "f0.png"), left)
    cv2.imwrite(str(inp / "right" / "f0.png"), right)
    (inp / "depth").mkdir()
    cv2.imwrite(str(inp / "depth" / "f0.png"), raw)
    r = invoke("width", inp, "-d", coco, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 2 and not (tmp_path / "out").exists()
    assert r.output.strip() == (f"phenocli: {inp / 'depth' / 'f0.png'}: its depths fit the stereo pair at 0.1 mm a "
                                "stored unit, not at the 1 mm set: --set disparity.depth_png_unit_mm=0.1 (a "
                                "RealSense D405 stores 0.1 mm units)")
    # a pipeline that reads no disparity is not stopped; nor is one whose frame brings a disparity file
    assert invoke("detect", inp, "-o", tmp_path / "det", "--dry-run").exit_code == 0
    (inp / "disparity").mkdir()
    np.save(inp / "disparity" / "f0.npy", depth_to_disparity(raw, CAM.fx, CAM.baseline_m, 0.1))
    assert invoke("width", inp, "-d", coco, "-o", tmp_path / "o1", "--dry-run").exit_code == 0
    shutil.rmtree(inp / "disparity")
    # a pipeline without the disparity stage is told how to give the unit
    (tmp_path / "nodisp.yaml").write_text("stages:\n  - width: {}\n")
    r = invoke("run", tmp_path / "nodisp.yaml", inp, "-d", coco, "-o", tmp_path / "o2", "--dry-run")
    assert r.exit_code == 2 and "add '- disparity: {depth_png_unit_mm: 0.1}' as the pipeline's first stage" in r.output
    r = invoke("width", inp, "-d", coco, "-o", tmp_path / "out", "-q", "--set", "disparity.depth_png_unit_mm=0.1")
    assert r.exit_code == 0, r.output
    row = pd.read_csv(tmp_path / "out" / "stalks.csv").iloc[0]
    assert row["depth_m"] == pytest.approx(0.99, abs=0.01) and row["width_mm"] == pytest.approx(20.0, abs=1.5)


def test_a_run_that_finds_no_ground_says_so(folder):
    inp, coco, out = folder
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--set", "width.ground.min_inliers=100000000")
    assert r.exit_code == 0, r.output
    assert (pd.read_csv(out / "stalks.csv")["status"] == "no_ground").all()
    warnings = json.loads((out / "run.json").read_text())["result"]["warnings"]
    assert any(w.startswith("no ground plane in 3 of 3 frame(s) with stalks") and "max_tilt_deg" in w for w in warnings)
    r = invoke("width", inp, "-d", coco, "-o", tmp := out.parent / "out2", "-q")
    assert not json.loads((tmp / "run.json").read_text())["result"]["warnings"]


# ------------------------------------------------------------------------------ a drive of row folders

def test_a_folder_of_row_folders_runs_each_into_its_own_out_and_records_the_bad_one(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")                        # the same frames: one boxes file fits both
    (drive / "row_c" / "left").mkdir(parents=True)             # a row whose images never arrived
    (drive / "notes").mkdir()
    (drive / "notes" / "field.txt").write_text("rain on the 12th")
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1, r.output
    assert "2 of 3 folder(s) processed" in r.output
    assert sorted(p.name for p in out.iterdir()) == [".phenocli", "batch.json", "failures.csv", "row_a", "row_b", "traits.csv"]
    for row in ("row_a", "row_b"):
        stalks = pd.read_csv(out / row / "stalks.csv")
        assert len(stalks) == 3 and stalks["width_mm"].to_numpy() == pytest.approx(20.0, abs=1.0)
        assert json.loads((out / row / "run.json").read_text())["inputs"]["folder"].endswith(row)
    fail = pd.read_csv(out / "failures.csv")
    assert list(fail.columns) == ["source", "stage", "problem", "first_seen_utc"] and len(fail) == 1
    assert fail.loc[0, "source"].endswith("row_c") and "no stereo pairs found" in fail.loc[0, "problem"]
    # the night after: nothing new is redone, and a row that now has its frames is run
    shutil.rmtree(drive / "row_c")
    write_input_folder(drive / "row_c")
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    assert r.output.count("0 frame(s) processed, 3 already done") == 2
    assert "3 frame(s) processed, 0 already done" in r.output and not (out / "failures.csv").exists()


def test_a_drive_whose_out_lies_inside_it_and_a_dry_run(tmp_path):
    drive = tmp_path / "drive"
    coco = write_input_folder(drive / "row_a")
    out = drive / "phenocli_out"
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 0
    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--dry-run")
    assert r.exit_code == 0, r.output
    assert f"folder {drive / 'row_a'} -> {out / 'row_a'}" in r.output and "phenocli_out ->" not in r.output
    # an OUT whose failures.csv is not a batch's is refused before anything runs
    other = tmp_path / "other"
    other.mkdir()
    (other / "failures.csv").write_text("frame,file,stage,problem\n")
    r = invoke("width", drive, "-d", coco, "-o", other, "-q")
    assert r.exit_code == 2 and "is not the failures.csv of a batch" in r.output


def test_boxes_off_their_stalks_never_give_a_negative_width_or_depth(tmp_path):
    # Another folder's boxes, 5 cm off this folder's stalks: on the ground behind, whose disparity
    # line fitted on the box's lower rows ran below zero at the set height (width_mm -2421, "ok").
    coco = write_input_folder(tmp_path / "a")
    write_input_folder(tmp_path / "b", x_offsets=(0.02, -0.02, 0.0))
    assert invoke("width", tmp_path / "b", "-d", coco, "-o", tmp_path / "out", "-q").exit_code == 0
    stalks = pd.read_csv(tmp_path / "out" / "stalks.csv")
    assert len(stalks) == 3
    assert not (stalks["width_mm"] <= 0).any() and not (stalks["depth_m"] <= 0).any()
    assert (stalks.loc[stalks["width_mm"].isna(), "status"] != "ok").all()


def test_a_drive_batch_reports_lost_frames_and_broken_rows_in_its_own_failures_csv(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    (drive / "row_b" / "left" / "f1.png").write_bytes(b"\x89PNG truncated")
    (drive / "row_c" / "right").mkdir(parents=True)             # the left camera died
    shutil.copy(drive / "row_a" / "right" / "f0.png", drive / "row_c" / "right" / "f0.png")
    (drive / "notes").mkdir()
    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--dry-run")
    # the left-less row would be skipped (the truncated image is found only by reading it)
    assert r.exit_code == 1 and "passed over (no frames): notes" in r.output, r.output
    assert f"{drive / 'row_c'}" in r.output and "(would be skipped)" in r.output
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1 and "2 of 3 folder(s) processed" in r.output, r.output
    fail = pd.read_csv(out / "failures.csv").set_index("source")
    assert "1 frame(s) or file(s) failed" in fail.loc[str(drive / "row_b"), "problem"]
    assert str(out / "row_b" / "failures.csv") in fail.loc[str(drive / "row_b"), "problem"]
    assert "no stereo pairs found" in fail.loc[str(drive / "row_c"), "problem"]
    assert str(drive / "row_a") not in fail.index


def test_a_dry_run_exits_as_the_run_would_where_it_can_tell(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    (drive / "row_c" / "right").mkdir(parents=True)              # the left camera died
    write_input_folder(tmp_path / "src")
    shutil.copy(tmp_path / "src" / "right" / "f0.png", drive / "row_c" / "right" / "f0.png")
    dry = invoke("width", drive, "-o", out, "-q", "--dry-run")
    real = invoke("width", drive, "-o", out, "-q")
    assert dry.exit_code == real.exit_code == 2, (dry.output, real.output)
    coco = write_input_folder(drive / "row_a")
    dry = invoke("width", drive, "-d", coco, "-o", tmp_path / "out2", "-q", "--dry-run")
    real = invoke("width", drive, "-d", coco, "-o", tmp_path / "out2", "-q")
    assert dry.exit_code == real.exit_code == 1, (dry.output, real.output)
    shutil.rmtree(drive / "row_c")
    assert invoke("width", drive, "-d", coco, "-o", tmp_path / "out2", "-q", "--dry-run").exit_code == 0


def test_a_drive_batch_refuses_an_out_that_is_the_drive_or_a_row(tmp_path):
    drive = tmp_path / "drive"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    for out, says in ((drive, "--out is the input folder"), (drive / "row_b", "--out holds frames")):
        r = invoke("width", drive, "-d", coco, "-o", out, "-q")
        assert r.exit_code == 2 and says in r.output and r.output.count("\n") == 1, r.output
    assert not (drive / "failures.csv").exists() and not (drive / "row_a" / "row_a").exists()


def test_detect_on_a_drive_with_loose_images_asks_which_is_meant(tmp_path):
    drive = tmp_path / "drive"
    write_input_folder(drive / "row_a")
    shutil.copy(drive / "row_a" / "left" / "f0.png", drive / "thumbnail.png")
    r = invoke("detect", drive, "-o", tmp_path / "out", "-q")
    assert r.exit_code == 2 and "holds 1 image(s) and 1 folder(s) of stereo frames (row_a)" in r.output, r.output


def test_evaluate_on_a_batch_out_names_its_runs(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 0
    r = invoke("evaluate", out, "--truth", coco)
    assert r.exit_code == 2 and "it holds the runs of a batch: row_a; evaluate one" in r.output, r.output


def test_a_run_into_the_out_of_another_input_folder_says_so(tmp_path):
    coco = write_input_folder(tmp_path / "row_01")
    write_input_folder(tmp_path / "row_07")
    out = tmp_path / "out"
    assert "another input folder" not in invoke("width", tmp_path / "row_01", "-d", coco, "-o", out, "-q").output
    assert "another input folder" not in invoke("width", tmp_path / "row_01", "-d", coco, "-o", out, "-q").output
    r = invoke("width", tmp_path / "row_07", "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0 and f"holds the run of another input folder, {tmp_path / 'row_01'}" in r.output
    assert json.loads((out / "run.json").read_text())["inputs"]["folder"] == str(tmp_path / "row_07")


def test_detect_on_a_folder_of_photos_with_a_folder_of_rejects_runs_the_photos(tmp_path):
    photos = tmp_path / "photos"
    write_input_folder(tmp_path / "src")
    (photos / "rejected").mkdir(parents=True)
    for k in range(2):
        shutil.copy(tmp_path / "src" / "left" / f"f{k}.png", photos / f"p{k}.png")
    shutil.copy(tmp_path / "src" / "left" / "f2.png", photos / "rejected" / "p9.png")
    r = invoke("detect", photos, "-o", tmp_path / "out", "-q", "--dry-run")
    assert r.exit_code == 0 and "2 frame(s)" in r.output and "folder " not in r.output, r.output


def test_a_single_run_refuses_a_batch_out_even_after_a_clean_batch(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 0
    assert not (out / "failures.csv").exists()
    r = invoke("width", drive / "row_a", "-d", coco, "-o", out, "-q")
    assert r.exit_code == 2 and "holds a batch's runs" in r.output, r.output
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 0    # the batch still reruns


def test_a_drive_shares_its_calibration_and_passes_over_its_own_folders(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    shutil.move(drive / "row_a" / "calibration", drive / "calibration")     # one calibration for the rig
    shutil.rmtree(drive / "row_b" / "calibration")
    for side in ("left", "right"):                                           # its checkerboard captures
        (drive / "calibration" / side).mkdir()
        shutil.copy(drive / "row_b" / side / "f0.png", drive / "calibration" / side / "board0.png")
    (drive / "failures.csv").mkdir()                                          # a name of the batch's own
    os.symlink(drive / "row_b", drive / "row_b_link")                         # the same row twice
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 0, r.output
    assert "2 of 2 folder(s) processed" in r.output
    assert sorted(p.name for p in out.iterdir()) == [".phenocli", "batch.json", "row_a", "row_b", "traits.csv"]
    for row in ("row_a", "row_b"):
        stalks = pd.read_csv(out / row / "stalks.csv")
        assert stalks["width_mm"].to_numpy() == pytest.approx(20.0, abs=1.0)
        assert json.loads((out / row / "run.json").read_text())["calibration"]["files"] == \
            [str(drive / "calibration" / "calib.yaml")]


def test_an_unreadable_subfolder_is_no_row(tmp_path, monkeypatch):
    import phenocli.inputs as inputs
    drive = tmp_path / "drive"
    write_input_folder(drive / "row_a")
    (drive / "lost+found").mkdir()
    real = os.scandir

    def scandir(path):
        if Path(path).name == "lost+found":
            raise PermissionError(13, "Permission denied", str(path))
        return real(path)
    monkeypatch.setattr(inputs.os, "scandir", scandir)
    assert inputs.row_folders(drive) == [drive / "row_a"]


def test_frame_folders_beside_bags_with_loose_images_do_not_stop_the_bags(tmp_path):
    from phenocli.bags.writer import write_stereo_bag
    from test_bags import cameras, frames
    drive = tmp_path / "drive"
    write_input_folder(drive / "row_7")
    write_stereo_bag(drive / "a.bag", frames(1), cameras=cameras())
    shutil.copy(drive / "row_7" / "left" / "f0.png", drive / "cover.png")
    r = invoke("detect", drive, "-o", tmp_path / "out", "-q", "--dry-run")
    assert r.exit_code == 0 and f"bag {drive / 'a.bag'}" in r.output, r.output


def test_a_row_without_its_calibration_is_told_where_one_would_serve(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    shutil.rmtree(drive / "row_b" / "calibration")
    r = invoke("width", drive, "-d", coco, "-o", out, "-q")
    assert r.exit_code == 1, r.output
    problem = pd.read_csv(out / "failures.csv").set_index("source").loc[str(drive / "row_b"), "problem"]
    assert "no such folder: give the calibration with --calib" in problem
    assert "a calibration/ beside the rows serves every row without one" in problem
    shutil.move(drive / "row_a" / "calibration", drive / "calibration")     # the drive's, for both
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 0
