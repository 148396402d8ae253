"""`phenocli stems`: outputs, metrics against truth, how the methods combine, reruns and bad input.

Constructed images with known stems; the Mask R-CNN here is an untrained one saved to a temporary
weights file (the plumbing is under test, not its accuracy: benchmarks/stems_synth.py measures that).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from phenocli.cli import app
from phenocli.metrics import pixel_counts
from phenocli.stems.methods import stem_regions

H, W = 240, 320


def scene(i: int) -> tuple[np.ndarray, np.ndarray]:
    """A dark image with one green stem bar (the truth) and a round green leaf."""
    img = np.full((H, W, 3), 10, np.uint8)
    truth = np.zeros((H, W), bool)
    x = 100 + 20 * i
    truth[10:230, x:x + 12] = True
    img[truth] = (40, 170, 60)
    cv2.circle(img, (250, 120), 30, (40, 160, 60), -1)
    return img, truth


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "truth").mkdir()
    for i in range(3):
        img, truth = scene(i)
        cv2.imwrite(str(tmp_path / "images" / f"img{i}.png"), img)
        cv2.imwrite(str(tmp_path / "truth" / f"img{i}.png"), truth.astype(np.uint8) * 255)
    return tmp_path


@pytest.fixture
def tiny_weights(tmp_path):
    from phenocli.models.maskrcnn import build_stem_maskrcnn
    from phenocli.models.weights import save_weights
    torch.manual_seed(0)
    model = build_stem_maskrcnn({"box_score_thresh": 0.0}, pretrained_backbone=False)
    path = tmp_path / "tiny.pt"
    save_weights(path, model, "stem_maskrcnn", {"box_score_thresh": 0.0}, {"note": "untrained, for tests"})
    return path


def read_mask(p: Path) -> np.ndarray:
    return cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 127


def test_dem_run_writes_masks_regions_and_metrics_that_match_the_truth(folder, tmp_path):
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["stems", str(folder / "images"), "--out", str(out), "--method", "dem",
                                 "--truth", str(folder / "truth"), "--overlays", "-q"])
    assert r.exit_code == 0, r.output
    metrics = pd.read_csv(out / "metrics.csv")
    tot = [0, 0, 0]
    for i in range(3):
        pred = read_mask(out / "masks" / f"img{i}.png")
        _, truth = scene(i)
        tp, fp, fn = pixel_counts(pred, truth)
        row = metrics[(metrics["frame"] == f"img{i}") & (metrics["method"] == "dem")].iloc[0]
        assert (row["tp"], row["fp"], row["fn"]) == (tp, fp, fn)
        tot = [tot[0] + tp, tot[1] + fp, tot[2] + fn]
        assert tp / truth.sum() > 0.8                       # the bar is found ...
        assert not pred[90:150, 220:280].any()              # ... and the round leaf is not
    all_row = metrics[metrics["frame"] == "ALL"].iloc[0]
    assert (all_row["tp"], all_row["fp"], all_row["fn"]) == tuple(tot)
    assert all_row["f1"] == pytest.approx(2 * tot[0] / (2 * tot[0] + tot[1] + tot[2]))
    stems = pd.read_csv(out / "stems.csv")
    assert set(stems["frame"]) == {"img0", "img1", "img2"} and (stems["kind"] == "main").all()
    over = cv2.imread(str(out / "overlays" / "img0.png"))
    assert (over[read_mask(out / "masks" / "img0.png")] == (0, 0, 255)).all()
    # provenance: the truth scored against, as the images, by path and listing
    import json

    from phenocli.reports import sha256_listing
    run = json.loads((out / "run.json").read_text())
    assert run["truth"] == str((folder / "truth").resolve())
    assert run["truth_listing_sha256"] == sha256_listing(sorted((folder / "truth").glob("*.png")), folder / "truth")
    assert run["images_listing_sha256"] == sha256_listing(sorted((folder / "images").glob("*.png")), folder / "images")


def test_hybrid_is_cascade_or_maskrcnn_and_cascade_stays_inside_dem(folder, tmp_path, tiny_weights):
    out = tmp_path / "out"
    args = ["stems", str(folder / "images"), "--out", str(out), "--method", "hybrid,dem,maskrcnn,cascade",
            "--maskrcnn", str(tiny_weights), "--cascade", str(tiny_weights), "--min-score", "0.0", "-q"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    for i in range(3):
        m = {k: read_mask(out / "masks" / k / f"img{i}.png") for k in ("hybrid", "dem", "maskrcnn", "cascade")}
        assert np.array_equal(m["hybrid"], m["cascade"] | m["maskrcnn"])
        assert not (m["cascade"] & ~m["dem"]).any()
        assert np.array_equal(read_mask(out / "masks" / f"img{i}.png"), m["hybrid"])   # the first method's
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0 and "3 reused" in r.output


def test_bad_inputs_are_one_line(folder, tmp_path):
    runner = CliRunner()
    cases = [
        (["stems", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], "input folder does not exist"),
        (["stems", str(folder / "images"), "--out", str(tmp_path / "o"), "--every", "2"], "are for bags"),
        (["stems", str(folder / "images"), "--out", str(tmp_path / "o"), "--method", "magic"], "--method must be"),
        (["stems", str(folder / "images"), "--out", str(tmp_path / "o"), "--method", "maskrcnn",
          "--maskrcnn", str(tmp_path / "none.pt")], "weights file does not exist"),
    ]
    for args, text in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and text in r.output and r.output.count("\n") == 1, r.output
    (folder / "images" / "broken.png").write_bytes(b"not a png")
    r = runner.invoke(app, ["stems", str(folder / "images"), "--out", str(tmp_path / "o"), "--method", "dem", "-q"])
    assert r.exit_code == 1
    bad = pd.read_csv(tmp_path / "o" / "failures.csv")
    assert bad["frame"].tolist() == ["broken"] and len(list((tmp_path / "o" / "masks").glob("*.png"))) == 3


def test_stem_regions_tell_main_from_lateral():
    mask = np.zeros((300, 300), bool)
    mask[0:300, 140:160] = True                               # tall vertical: main
    cv2.line(m := mask.astype(np.uint8), (10, 150), (100, 60), 1, 8)   # thin diagonal, apart: lateral
    regions = stem_regions(m.astype(bool))
    kinds = sorted((r["kind"], r["ratio"] > 4) for r in regions)
    assert kinds == [("lateral", True), ("main", True)]
    main = next(r for r in regions if r["kind"] == "main")
    assert (main["x1"], main["y1"], main["x2"], main["y2"], main["area_px"]) == (140, 0, 160, 300, 6000)


def test_training_loop_writes_loadable_weights_and_cascade_targets_stay_inside_dem(tmp_path):
    """A two-step run (not a real training): the loop, the weights file and the cascade's data."""
    from phenocli.models.weights import load_weights, read_weights
    from phenocli.stems.nightsynth import write_night_scenes
    from phenocli.stems.train import cascade_samples, load_stem_set, train_stems
    write_night_scenes(tmp_path / "scenes", 3, seed=11)
    samples = load_stem_set(tmp_path / "scenes")
    assert len(samples) == 3 and all(len(s["masks"]) for s in samples)
    for s in samples:
        assert np.array_equal(s["truth"], cv2.imread(str(tmp_path / "scenes" / "masks" / f"{s['name']}.png"), 0) > 127)
    for c in cascade_samples(samples):
        assert not (c["masks"].any(axis=0) & ~c["dem"]).any()
        assert (c["image"][~cv2.dilate(c["dem"].astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)] == 0).all()
    torch.set_num_threads(1)
    best = train_stems(tmp_path / "scenes", tmp_path / "w.pt", epochs=1, val_fraction=0.34, progress=False,
                       log=lambda *a: None, command=["phenocli", "train", "stems"])
    model, _ = load_weights(tmp_path / "w.pt", "stem_maskrcnn")
    meta = read_weights(tmp_path / "w.pt")["meta"]
    assert meta["command"] == ["phenocli", "train", "stems"] and meta["best_epoch"] == 1
    assert 0.0 <= best["f1"] <= 1.0 and meta["sources"][0]["images"] == 3


