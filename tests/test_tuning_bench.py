"""benchmarks/detector_tuning.py's --image-size: the config and the model's resize it sets."""

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from phenocli.models.detector import DETECTOR_DEFAULTS as DEFAULTS, build_detector

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("detector_tuning", REPO / "benchmarks" / "detector_tuning.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    return mod


def test_sized_config_scales_the_longer_side_cap_with_the_shorter_side(bench):
    c = dict(DEFAULTS, box_score_thresh=0.7)
    out = bench.sized_config(c, 560)
    assert (out["min_size"], out["max_size"]) == (560, 747)    # 640 * 560 / 480 = 746.7
    assert out["box_score_thresh"] == 0.7 and c["min_size"] == 480    # the rest kept, input untouched


def test_set_image_size_changes_what_the_model_resizes_a_frame_to(bench):
    model = build_detector({}, pretrained_backbone=False).eval()
    frame = [torch.zeros(3, 960, 1280)]
    assert model.transform(frame)[0].image_sizes == [(480, 640)]
    bench.set_image_size(model, bench.sized_config(dict(DEFAULTS), 720))
    assert model.transform(frame)[0].image_sizes == [(720, 960)]
