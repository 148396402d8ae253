"""The detect and segment stages with the shipped weights, on frames a field drive really holds."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from phenocli.detections import Detection
from phenocli.stages import detect as detect_stage
from phenocli.stages import segment as segment_stage

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sorghum_row"


@pytest.fixture(scope="module")
def detector():
    before = torch.get_num_threads()
    model, _ = detect_stage.load_model("", "detector", 1)
    yield model
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def segmenter():
    model, _ = segment_stage.load_model("", "segmenter", 1)
    return model


PARAMS = {**detect_stage.DEFAULTS, "threads": 1}


@pytest.mark.parametrize("options", [{}, {"mirror": True}, {"rotate90": True}])
def test_a_blank_frame_has_no_stalk(detector, options):
    # a lens cap, a frame shot into the sun: no proposal survives the first head, and that is no error
    for img in (np.zeros((960, 1280, 3), np.uint8), np.full((960, 1280, 3), 255, np.uint8)):
        assert detect_stage.detect_frame(detector, img, {**PARAMS, **options}) == []


def test_min_score_below_the_files_own_threshold_keeps_more_boxes(detector):
    img = cv2.imread(str(EXAMPLE / "left" / "frame_0003.jpg"))
    own = detect_stage.detect_frame(detector, img, PARAMS)
    low = detect_stage.detect_frame(detector, img, {**PARAMS, "min_score": 0.05})
    high = detect_stage.detect_frame(detector, img, {**PARAMS, "min_score": 0.99})
    assert len(low) > len(own) > len(high)
    assert min(d.score for d in own) >= 0.6 and min(d.score for d in high) >= 0.99
    assert min(d.score for d in low) < 0.6
    assert detector.roi_heads.score_thresh == pytest.approx(0.6)     # the file's own, restored
    again = detect_stage.detect_frame(detector, img, PARAMS)
    assert [(d.x1, d.score) for d in again] == [(d.x1, d.score) for d in own]


def test_each_network_stage_runs_on_its_own_thread_count(detector, segmenter):
    img = np.zeros((64, 64, 3), np.uint8)
    detect_stage.detect_frame(detector, img, {**PARAMS, "threads": 2})
    assert torch.get_num_threads() == 2
    segment_stage.segment_frame(segmenter, img, [Detection(0, 10, 10, 20, 40, 1.0)],
                                {**segment_stage.DEFAULTS, "threads": 1})
    assert torch.get_num_threads() == 1


def test_a_box_wholly_outside_the_image_gets_an_empty_mask(segmenter):
    img = cv2.imread(str(EXAMPLE / "left" / "frame_0003.jpg"))
    above = Detection(0, 385, -100, 431, -2, 1.0)       # y2 = −2: within the snip padding of the top
    left = Detection(1, -60, 100, -1.5, 300, 1.0)
    dets = segment_stage.segment_frame(segmenter, img, [above, left], {**segment_stage.DEFAULTS, "threads": 1})
    h, w = img.shape[:2]
    assert all(d.mask(h, w).sum() == 0 for d in dets)