def test_shipped_stem_weights_on_unseen_generated_scenes(tmp_path):
    """Loose bounds on 6 unseen scenes (benchmarks/stems_synth.py measures the real figures)."""
    from phenocli.stems.nightsynth import write_night_scenes
    write_night_scenes(tmp_path / "scenes", 6, seed=23)
    torch.set_num_threads(2)
    r = CliRunner().invoke(app, ["stems", str(tmp_path / "scenes" / "images"), "--out", str(tmp_path / "out"),
                                 "--method", "hybrid,maskrcnn,dem", "--truth", str(tmp_path / "scenes" / "masks"), "-q"])
    assert r.exit_code == 0, r.output
    m = pd.read_csv(tmp_path / "out" / "metrics.csv")
    f1 = dict(zip(m[m["frame"] == "ALL"]["method"], m[m["frame"] == "ALL"]["f1"]))
    assert f1["hybrid"] > 0.6 and f1["maskrcnn"] > 0.55 and f1["dem"] > 0.1
    assert f1["hybrid"] >= f1["maskrcnn"] - 0.02


IUHM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stereo" / "iuhm_plant" / "down"


@pytest.mark.skipif(not IUHM.is_dir(), reason="../shared/data/stereo/iuhm_plant is absent")
def test_stems_runs_on_real_plant_photos(tmp_path):
    """Real photographs (an indoor plant by day): every method runs and writes a mask per image."""
    names = sorted(p.stem for p in IUHM.glob("*.png"))
    r = CliRunner().invoke(app, ["stems", str(IUHM), "--out", str(tmp_path / "out"), "--method",
                                 "hybrid,dem,maskrcnn,cascade", "--overlays", "-q"])
    assert r.exit_code == 0, r.output
    for m in ("hybrid", "dem", "maskrcnn", "cascade"):
        assert sorted(p.stem for p in (tmp_path / "out" / "masks" / m).glob("*.png")) == names
    stems = pd.read_csv(tmp_path / "out" / "stems.csv")
    assert set(stems["method"]) <= {"hybrid", "dem", "maskrcnn", "cascade"} and (stems["area_px"] >= 30).all()


