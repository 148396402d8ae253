"""The cascade refinement stages of the lean-class detector (``cascade_fg_iou``): which boxes each
stage trains on, that the stages learn, and that fine-tuning from weights without them starts
them as copies of the first head."""

import pytest
import torch

from phenocli.models.detector import CascadeRoIHeads, LeanRoIHeads, build_detector

CONFIG = {"lean_classes": True, "box_nms_thresh": 0.7, "cascade_fg_iou": [0.6, 0.7], "min_size": 240,
          "max_size": 320}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_detector(CONFIG, pretrained_backbone=False)


def test_stages_are_built_from_the_config(model):
    h = model.roi_heads
    assert isinstance(h, CascadeRoIHeads) and isinstance(h, LeanRoIHeads)
    assert [m.high_threshold for m in h.stage_matchers] == [0.6, 0.7]
    assert [c.weights for c in h.stage_coders] == [(20.0, 20.0, 10.0, 10.0), (30.0, 30.0, 15.0, 15.0)]
    assert len(h.stage_heads) == len(h.stage_predictors) == 2
    assert not isinstance(build_detector({"lean_classes": True}, pretrained_backbone=False).roi_heads,
                          CascadeRoIHeads)
    with pytest.raises(ValueError, match="lean_classes"):
        build_detector({"cascade_fg_iou": [0.6]}, pretrained_backbone=False)


def test_a_box_between_two_stalks_is_a_stalk_sample_first_and_background_later(model):
    h = model.roi_heads
    gt = torch.tensor([[100.0, 0.0, 120.0, 200.0], [112.0, 0.0, 132.0, 200.0]])
    # 6 px to the right of the first stalk: IoU 14/26 = 0.54 with it and 0.54 with the second
    between = torch.tensor([[106.0, 0.0, 126.0, 200.0]])
    close = torch.tensor([[101.0, 0.0, 121.0, 200.0]])          # IoU 19/21 = 0.90 with the first
    targets = [{"boxes": gt, "labels": torch.tensor([1, 2])}]
    boxes, labels, box_targets = h._stage_samples(0, [torch.cat([between, close])], targets)
    by_box = {tuple(b.tolist()): int(v) for b, v in zip(boxes[0], labels[0])}
    assert by_box[tuple(between[0].tolist())] == 0               # below 0.6: background for the stage
    assert by_box[tuple(close[0].tolist())] == 1                 # the first stalk's class
    assert by_box[tuple(gt[1].tolist())] == 2                    # true boxes are added as samples
    # the first head, matching from 0.5, takes the in-between box as a stalk
    first_boxes, _, first_labels, _ = h.select_training_samples([torch.cat([between, close])], targets)
    first = {tuple(b.tolist()): int(v) for b, v in zip(first_boxes[0], first_labels[0])}
    assert first[tuple(between[0].tolist())] in (1, 2)
    # the stage's regression target is in its own (finer) units: 20 x (dx / w) for the close box
    k = [i for i, b in enumerate(boxes[0]) if torch.equal(b, close[0])][0]
    assert box_targets[0][k, 0].item() == pytest.approx(20.0 * (110.0 - 111.0) / 20.0)


def test_training_gives_every_stage_a_loss_and_a_gradient(model):
    model.train()
    image = torch.rand(3, 240, 320)
    target = {"boxes": torch.tensor([[50.0, 20.0, 66.0, 220.0], [150.0, 30.0, 170.0, 230.0]]),
              "labels": torch.tensor([1, 3])}
    losses = model([image], [target])
    for k in ("loss_classifier", "loss_box_reg", "loss_classifier_2", "loss_box_reg_2",
              "loss_classifier_3", "loss_box_reg_3"):
        assert torch.isfinite(losses[k]) and losses[k].item() >= 0.0, k
    sum(losses.values()).backward()
    for p in model.roi_heads.stage_predictors:
        assert p.cls_score.weight.grad.abs().sum() > 0
    model.zero_grad()


def test_inference_returns_boxes_in_the_image(model):
    model.eval()
    model.roi_heads.score_thresh = 0.0      # an untrained head: keep whatever it finds
    with torch.no_grad():
        out = model([torch.rand(3, 240, 320)])[0]
    assert out["boxes"].shape[1] == 4 and len(out["boxes"]) == len(out["scores"]) == len(out["labels"])
    b = out["boxes"].numpy()
    assert (b[:, 0] >= 0).all() and (b[:, 2] <= 320).all() and (b[:, 3] <= 240).all()
    assert ((out["scores"] >= 0) & (out["scores"] <= 1)).all()
    assert set(out["labels"].tolist()) <= {1, 2, 3}


def test_fine_tuning_from_weights_without_stages_copies_the_first_head():
    plain = build_detector({k: v for k, v in CONFIG.items() if k != "cascade_fg_iou"}, pretrained_backbone=False)
    casc = build_detector(CONFIG, pretrained_backbone=False)
    missing, unexpected = casc.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("roi_heads.stage_") for k in missing)
    casc.roi_heads.init_stages_from_first()
    for head in casc.roi_heads.stage_heads:
        for a, b in zip(head.state_dict().values(), plain.roi_heads.box_head.state_dict().values()):
            assert torch.equal(a, b)
    for pred in casc.roi_heads.stage_predictors:
        assert torch.equal(pred.bbox_pred.weight, plain.roi_heads.box_predictor.bbox_pred.weight)
