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


def test_centre_line_of_a_constructed_stalk(bench):
    m = np.zeros((200, 120), bool)
    for r in range(20, 180):                      # 9 px thick, starting at column 26 + 0.25 r
        c = 26 + int(round(0.25 * r))
        m[r, c:c + 9] = True
    slope, intercept, thick = bench.centre_line(m)
    assert slope == pytest.approx(0.25, abs=0.005)
    assert intercept == pytest.approx(26 + 4.0, abs=0.5)     # the run [c, c+9) is centred on c + 4
    assert thick == 9.0
    assert all(np.isnan(bench.centre_line(np.zeros((5, 5), bool))))


def test_axis_nms_keeps_stalks_a_thickness_apart_and_drops_copies(bench):
    boxes = np.array([[100., 0., 120., 400.], [110., 0., 130., 400.], [101., 0., 121., 400.],
                      [100., 500., 120., 900.]])
    lines = np.array([[0.0, 110.0, 20.0],        # upright, centre x 110, 20 px thick
                      [0.0, 120.0, 20.0],        # half a thickness to the right
                      [0.0, 111.0, 20.0],        # 1 px off the first: a copy
                      [0.0, 110.0, 20.0]])       # same axis, but below it (no vertical overlap)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    assert bench.axis_nms(boxes, lines, scores, 0.25).tolist() == [0, 1, 3]
    assert bench.axis_nms(boxes, lines, scores, 0.75).tolist() == [0, 3]
    # crossing stalks: mean distance over the common span is what counts (lines meet at y = 200)
    cross = np.array([[0.1, 90.0, 20.0], [-0.1, 130.0, 20.0]])     # |0.2 y - 40| averages 20 px over 0..400
    assert bench.axis_nms(boxes[:2], cross, scores[:2], 0.75).tolist() == [0, 1]
    assert bench.axis_nms(boxes[:2], cross, scores[:2], 1.5).tolist() == [0]