# regressions from the review of `phenocli stems`

def test_truth_masks_in_other_encodings_and_a_wrong_sized_one(folder, tmp_path):
    out = tmp_path / "out"
    (folder / "truth" / "img0.png").unlink()
    _, t0 = scene(0)
    cv2.imwrite(str(folder / "truth" / "img0.PNG"), t0.astype(np.uint8))          # 0/1 labels, upper-case extension
    _, t1 = scene(1)
    colour = np.zeros((H, W, 3), np.uint8)
    colour[t1] = (0, 0, 200)                                                        # red on black
    cv2.imwrite(str(folder / "truth" / "img1.png"), colour)
    cv2.imwrite(str(folder / "truth" / "img2.png"), np.zeros((10, 10), np.uint8))   # wrong size
    r = CliRunner().invoke(app, ["stems", str(folder / "images"), "--out", str(out), "--method", "dem",
                                 "--truth", str(folder / "truth"), "-q"])
    assert r.exit_code == 1
    m = pd.read_csv(out / "metrics.csv")
    for i, t in ((0, t0), (1, t1)):
        row = m[m["frame"] == f"img{i}"].iloc[0]
        assert row["tp"] + row["fn"] == t.sum()
    bad = pd.read_csv(out / "failures.csv")
    assert bad["frame"].tolist() == ["img2"] and "10×10" in bad["problem"][0]
    assert (out / "stems.csv").exists() and (out / "run.json").exists()


def test_an_aborted_run_does_not_pass_its_masks_off_as_another_methods(folder, tmp_path, tiny_weights):
    out = tmp_path / "out"
    base = ["stems", str(folder / "images"), "--out", str(out), "-q"]
    assert CliRunner().invoke(app, base + ["--method", "dem"]).exit_code == 0
    dem0 = read_mask(out / "masks" / "img0.png")
    # a maskrcnn run that dies after its first image (its truth folder has a bad mask for img1)
    bad_truth = tmp_path / "bt"
    bad_truth.mkdir()
    (bad_truth / "img1.png").write_bytes(b"junk")
    import phenocli.stems.stage as stage
    real = stage.recognise_stems
    calls = []

    def dying(image, methods, models, dem_params=None):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(image, methods, models, dem_params)
    stage.recognise_stems = dying
    try:
        with pytest.raises(KeyboardInterrupt):
            stage.run_stems(folder / "images", out, ["maskrcnn"], maskrcnn=tiny_weights, score_threshold=0.0)
    finally:
        stage.recognise_stems = real
    r = CliRunner().invoke(app, base + ["--method", "dem"])
    assert r.exit_code == 0 and "0 reused" in r.output
    assert np.array_equal(read_mask(out / "masks" / "img0.png"), dem0)


