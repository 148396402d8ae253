"""Mirror test-time augmentation: boxes mapped back exactly, passes fused by hand-computed rules."""

import numpy as np
import pytest
import torch

from phenocli.models.detector import detect
from phenocli.models.lean import DOWN_LEFT, DOWN_RIGHT, UPRIGHT
from phenocli.models.tta import fuse_passes, unmirror


def test_unmirror_maps_boxes_and_swaps_leans():
    b, lean = unmirror(np.array([[10.0, 5.0, 30.0, 50.0]]), np.array([DOWN_RIGHT]), 100)
    assert b.tolist() == [[70.0, 5.0, 90.0, 50.0]] and lean.tolist() == [DOWN_LEFT]


def test_fuse_pairs_average_and_singles_halve():
    a = (np.array([[0, 0, 10, 100], [50, 0, 60, 100]], float), np.array([0.9, 0.8]), np.array([UPRIGHT, DOWN_RIGHT]))
    b = (np.array([[2, 0, 12, 100], [200, 0, 210, 100]], float), np.array([0.6, 0.7]), np.array([DOWN_LEFT, UPRIGHT]))
    boxes, scores, leans = fuse_passes(a, b)
    # box 0 of a pairs with box 0 of b (IoU 8/12 = 0.67): score-weighted mean, mean score, a's lean (0.9 > 0.6)
    assert boxes[0].tolist() == pytest.approx([(0 * 0.9 + 2 * 0.6) / 1.5, 0, (10 * 0.9 + 12 * 0.6) / 1.5, 100])
    assert scores.tolist() == pytest.approx([0.75, 0.4, 0.35])
    assert leans.tolist() == [UPRIGHT, DOWN_RIGHT, UPRIGHT]
    assert boxes[1].tolist() == [50, 0, 60, 100] and boxes[2].tolist() == [200, 0, 210, 100]
    empty = (np.zeros((0, 4)), np.zeros(0), np.zeros(0, int))
    assert fuse_passes(empty, empty)[0].shape == (0, 4)


class _Heads:
    score_thresh, nms_thresh, detections_per_img = 0.5, 0.2, 100


class _MirrorModel(torch.nn.Module):
    """Finds the image's bright column block at 0.9 in every pass, and a spurious box (0.9) only in
    the unmirrored image (it tells the passes apart by a marker pixel in the top-left corner)."""

    def __init__(self):
        super().__init__()
        self.roi_heads = _Heads()
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.thresholds = []

    def forward(self, images):
        img = images[0]
        self.thresholds.append(self.roi_heads.score_thresh)
        cols = torch.nonzero(img[1].amax(dim=0) > 0.5).flatten()
        boxes = [[float(cols.min()), 0.0, float(cols.max() + 1), float(img.shape[1])]]
        scores = [0.9]
        if img[0, 0, 0] > 0.5:
            boxes.append([100.0, 0.0, 110.0, 20.0])
            scores.append(0.9)
        return [{"boxes": torch.tensor(boxes), "scores": torch.tensor(scores), "labels": torch.ones(len(scores))}]


def test_detect_mirror_keeps_what_both_passes_see():
    img = np.zeros((40, 160, 3), np.uint8)
    img[:, 20:30, 1] = 255          # the stalk (green channel, as the model reads it)
    img[0, 0, 2] = 255              # marker: red in BGR is channel 0 of the RGB tensor
    model = _MirrorModel()
    assert len(detect(model, img)) == 2                                    # one pass: the spurious box too
    got = detect(model, img, mirror=True)
    assert got == [(20.0, 0.0, 30.0, 40.0, pytest.approx(0.9))]            # seen in both: kept, mapped back
    assert model.thresholds[-2:] == [0.2, 0.2] and model.roi_heads.score_thresh == 0.5   # floor lowered, restored
