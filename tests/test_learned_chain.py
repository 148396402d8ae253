"""The learned chain with the shipped weights: boxes and masks from the networks, no detections file.

Loose bounds on two frames of the shipped example (never seen in training); benchmarks/sorghum_learned.py
measures the real figures on more frames.
"""

import json
import shutil
from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

from phenocli.cli import app
from phenocli.evaluate import evaluate_run
from phenocli.models.weights import read_weights

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sorghum_row"
WEIGHTS = Path(__file__).resolve().parents[1] / "weights"


def test_width_and_count_run_on_raw_frames_with_the_shipped_weights(tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(EXAMPLE, scene)
    for side in ("left", "right"):  # two frames keep it quick
        for p in sorted((scene / side).iterdir())[2:]:
            p.unlink()
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["width", str(scene), "--out", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert (out / "detections.json").exists()
    metrics = evaluate_run(out, scene / "truth" / "coco.json", None, out / "evaluation")
    got = dict(zip(metrics["metric"], metrics["value"]))
    # measured with the shipped weights: F1 0.94, mask IoU 0.87, width MAE 0.82 mm over 9 stalks
    assert got["det_f1"] >= 0.8
    assert got["mask_iou"] >= 0.7
    assert got["width_n_measured"] >= 5 and got["width_mae"] <= 1.6
    stalks = pd.read_csv(out / "stalks.csv")
    tuned = read_weights(WEIGHTS / "detector.pt")["config"]["box_score_thresh"]
    assert (stalks["score"] >= tuned).all()          # the shipped detector's own tuned score threshold
    anns = json.loads((out / "detections.json").read_text())["annotations"]
    assert {a["lean"] for a in anns} <= {-1, 0, 1} and len({a["lean"] for a in anns}) >= 2
    r = CliRunner().invoke(app, ["count", str(scene), "--out", str(tmp_path / "count"), "-q"])
    assert r.exit_code == 0, r.output
    assert pd.read_csv(tmp_path / "count" / "frames.csv")["n_stalks"].min() > 0


def test_missing_or_wrong_weights_are_one_line_errors(tmp_path):
    seg = Path(__file__).resolve().parents[1] / "weights" / "segmenter.pt"
    r = CliRunner().invoke(app, ["width", str(EXAMPLE), "--out", str(tmp_path / "o"), "--detector", str(tmp_path / "no.pt")])
    assert r.exit_code == 2 and "no.pt" in r.output and "does not exist" in r.output
    r = CliRunner().invoke(app, ["width", str(EXAMPLE), "--out", str(tmp_path / "o"), "--detector", str(seg)])
    assert r.exit_code == 2 and "segmenter.pt" in r.output


def test_detect_runs_on_left_images_alone_without_a_calibration(tmp_path):
    """`phenocli detect` on a plain folder of photos: the boxes the example's (already rectified)
    stereo frames get, found on their left images alone with no calibration."""
    pair = tmp_path / "pair"
    (pair / "left").mkdir(parents=True)
    (pair / "right").mkdir()
    shutil.copy(EXAMPLE / "left" / "frame_0003.jpg", pair / "left")
    shutil.copy(EXAMPLE / "right" / "frame_0003.jpg", pair / "right")
    shutil.copytree(EXAMPLE / "calibration", pair / "calibration")
    # a detect run reads no right image: a truncated one does not fail the frame
    right = pair / "right" / "frame_0003.jpg"
    right.write_bytes(right.read_bytes()[:5000])
    photos = tmp_path / "photos"
    photos.mkdir()
    shutil.copy(EXAMPLE / "left" / "frame_0003.jpg", photos)
    # a portrait photo of another size, and a frames.csv of the folder's own kind, which detect does not read
    import cv2
    cv2.imwrite(str(photos / "portrait.png"), cv2.rotate(cv2.imread(str(EXAMPLE / "left" / "frame_0005.jpg")),
                                                          cv2.ROTATE_90_CLOCKWISE))
    (photos / "frames.csv").write_text("filename,time\nframe_0003.jpg,12:00\n")
    for folder, out in ((pair, tmp_path / "d_pair"), (photos, tmp_path / "d_photos")):
        r = CliRunner().invoke(app, ["detect", str(folder), "--out", str(out), "-q"])
        assert r.exit_code == 0, r.output
    a = json.loads((tmp_path / "d_pair" / "detections.json").read_text())["annotations"]
    coco = json.loads((tmp_path / "d_photos" / "detections.json").read_text())
    sizes = {im["file_name"]: (im["width"], im["height"]) for im in coco["images"]}
    assert sizes == {"frame_0003.jpg": (1280, 960), "portrait.png": (960, 1280)}   # each photo its own size
    first = next(im["id"] for im in coco["images"] if im["file_name"] == "frame_0003.jpg")
    b = [x for x in coco["annotations"] if x["image_id"] == first]
    assert len(a) >= 5 and [x["bbox"] for x in a] == [x["bbox"] for x in b]
    # the file says what its boxes were found on, for a later run to compare with its own
    from phenocli.detections import boxes_found_on, read_detections
    _, info = read_detections(tmp_path / "d_photos" / "detections.json", {"frame_0003", "portrait"})
    assert boxes_found_on(info) == "as-is"
    run = json.loads((tmp_path / "d_photos" / "run.json").read_text())
    assert run["calibration"]["form"] == "none" and any("unrectified" in w for w in run["result"]["warnings"])
    # a run that reads depth still needs the pair and its calibration
    r = CliRunner().invoke(app, ["width", str(photos), "--out", str(tmp_path / "w")])
    assert r.exit_code == 2 and "no stereo pairs found" in r.output