def test_stale_outputs_duplicate_names_dem_params_and_16_bit_images(folder, tmp_path):
    out = tmp_path / "out"
    runner = CliRunner()
    args = ["stems", str(folder / "images"), "--out", str(out), "-q"]
    assert runner.invoke(app, args + ["--method", "dem,hybrid", "--truth", str(folder / "truth"), "--overlays",
                                      "--maskrcnn", "weights/stems_maskrcnn.pt"]).exit_code == 0
    assert runner.invoke(app, args + ["--method", "dem"]).exit_code == 0
    assert not (out / "metrics.csv").exists() and not (out / "overlays").exists()
    assert not (out / "masks" / "hybrid").exists() and not (out / "masks" / "dem").exists()
    r = runner.invoke(app, args + ["--method", "dem", "--dem-param", "t_y=5"])
    assert r.exit_code == 0 and "0 reused" in r.output                      # a new parameter redoes the work
    assert not read_mask(out / "masks" / "img0.png").any()                  # no 12 px stem pairs within 5 px
    r = runner.invoke(app, args + ["--method", "dem", "--dem-param", "t_q=5"])
    assert r.exit_code == 2 and "KEY one of" in r.output
    img, truth = scene(0)
    cv2.imwrite(str(folder / "images" / "deep.png"), img.astype(np.uint16) * 16)   # 12-bit data in 16 bits
    r = runner.invoke(app, args + ["--method", "dem"])
    assert r.exit_code == 0
    assert (read_mask(out / "masks" / "deep.png") & truth).sum() / truth.sum() > 0.8
    cv2.imwrite(str(folder / "images" / "deep.jpg"), img)
    r = runner.invoke(app, args + ["--method", "dem"])         # one stray copy does not stop the night's run
    assert r.exit_code == 1, r.output
    fail = pd.read_csv(out / "failures.csv").set_index("frame")
    assert list(fail.index) == ["deep"] and "share the name 'deep'" in fail.loc["deep", "problem"]
    assert not (out / "masks" / "deep.png").exists() and (out / "masks" / "img0.png").exists()
    (folder / "images" / "deep.jpg").unlink()
    (folder / "images" / "gone.png").symlink_to(folder / "images" / "nowhere.png")
    r = runner.invoke(app, args + ["--method", "dem"])
    assert r.exit_code == 1 and "is a link to nothing" in pd.read_csv(out / "failures.csv").set_index("frame").loc[
        "gone", "problem"]


def test_training_rejects_zero_epochs(tmp_path):
    from phenocli.stems.train import main
    assert main(["stems", "--data", str(tmp_path), "--out", str(tmp_path / "w.pt"), "--epochs", "0"]) == 2


def test_out_whose_masks_would_be_the_truth_folder_is_refused(tmp_path):
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    img, truth = scene(0)
    cv2.imwrite(str(tmp_path / "images" / "img0.png"), img)
    cv2.imwrite(str(tmp_path / "masks" / "img0.png"), truth.astype(np.uint8) * 255)
    before = (tmp_path / "masks" / "img0.png").read_bytes()
    r = CliRunner().invoke(app, ["stems", str(tmp_path / "images"), "--out", str(tmp_path), "--method", "dem",
                                 "--truth", str(tmp_path / "masks"), "-q"])
    assert r.exit_code == 2 and "would overlap the truth folder" in r.output
    assert (tmp_path / "masks" / "img0.png").read_bytes() == before       # the truth is untouched
    r = CliRunner().invoke(app, ["stems", str(tmp_path / "images"), "--out", str(tmp_path / "o"), "--method", "dem",
                                 "--truth", str(tmp_path / "masks" / "img0.png"), "-q"])
    assert r.exit_code == 2 and "is a file, not a folder of truth masks" in r.output


def test_rgba_and_jpeg_truth_masks_read_as_drawn():
    from phenocli.stems.stage import truth_mask
    _, t = scene(0)
    g = t.astype(np.uint8) * 255
    assert np.array_equal(truth_mask(cv2.cvtColor(g, cv2.COLOR_GRAY2BGRA)), t)      # opaque alpha everywhere
    alpha_only = np.zeros((H, W, 4), np.uint8)
    alpha_only[..., 3] = g
    assert np.array_equal(truth_mask(alpha_only), t)                                # a mask drawn in alpha
    jpeg = cv2.imdecode(cv2.imencode(".jpg", g, [cv2.IMWRITE_JPEG_QUALITY, 90])[1], cv2.IMREAD_UNCHANGED)
    assert abs(int(truth_mask(jpeg).sum()) - int(t.sum())) <= 0.02 * t.sum()       # noise near 0 is not stem


