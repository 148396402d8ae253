"""The candidate-coverage diagnostic of benchmarks/detector_crowding.py, on boxes whose coverage is
known by construction, and its promise to leave the model's settings as it found them."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from phenocli.models.detector import build_detector

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("detector_crowding", REPO / "benchmarks" / "detector_crowding.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_candidate_coverage_counts_true_boxes_hit_at_each_floor(bench):
    truth = [np.array([[0., 0., 10., 100.], [50., 0., 60., 100.], [200., 0., 220., 100.]]),
             np.array([[0., 0., 20., 50.]])]
    cands = [np.array([[0., 0., 10., 100., 0.95],      # exact: covers truth 0 from every floor
                       [50., 0., 62., 100., 0.6],      # IoU 10/12: covers truth 1 up to floor 0.6
                       [200., 0., 240., 100., 0.99]]), # IoU 0.5 exactly: counts (>= 0.5)
             np.array([[0., 60., 20., 100., 0.99]])]   # beside the truth (IoU 0): never covers
    cover = bench.candidate_coverage(truth, cands, [0.5, 0.7, 0.96, 1.0])
    assert cover == pytest.approx([3 / 4, 2 / 4, 1 / 4, 0.0])
    assert bench.candidate_coverage([np.zeros((0, 4))], [np.zeros((0, 5))], [0.5]) == [0.0]


@pytest.mark.parametrize("lean", [False, True])
def test_raw_candidates_restores_the_models_settings(bench, lean):
    torch.manual_seed(0)
    model = build_detector({"lean_classes": lean}, pretrained_backbone=False).eval()
    heads = model.roi_heads
    before = (heads.score_thresh, heads.nms_thresh, heads.detections_per_img, getattr(heads, "band_thresh", None))
    out = bench.raw_candidates(model, [np.zeros((96, 128, 3), np.uint8)])
    assert len(out) == 1 and out[0].shape[1] == 5
    assert (heads.score_thresh, heads.nms_thresh, heads.detections_per_img,
            getattr(heads, "band_thresh", None)) == before
