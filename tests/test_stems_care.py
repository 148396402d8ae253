"""`phenocli stems` on what a grower's nightly folder really holds: a grey image, methods given
twice, --out pointed at the images, and a training folder with an image not yet labelled."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
from typer.testing import CliRunner

from phenocli.cli import app
from test_stems_stage import folder, scene, tiny_weights  # noqa: F401  (fixtures)


def run(*args):
    return CliRunner().invoke(app, ["stems", *map(str, args), "-q"])


def test_a_grey_image_is_a_failed_image_not_a_scene_without_stems(folder, tmp_path):  # noqa: F811
    img, _ = scene(0)
    cv2.imwrite(str(folder / "images" / "grey.png"), cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(folder / "images" / "grey3.png"), cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY),
                                                                  cv2.COLOR_GRAY2BGR))   # grey in three channels
    out = tmp_path / "out"
    r = run(folder / "images", "--out", out, "--method", "dem")
    assert r.exit_code == 1, r.output
    fail = pd.read_csv(out / "failures.csv").set_index("frame")
    assert sorted(fail.index) == ["grey", "grey3"] and fail["problem"].str.contains("grey image").all()
    assert not (out / "masks" / "grey.png").exists()
    assert set(pd.read_csv(out / "stems.csv")["frame"]) == {"img0", "img1", "img2"}


def test_methods_given_twice_are_both_run(folder, tmp_path, tiny_weights):  # noqa: F811
    out = tmp_path / "out"
    r = run(folder / "images", "--out", out, "--method", "dem", "--method", "maskrcnn", "--maskrcnn", tiny_weights)
    assert r.exit_code == 0, r.output
    assert json.loads((out / "run.json").read_text())["methods"] == ["dem", "maskrcnn"]
    assert (out / "masks" / "img0.png").exists() and (out / "masks" / "maskrcnn" / "img0.png").exists()


def test_out_may_not_be_the_input_or_its_images_folder(folder):  # noqa: F811
    for inp, out in ((folder / "images", folder / "images"), (folder, folder / "images"), (folder, folder)):
        r = run(inp, "--out", out, "--method", "dem")
        assert r.exit_code == 2 and "--out is the input folder" in r.output, (inp, out, r.output)
    assert not (folder / "images" / "masks").exists() and not (folder / "stems.csv").exists()


def test_stem_training_names_images_left_out_for_want_of_a_mask(tmp_path, capsys):
    from phenocli.stems.train import load_stem_set
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    for i in range(2):
        img, truth = scene(i)
        cv2.imwrite(str(tmp_path / "images" / f"a{i}.png"), img)
    cv2.imwrite(str(tmp_path / "masks" / "a0.png"), scene(0)[1].astype(np.uint8) * 255)
    (tmp_path / "images" / "notes.txt").write_text("not an image")
    assert [s["name"] for s in load_stem_set(tmp_path)] == ["a0"]
    err = capsys.readouterr().err
    assert "1 image(s) without a mask in masks/ left out, e.g. a1.png" in err