def test_no_scored_image_is_no_score_and_float_dem_params_take_decimals(folder, tmp_path):
    (tmp_path / "none").mkdir()
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["stems", str(folder / "images"), "--out", str(out), "--method", "dem",
                                 "--truth", str(tmp_path / "none"), "--dem-param", "t_y=25.5", "-q"])
    assert r.exit_code == 1, r.output
    pooled = pd.read_csv(out / "metrics.csv").set_index("frame").loc["ALL"]
    assert np.isnan(pooled["precision"]) and np.isnan(pooled["f1"])                 # not a perfect 1.0


def test_stem_region_sizes_count_whole_pixels():
    m = np.zeros((300, 100), bool)
    m[50:250, 40:50] = True
    (r,) = stem_regions(m)
    assert (r["length_px"], r["width_px"], r["ratio"]) == (200.0, 10.0, 20.0)
    m = np.zeros((60, 60), bool)
    m[10:22, 20:23] = True                      # 3 × 12 px: ratio 4.0, under DEM's 4.5
    assert stem_regions(m, min_area_px=1)[0]["kind"] == "lateral"


def test_a_rerun_restores_a_deleted_mask_and_drops_those_of_images_gone(folder, tmp_path, tiny_weights):
    out = tmp_path / "out"
    args = ["stems", str(folder / "images"), "--out", str(out), "--method", "dem,hybrid",
            "--maskrcnn", str(tiny_weights), "--cascade", str(tiny_weights), "-q"]
    assert CliRunner().invoke(app, args).exit_code == 0
    (out / "masks" / "img0.png").unlink()
    (folder / "images" / "img2.png").unlink()
    assert CliRunner().invoke(app, args).exit_code == 0
    assert (out / "masks" / "img0.png").exists()
    assert not any(out.glob("masks/**/img2.png"))
    assert set(pd.read_csv(out / "stems.csv")["frame"]) <= {"img0", "img1"}


def test_an_empty_opaque_mask_is_no_stem_and_a_cut_jpeg_mask_is_refused(tmp_path):
    from phenocli.errors import PhenoError
    from phenocli.stems.stage import read_truth, truth_mask
    black = np.zeros((H, W, 4), np.uint8)
    black[..., 3] = 255                                     # an image with no stem, saved opaque
    assert truth_mask(black).sum() == 0
    _, t = scene(0)
    whole = cv2.imencode(".jpg", t.astype(np.uint8) * 255)[1].tobytes()
    (tmp_path / "m.jpg").write_bytes(whole[: len(whole) // 2])      # libjpeg greys the rest: "stem"
    with pytest.raises(PhenoError, match="m.jpg: truth mask: truncated JPEG"):
        read_truth(tmp_path / "m.jpg", (H, W))


def test_a_png_truth_mask_wins_over_a_jpeg_of_the_same_name(folder):
    from phenocli.stems.stage import truth_index
    cv2.imwrite(str(folder / "truth" / "img0.jpg"), np.zeros((H, W), np.uint8))
    assert truth_index(folder / "truth")["img0"].name == "img0.png"


def test_a_dem_param_given_at_its_default_is_the_same_run(folder, tmp_path):
    out = tmp_path / "out"
    args = ["stems", str(folder / "images"), "--out", str(out), "--method", "dem", "-q"]
    assert CliRunner().invoke(app, args).exit_code == 0
    before = {p.name: p.stat().st_mtime_ns for p in (out / "masks").glob("*.png")}
    assert CliRunner().invoke(app, args + ["--dem-param", "t_y=25", "--dem-param", "min_edge_px=20"]).exit_code == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "masks").glob("*.png")} == before      # nothing redone
    r = CliRunner().invoke(app, args + ["--dem-param", "t_y=inf"])
    assert r.exit_code == 2 and "t_y must be a finite number >= 0" in r.output


def test_an_image_named_all_is_refused_when_scoring(folder, tmp_path):
    img, truth = scene(1)
    cv2.imwrite(str(folder / "images" / "ALL.png"), img)
    cv2.imwrite(str(folder / "truth" / "ALL.png"), truth.astype(np.uint8) * 255)
    r = CliRunner().invoke(app, ["stems", str(folder / "images"), "--out", str(tmp_path / "out"), "--method", "dem",
                                 "--truth", str(folder / "truth"), "-q"])
    assert r.exit_code == 2 and "ALL.png" in r.output and "pooled" in r.output


