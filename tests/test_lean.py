"""Lean classes: a stalk's lean from its mask, band NMS that keeps crossing and neighbouring stalks,
the corridor that holds a leaning stalk, and the detector's final step that uses them."""

import json

import cv2
import numpy as np
import pytest
import torch
import torchvision

from phenocli.detections import Detection, load_detections, read_frame_detections, write_frame_detections
from phenocli.errors import PhenoError
from phenocli.models.lean import (DOWN_LEFT, DOWN_RIGHT, LABEL_OF_LEAN, UPRIGHT, band_iou, band_nms, band_polygon,
                                  corridor_mask, lean_of_mask)


def stalk_mask(h, w, top_x, bottom_x, thickness, y1=0, y2=None):
    """bool mask of a straight stalk: at each row r of y1..y2-1 the columns
    [c(r), c(r) + thickness) with c running linearly from top_x to bottom_x."""
    y2 = h if y2 is None else y2
    m = np.zeros((h, w), bool)
    for r in range(y1, y2):
        s = (r - y1) / max(y2 - 1 - y1, 1)
        c = int(round(top_x + (bottom_x - top_x) * s))
        m[r, max(c, 0):min(c + thickness, w)] = True
    return m


def box_of(m):
    ys, xs = np.nonzero(m)
    return (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


def test_lean_of_mask_by_construction():
    assert lean_of_mask(stalk_mask(200, 100, 10, 60, 8)) == DOWN_RIGHT      # x grows going down
    assert lean_of_mask(stalk_mask(200, 100, 60, 10, 8)) == DOWN_LEFT
    assert lean_of_mask(stalk_mask(200, 100, 40, 40, 8)) == UPRIGHT          # straight up
    # moves 6 px sideways while 10 px thick: less than its thickness, so upright
    assert lean_of_mask(stalk_mask(200, 100, 40, 46, 10)) == UPRIGHT
    assert lean_of_mask(np.zeros((20, 20), bool)) == UPRIGHT
    assert lean_of_mask(stalk_mask(200, 100, 40, 46, 10)[:, ::-1]) == UPRIGHT
    assert lean_of_mask(stalk_mask(200, 100, 10, 60, 8)[:, ::-1]) == DOWN_LEFT   # a mirror swaps the lean


def test_band_polygon_areas_and_corners():
    box = (100.0, 50.0, 160.0, 450.0)          # 60 × 400
    up = band_polygon(box, UPRIGHT, 0.3)
    assert abs(cv2.contourArea(up)) == pytest.approx(60 * 400)
    dr = band_polygon(box, DOWN_RIGHT, 0.3)
    assert abs(cv2.contourArea(dr)) == pytest.approx(0.3 * 60 * 400)
    assert tuple(dr[0]) == (100.0, 50.0) and tuple(dr[2]) == (160.0, 450.0)   # top left to bottom right
    dl = band_polygon(box, DOWN_LEFT, 0.3)
    assert tuple(dl[1]) == (160.0, 50.0) and tuple(dl[3]) == (100.0, 450.0)
    # the two diagonals of one box: they share only the middle
    assert band_iou(dr, dl) < 0.15
    assert band_iou(dr, dr) == pytest.approx(1.0)


def test_band_nms_keeps_crossing_and_parallel_stalks_and_drops_duplicates():
    # two stalks crossing in an X have the same box; two parallel leaning neighbours 20 px apart
    # overlap at box IoU 0.5; a duplicate is the same stalk's box shifted by 2 px
    boxes = np.array([[100, 0, 160, 400],      # 0: down-right
                      [100, 0, 160, 400],      # 1: down-left, crossing 0
                      [300, 0, 360, 400],      # 2: down-right
                      [320, 0, 380, 400],      # 3: down-right, parallel to 2
                      [302, 1, 362, 401]],     # 4: duplicate of 2, lower score
                     float)
    scores = np.array([0.9, 0.8, 0.95, 0.85, 0.7])
    leans = np.array([DOWN_RIGHT, DOWN_LEFT, DOWN_RIGHT, DOWN_RIGHT, DOWN_RIGHT])
    box_nms = torchvision.ops.nms(torch.tensor(boxes), torch.tensor(scores), 0.2).tolist()
    assert sorted(box_nms) == [0, 2]           # box NMS at the paper's 0.2 loses stalks 1 and 3
    keep = band_nms(boxes, scores, leans, 0.3, 0.3)
    assert keep.tolist() == [2, 0, 3, 1]       # all four stalks, best first; the duplicate is gone
    # with every lean upright the bands are the boxes, and band NMS is box NMS
    assert sorted(band_nms(boxes, scores, np.zeros(5), 0.2, 0.3).tolist()) == sorted(box_nms)


@pytest.mark.parametrize("thickness", [1, 6, 12, 20])
@pytest.mark.parametrize("flip", [False, True])
def test_corridor_holds_the_stalk_and_not_the_far_corners(thickness, flip):
    h, w = 300, 200
    stalk = stalk_mask(h, w, 50, 90 - thickness, thickness, 10, 290)    # box 40 wide at most
    if flip:
        stalk = stalk[:, ::-1]
    lean = lean_of_mask(stalk)
    assert lean == (DOWN_LEFT if flip else DOWN_RIGHT)
    box = box_of(stalk)
    corridor = corridor_mask(box, lean, h, w)
    assert not (stalk & ~corridor).any()                  # every stalk pixel is kept
    x1, y1, x2, y2 = box
    bw = x2 - x1
    far = np.zeros((h, w), bool)                          # the corners the stalk does not reach
    if flip:
        far[y1:y1 + 20, x1:x1 + bw // 5] = True
        far[y2 - 20:y2, x2 - bw // 5:x2] = True
    else:
        far[y1:y1 + 20, x2 - bw // 5:x2] = True
        far[y2 - 20:y2, x1:x1 + bw // 5] = True
    assert not (corridor & far).any()
    assert not corridor[:, :x1].any() and not corridor[:, x2:].any()   # never outside the box
    assert corridor_mask(box, UPRIGHT, h, w).sum() == (x2 - x1) * (y2 - y1)


def _lean_heads():
    from phenocli.models.detector import LeanRoIHeads, build_detector
    model = build_detector({"lean_classes": True, "box_nms_thresh": 0.7}, pretrained_backbone=False)
    assert isinstance(model.roi_heads, LeanRoIHeads)
    return model


def test_lean_heads_score_a_stalk_whatever_its_lean():
    heads = _lean_heads().roi_heads
    proposals = [torch.tensor([[100., 0., 160., 400.], [100., 0., 160., 400.], [300., 0., 360., 400.]])]
    p = torch.tensor([[0.10, 0.45, 0.45, 0.00],      # a stalk, unsure whether upright or down-right
                      [0.20, 0.05, 0.05, 0.70],      # down-left, crossing it
                      [0.90, 0.04, 0.03, 0.03]])     # background
    logits = torch.log(p.clamp_min(1e-6))
    boxes, scores, labels = heads.postprocess_detections(logits, torch.zeros(3, 16), proposals, [(480, 640)])
    # torchvision's per-class step would drop the first (0.45 < 0.5 in every class)
    assert scores[0].tolist() == pytest.approx([0.9, 0.8], abs=1e-4)
    assert labels[0].tolist() == [LABEL_OF_LEAN[UPRIGHT], LABEL_OF_LEAN[DOWN_LEFT]]
    assert boxes[0].tolist() == proposals[0][:2].tolist()


def test_detect_reports_leans_and_flips_them_with_rotate90():
    from phenocli.models.detector import detect

    class Fixed(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.roi_heads = _lean_heads().roi_heads
            self.p = torch.nn.Parameter(torch.zeros(1))

        def forward(self, images):
            return [{"boxes": torch.tensor([[2., 3., 10., 40.]]), "scores": torch.tensor([0.9]),
                     "labels": torch.tensor([LABEL_OF_LEAN[DOWN_RIGHT]])}]

    img = np.zeros((50, 60, 3), np.uint8)
    assert detect(Fixed(), img, with_lean=True)[0][5] == DOWN_RIGHT
    assert detect(Fixed(), img, rotate90=True, with_lean=True)[0][5] == DOWN_LEFT
    assert len(detect(Fixed(), img)[0]) == 5


def test_detection_dataset_reads_leans_after_augmentation():
    from phenocli.training.datasets import DetectionDataset
    from phenocli.training.transforms import hflip
    h, w = 120, 160
    masks = np.stack([stalk_mask(h, w, 20, 60, 6), stalk_mask(h, w, 100, 100, 6)])
    sample = {"image": np.zeros((h, w, 3), np.uint8), "boxes": np.array([box_of(m) for m in masks], np.float32),
              "masks": masks, "has_mask": np.array([True, True]), "name": "s"}
    plain = DetectionDataset([sample], lean=True)
    assert plain[0][1]["labels"].tolist() == [LABEL_OF_LEAN[DOWN_RIGHT], LABEL_OF_LEAN[UPRIGHT]]
    mirrored = DetectionDataset([sample], augment=lambda s, rng: hflip(s), lean=True)
    assert mirrored[0][1]["labels"].tolist() == [LABEL_OF_LEAN[DOWN_LEFT], LABEL_OF_LEAN[UPRIGHT]]
    boxes_only = dict(sample, has_mask=np.array([False, True]))
    assert DetectionDataset([boxes_only], lean=True)[0][1]["labels"].tolist() == [LABEL_OF_LEAN[UPRIGHT]] * 2
    assert DetectionDataset([sample])[0][1]["labels"].tolist() == [1, 1]


def test_leans_round_trip_through_detection_files(tmp_path):
    dets = [Detection(0, 1, 2, 30, 40, 0.9, lean=DOWN_LEFT), Detection(1, 5, 6, 7, 8, 0.8)]
    write_frame_detections(tmp_path / "f.json", dets)
    back = read_frame_detections(tmp_path / "f.json")
    assert [d.lean for d in back] == [DOWN_LEFT, None]
    coco = {"images": [{"id": 1, "file_name": "f1.png"}], "categories": [{"id": 1, "name": "stalk"}],
            "annotations": [{"id": 1, "image_id": 1, "bbox": [1, 2, 3, 4], "lean": 1}]}
    (tmp_path / "d.json").write_text(json.dumps(coco))
    assert load_detections(tmp_path / "d.json", {"f1"})["f1"][0].lean == DOWN_RIGHT
    coco["annotations"][0]["lean"] = 2
    (tmp_path / "d.json").write_text(json.dumps(coco))
    with pytest.raises(PhenoError, match="lean must be -1, 0 or 1"):
        load_detections(tmp_path / "d.json", {"f1"})
    (tmp_path / "b.csv").write_text("frame,x1,y1,x2,y2,lean\nf1,1,2,3,4,-1\nf1,1,2,3,4,\n")
    assert [d.lean for d in load_detections(tmp_path / "b.csv", {"f1"})["f1"]] == [DOWN_LEFT, None]