def test_min_score_below_the_weights_own_floor_reaches_the_model(folder, tmp_path):
    from phenocli.models.maskrcnn import build_stem_maskrcnn
    from phenocli.models.weights import save_weights
    from phenocli.stems import stage
    torch.manual_seed(0)
    model = build_stem_maskrcnn({"box_score_thresh": 0.3}, pretrained_backbone=False)
    save_weights(tmp_path / "floor.pt", model, "stem_maskrcnn", {"box_score_thresh": 0.3}, {"note": "test"})
    seen = []
    real = stage._load

    def spy(*args, **kw):
        m = real(*args, **kw)
        seen.append(m[0])
        return m
    stage._load = spy
    try:
        stage.run_stems(folder / "images", tmp_path / "out", ["maskrcnn"], maskrcnn=tmp_path / "floor.pt",
                        score_threshold=0.05)
    finally:
        stage._load = real
    assert seen[0].roi_heads.score_thresh == pytest.approx(0.05)


def test_stems_synth_into_a_used_folder_keeps_only_its_own_scenes(tmp_path):
    from phenocli.stems.nightsynth import write_night_scenes
    write_night_scenes(tmp_path, 4, seed=0, width=96, height=72)
    names = write_night_scenes(tmp_path, 2, seed=1, width=96, height=72)
    (tmp_path / "images" / "mine.png").write_bytes(b"x")          # not the generator's: left alone
    assert sorted(p.stem for p in (tmp_path / "masks").glob("*.png")) == sorted(names)
    assert sorted(p.stem for p in (tmp_path / "images").glob("night_*.png")) == sorted(names)
    assert (tmp_path / "images" / "mine.png").exists()


def test_stem_training_refuses_a_mask_of_another_size(tmp_path):
    from phenocli.errors import PhenoError
    from phenocli.stems.train import load_stem_set
    img, truth = scene(0)
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "images" / "a.png"), img)
    cv2.imwrite(str(tmp_path / "masks" / "a.png"), cv2.resize(truth.astype(np.uint8) * 255, (2 * W, 2 * H)))
    with pytest.raises(PhenoError, match=f"a.png: truth mask is {2 * W}×{2 * H} but the image is {W}×{H}"):
        load_stem_set(tmp_path)


def test_files_stems_did_not_write_are_never_overwritten_or_removed(tmp_path):
    from phenocli.stems.nightsynth import write_night_scenes
    data = tmp_path / "night"
    write_night_scenes(data, 2, seed=11, width=160, height=120)
    truth = {p.name: p.read_bytes() for p in (data / "masks").iterdir()}
    runner = CliRunner()
    # into the dataset itself, whose masks/ is the truth: refused, the truth as it was
    r = runner.invoke(app, ["stems", str(data), "--out", str(data), "--method", "dem", "-q"])
    assert r.exit_code == 2 and r.output.count("\n") == 1
    assert r.output.startswith(f"phenocli: {data}: --out is the input folder")
    assert {p.name: p.read_bytes() for p in (data / "masks").iterdir()} == truth
    # a folder holding the user's own masks, or another tool's report
    mine = tmp_path / "mine"
    (mine / "masks" / "manual").mkdir(parents=True)
    (mine / "masks" / "manual" / "important.png").write_bytes(b"x")
    r = runner.invoke(app, ["stems", str(data), "--out", str(mine), "--method", "dem", "-q"])
    assert r.exit_code == 2 and (mine / "masks" / "manual" / "important.png").read_bytes() == b"x"
    other = tmp_path / "other"
    other.mkdir()
    (other / "run.json").write_text("{}")
    r = runner.invoke(app, ["stems", str(data), "--out", str(other), "--method", "dem", "-q"])
    assert r.exit_code == 2 and f"{other / 'run.json'}: not written by phenocli stems" in r.output
    assert (other / "run.json").read_text() == "{}"
    # its own folder, run again (and forced) as before
    out = tmp_path / "out"
    for extra in ([], [], ["--force"]):
        r = runner.invoke(app, ["stems", str(data), "--out", str(out), "--method", "dem", "-q", *extra])
        assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (out / "masks").iterdir()) == sorted(truth)


def test_stem_weights_given_for_the_other_method_and_settings_out_of_range_are_refused(folder, tmp_path):
    runner = CliRunner()
    from phenocli.stages.detect import WEIGHTS_DIR
    base = ["stems", str(folder / "images"), "--out", str(tmp_path / "o"), "-q"]
    net, cas = WEIGHTS_DIR / "stems_maskrcnn.pt", WEIGHTS_DIR / "stems_cascade.pt"
    cases = [
        (["--method", "cascade", "--cascade", str(net)],
         f"{net}: weights trained for the maskrcnn method (`phenocli train stems`), given as --cascade"),
        (["--method", "maskrcnn", "--maskrcnn", str(cas)],
         f"{cas}: weights trained for the cascade method (`phenocli train cascade`), given as --maskrcnn"),
        (["--method", "dem", "--min-score", "2"], "--min-score must be between 0 and 1, got 2"),
        (["--method", "dem", "--min-score", "-1"], "--min-score must be between 0 and 1, got -1"),
        (["--method", "dem", "--dem-param", "min_dual_fraction=5"], "--dem-param min_dual_fraction=5: a fraction, at most 1"),
        (["--method", "dem", "--dem-param", "canny_low=100", "--dem-param", "canny_high=10"],
         "--dem-param canny_low=100 is above canny_high=10"),
    ]
    for extra, text in cases:
        r = runner.invoke(app, base + extra)
        assert r.exit_code == 2 and r.output == f"phenocli: {text}\n", r.output
    assert not (tmp_path / "o").exists()


def test_stems_synth_into_a_file_is_one_line(tmp_path):
    (tmp_path / "afile").write_text("")
    r = CliRunner().invoke(app, ["stems-synth", str(tmp_path / "afile"), "--count", "1"])
    assert r.exit_code == 2 and r.output == f"phenocli: {tmp_path / 'afile'}: exists and is not a folder\n"


def test_a_rerun_redoes_only_the_methods_whose_settings_changed(folder, tmp_path, tiny_weights):
    out = tmp_path / "out"
    runner = CliRunner()
    base = ["stems", str(folder / "images"), "--out", str(out), "-q", "--maskrcnn", str(tiny_weights),
            "--min-score", "0.0"]
    r = runner.invoke(app, base + ["--method", "dem,maskrcnn"])
    assert r.exit_code == 0 and "0 reused" in r.output, r.output
    net = {i: (out / "masks" / "maskrcnn" / f"img{i}.png").read_bytes() for i in range(3)}
    dem = {i: (out / "masks" / "dem" / f"img{i}.png").read_bytes() for i in range(3)}
    # one of the two methods: its masks taken as they are, to the top level; the method folders go
    r = runner.invoke(app, base + ["--method", "maskrcnn"])
    assert r.exit_code == 0 and "3 reused" in r.output, r.output
    assert {i: (out / "masks" / f"img{i}.png").read_bytes() for i in range(3)} == net
    assert not (out / "masks" / "maskrcnn").exists() and not (out / "masks" / "dem").exists()
    # a DEM parameter does not touch the Mask R-CNN's masks
    r = runner.invoke(app, base + ["--method", "maskrcnn", "--dem-param", "t_y=30"])
    assert r.exit_code == 0 and "3 reused" in r.output
    # nor a score threshold DEM's; DEM's own parameter redoes DEM
    r = runner.invoke(app, base[:-2] + ["--method", "dem", "--min-score", "0.7"])
    assert r.exit_code == 0 and "0 reused" in r.output                # dem's masks were gone with masks/dem/
    assert {i: (out / "masks" / f"img{i}.png").read_bytes() for i in range(3)} == dem
    r = runner.invoke(app, base[:-2] + ["--method", "dem", "--min-score", "0.9"])
    assert r.exit_code == 0 and "3 reused" in r.output
    r = runner.invoke(app, base[:-2] + ["--method", "dem", "--dem-param", "t_y=5"])
    assert r.exit_code == 0 and "0 reused" in r.output and not read_mask(out / "masks" / "img0.png").any()
    run = __import__("json").loads((out / "run.json").read_text())
    assert run["images_listing_sha256"] and run["truth"] is None


def test_a_main_stem_joined_by_its_laterals_is_reported_as_main_with_a_stems_width():
    mask = np.zeros((300, 300), np.uint8)
    cv2.rectangle(mask, (140, 10), (151, 289), 1, -1)                 # a 12 px main stem, 280 px tall
    cv2.line(mask, (150, 120), (250, 62), 1, 9)                        # a lateral at 60° from vertical
    cv2.line(mask, (141, 200), (60, 160), 1, 9)                        # and one to the other side
    joined = stem_regions(mask.astype(bool))
    main = [r for r in joined if r["kind"] == "main"]
    assert len(main) == 1
    # the width is the stem's (the plant's, 110 px, before the split), widened at most 2 px by the
    # laterals' round caps where they join it
    assert 12 <= main[0]["width_px"] <= 14 and main[0]["length_px"] == pytest.approx(280, abs=4)
    assert main[0]["thickness_px"] == pytest.approx(12, abs=1)
    assert (main[0]["y1"], main[0]["y2"]) == (10, 290) and 138 <= main[0]["x1"] <= 140 and 152 <= main[0]["x2"] <= 154
    laterals = [r for r in joined if r["kind"] == "lateral"]
    assert len(laterals) == 2 and all(r["ratio"] > 4 for r in laterals)
    # every pixel is reported once at most (wedges under 30 px where a lateral meets the stem are left out)
    assert 0.98 * mask.sum() <= sum(r["area_px"] for r in joined) <= mask.sum()
    # laterals leaving at 35-45° (the root of which fits a segment at 30°), and two from one point
    for deg in (35, 45):
        m = np.zeros((300, 300), np.uint8)
        cv2.rectangle(m, (140, 10), (151, 289), 1, -1)
        cv2.line(m, (150, 200), (int(150 + 100 * np.sin(np.radians(deg))), int(200 - 100 * np.cos(np.radians(deg)))), 1, 9)
        rows = stem_regions(m.astype(bool))
        assert [r["kind"] for r in rows] == ["main", "lateral"], rows
        assert 12 <= rows[0]["width_px"] <= 14 and (rows[0]["y1"], rows[0]["y2"]) == (10, 290)
    v = np.zeros((300, 300), np.uint8)
    cv2.rectangle(v, (140, 10), (151, 289), 1, -1)
    cv2.line(v, (146, 150), (250, 50), 1, 9)
    cv2.line(v, (146, 150), (40, 50), 1, 9)
    rows = stem_regions(v.astype(bool))
    assert sorted(r["kind"] for r in rows) == ["lateral", "lateral", "main"]
    # a curving main stem joined by a lateral is one main row, ends and all
    c = np.zeros((400, 300), np.uint8)
    ys = np.arange(10, 390)
    xs = (150 + 40 * np.sin(ys / 380 * np.pi)).astype(int)
    for x_, y_ in zip(xs, ys):
        cv2.circle(c, (int(x_), int(y_)), 6, 1, -1)
    cv2.line(c, (int(xs[200]), 210), (int(xs[200]) + 90, 150), 1, 9)
    rows = stem_regions(c.astype(bool))
    assert sorted(r["kind"] for r in rows) == ["lateral", "main"]
    main = next(r for r in rows if r["kind"] == "main")
    assert (main["y1"], main["y2"]) == (4, 396)
    # its rectangle is as wide as its bow; its thickness is the stem's (drawn 13 px wide)
    assert main["width_px"] > 40 and main["thickness_px"] == pytest.approx(13, abs=1.5)
    # a main stem leaning 25° stays whole and main
    lean = np.zeros((300, 300), np.uint8)
    cv2.line(lean, (100, 20), (100 + int(260 * np.tan(np.radians(25))), 280), 1, 12)
    (only,) = stem_regions(lean.astype(bool))
    assert only["kind"] == "main" and only["area_px"] == int(lean.sum())


def test_an_image_named_like_a_pattern_and_a_damaged_state_file(folder, tmp_path, tiny_weights):
    import json
    img, _ = scene(0)
    (folder / "images" / "img0[1].png").write_bytes(b"not an image")     # a glob pattern for img01
    cv2.imwrite(str(folder / "images" / "img01.png"), img)
    out = tmp_path / "out"
    args = ["stems", str(folder / "images"), "--out", str(out), "--method", "dem,maskrcnn", "--maskrcnn",
            str(tiny_weights), "-q"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1                                            # img0[1] cannot be read
    for rel in ("img01.png", "dem/img01.png", "maskrcnn/img01.png"):  # and img01's masks are not taken with it
        assert (out / "masks" / rel).is_file(), rel
    state = out / ".phenocli" / "stems_state.json"
    for damaged in ("{", json.dumps({"key": "x", "files": []}),
                    json.dumps({"key": "x", "files": {"../../escape.png": ["img0", "dem", "k", "1:1"]}})):
        state.write_text(damaged)
        (tmp_path / "escape.png").write_bytes(b"keep")
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 1 and "0 reused" in r.output, r.output   # redone, not an exit 3
        assert (tmp_path / "escape.png").read_bytes() == b"keep"
    r = CliRunner().invoke(app, args)
    assert "4 reused" in r.output
