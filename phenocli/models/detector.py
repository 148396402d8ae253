"""The stalk detector: torchvision Faster R-CNN on EfficientNet-Lite0 with an FPN, one box per stalk.

As in the StalkNet paper: one class (stalk) besides background, a low NMS threshold so crowded,
overlapping stalks survive, and optionally the image turned 90° before detection (``rotate90``).
Inputs of :func:`detect` are BGR uint8 images (OpenCV's order); boxes come back in the original
image's pixels whatever the internal resize.
"""

from __future__ import annotations

import copy
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from torch import nn
from torchvision.models.detection import FasterRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection import _utils as det_utils
from torchvision.models.detection.roi_heads import RoIHeads, fastrcnn_loss
from torchvision.ops import boxes as box_ops
from torchvision.ops import FeaturePyramidNetwork, MultiScaleRoIAlign
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

from .backbone import LEVEL_CHANNELS, build_backbone
from .lean import LEAN_OF_LABEL, band_nms

DETECTOR_DEFAULTS: dict = {
    "min_size": 480,                    # shorter image side is resized to this (1280x960 -> 640x480) for speed; boxes come back in original pixels
    "max_size": 640,                    # ... unless the longer side would exceed this
    "fpn_channels": 96,                 # FPN width: light enough for CPU inference and a small weights file
    "fpn_strides": [8, 16, 32],         # backbone maps the FPN reads (px per cell); 4 adds a finer level (anchor_sizes needs one more entry)
    "anchor_sizes": [[32], [64], [128], [256]],   # anchor scale (sqrt of area, resized px) per FPN level: strides 8, 16, 32, 64
    "aspect_ratios": [2.0, 4.0, 8.0, 16.0],       # anchor height/width (torchvision's h/w): stalks are 10-60 px wide and most of the image tall
    "rpn_pre_nms_top_n_train": 2000,    # RPN proposals kept before NMS, training (many: rows are crowded)
    "rpn_pre_nms_top_n_test": 1000,     # ... at inference
    "rpn_post_nms_top_n_train": 2000,   # RPN proposals kept after NMS, training
    "rpn_post_nms_top_n_test": 1000,    # ... at inference
    "rpn_nms_thresh": 0.7,              # IoU above which RPN proposals suppress each other
    "box_nms_thresh": 0.2,              # final NMS IoU: low, as in the paper, so one stalk gives one box even where boxes crowd
    "box_score_thresh": 0.5,            # final boxes scoring below this are dropped (the count stage's min_score can filter higher)
    "box_detections_per_img": 100,      # most boxes returned per image
    "box_fg_iou_thresh": 0.5,           # training: a proposal this close (IoU) to a true box is a stalk sample for the box head
    "box_bg_iou_thresh": 0.5,           # ... and one below this is background; proposals in between are not sampled
    "box_fg_margin": 0.0,               # lean_classes, training: a stalk sample whose IoU with its true box beats its
                                        # IoU with the next true box by less than this is background instead (a box
                                        # fitting two crowded stalks alike); 0 = off
    "representation_size": 256,         # width of the box head's two fully connected layers (small: one class, small file)
    "roi_output_size": 7,               # RoIAlign output per box (7x7, torchvision's)
    "image_mean": [127 / 255] * 3,      # torchvision's (x - mean) / std on RGB 0..1 == EfficientNet's (x - 127) / 128 on 0..255
    "image_std": [128 / 255] * 3,
    "frozen_bn": True,                  # backbone batch-norm keeps ImageNet statistics (batches of 1-2 images are too small)
    "frozen_blocks": 3,                 # stem and first 3 blocks (stride <= 4) not trained, like torchvision's trainable_layers=3
    "lean_classes": False,              # classes upright / down-right / down-left instead of one stalk class (models/lean.py)
    "band_nms_thresh": 0.3,             # lean_classes: final NMS on the IoU of the stalk bands the boxes imply
    "band_fraction": 0.3,               # lean_classes: a leaning band's width as a fraction of its box's width
    "cascade_fg_iou": [],               # lean_classes: refinement stages after the box head, each trained from this IoU
    "cascade_box_weights": [[20.0, 20.0, 10.0, 10.0], [30.0, 30.0, 15.0, 15.0]],   # their box coders (Cascade R-CNN's)
    "cascade_loss_weights": [0.5, 0.25],                                           # their losses' weights
}


def resolve_config(defaults: dict, config: dict | None, what: str) -> dict:
    """``defaults`` updated by ``config``; an unknown key raises ValueError naming it."""
    out = copy.deepcopy(defaults)
    for k, v in (config or {}).items():
        if k not in defaults:
            raise ValueError(f"unknown {what} setting {k!r} (known: {', '.join(defaults)})")
        out[k] = copy.deepcopy(v)
    return out


class BackboneWithFPN(nn.Module):
    """EfficientNet-Lite0 maps at ``strides`` (default 8, 16, 32) through an FPN, plus a max-pooled
    level at twice the coarsest stride.

    Outputs '0', '1', … (finest first) and 'pool', ``out_channels`` channels each, as torchvision's
    BackboneWithFPN does for ResNets.
    """

    def __init__(self, body: nn.Module, out_channels: int, strides: tuple[int, ...] = (8, 16, 32)):
        super().__init__()
        allowed = [s for s in LEVEL_CHANNELS if s >= 4]     # stride 2 is too costly for an FPN
        self.strides = tuple(int(s) for s in strides)
        if not self.strides or list(self.strides) != sorted(set(self.strides)) or not set(self.strides) <= set(allowed):
            raise ValueError(f"fpn_strides must be increasing values from {allowed}, got {list(strides)}")
        self.body = body
        self.fpn = FeaturePyramidNetwork([LEVEL_CHANNELS[s] for s in self.strides], out_channels,
                                         extra_blocks=LastLevelMaxPool())
        self.out_channels = out_channels

    def forward(self, x: torch.Tensor) -> OrderedDict[str, torch.Tensor]:
        return self.fpn(self.body.forward_features(x, self.strides))


def transform_and_rpn_kwargs(c: dict, anchors: AnchorGenerator) -> dict:
    """The resize, normalisation and region-proposal arguments torchvision's R-CNNs share, from a config."""
    return dict(
        min_size=int(c["min_size"]),
        max_size=int(c["max_size"]),
        image_mean=[float(v) for v in c["image_mean"]],
        image_std=[float(v) for v in c["image_std"]],
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=int(c["rpn_pre_nms_top_n_train"]),
        rpn_pre_nms_top_n_test=int(c["rpn_pre_nms_top_n_test"]),
        rpn_post_nms_top_n_train=int(c["rpn_post_nms_top_n_train"]),
        rpn_post_nms_top_n_test=int(c["rpn_post_nms_top_n_test"]),
    )


def most_likely_lean(boxes: torch.Tensor, probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Each proposal's box (P×4) and label (P, 1..3) of its most likely stalk class, from the
    per-class boxes (P×classes×4) and class probabilities (P×classes) of a lean-class head."""
    labels = probs[:, 1:].argmax(dim=1) + 1
    return boxes[torch.arange(len(boxes), device=boxes.device), labels], labels


class LeanRoIHeads(RoIHeads):
    """torchvision's box heads with the final step of a lean-class detector (``lean_classes``).

    A box's stalk score is 1 − P(background), whatever its lean, so a stalk whose lean the head is
    unsure of (P split between upright and down-right) still scores as a stalk; its lean and box
    are those of its most likely lean class. Boxes of one lean that nearly coincide (box IoU above
    ``nms_thresh``) are merged first, then duplicates are suppressed on band IoU
    (:func:`phenocli.models.lean.band_nms`). Output labels are the lean classes 1..3.
    """

    band_thresh: float = 0.3
    band_fraction: float = 0.3
    fg_margin: float = 0.0

    def assign_targets_to_proposals(self, proposals, gt_boxes, gt_labels):
        """torchvision's sampling targets, then (``fg_margin`` > 0) every stalk sample that fits its
        second-best true box almost as well as its best (IoU within ``fg_margin``) made background:
        such a box lies across two side-by-side stalks, and trained as a stalk it outscores the boxes
        on either one and band NMS then keeps only it."""
        matched, labels = super().assign_targets_to_proposals(proposals, gt_boxes, gt_labels)
        if self.fg_margin <= 0:
            return matched, labels
        for props, gts, lab in zip(proposals, gt_boxes, labels):
            if gts.shape[0] < 2 or props.shape[0] == 0:
                continue
            best, second = box_ops.box_iou(gts, props).topk(2, dim=0).values
            lab[(lab > 0) & (best - second < self.fg_margin)] = 0
        return matched, labels

    def postprocess_detections(self, class_logits, box_regression, proposals, image_shapes):
        return self.final_step(self.box_coder.decode(box_regression, proposals), torch.softmax(class_logits, -1),
                               [p.shape[0] for p in proposals], image_shapes)

    def final_step(self, pred_boxes, pred_scores, boxes_per_image, image_shapes):
        """Per image (boxes, stalk scores, labels) from every proposal's decoded boxes (P×classes×4)
        and class probabilities (P×classes): score cut, same-lean merge, band NMS."""
        all_boxes, all_scores, all_labels = [], [], []
        for boxes, scores, shape in zip(pred_boxes.split(boxes_per_image, 0),
                                        pred_scores.split(boxes_per_image, 0), image_shapes):
            boxes, labels = most_likely_lean(box_ops.clip_boxes_to_image(boxes, shape), scores)
            stalk = 1.0 - scores[:, 0]
            keep = torch.where(stalk > self.score_thresh)[0]
            boxes, stalk, labels = boxes[keep], stalk[keep], labels[keep]
            keep = box_ops.remove_small_boxes(boxes, min_size=1e-2)
            boxes, stalk, labels = boxes[keep], stalk[keep], labels[keep]
            keep = box_ops.batched_nms(boxes, stalk, labels, self.nms_thresh)
            boxes, stalk, labels = boxes[keep], stalk[keep], labels[keep]
            leans = np.array([LEAN_OF_LABEL[int(v)] for v in labels.tolist()], np.int64)
            keep = band_nms(boxes.detach().cpu().numpy(), stalk.detach().cpu().numpy(), leans,
                            self.band_thresh, self.band_fraction)[: self.detections_per_img]
            keep = torch.as_tensor(keep, dtype=torch.int64, device=boxes.device)
            all_boxes.append(boxes[keep])
            all_scores.append(stalk[keep])
            all_labels.append(labels[keep])
        return all_boxes, all_scores, all_labels


class CascadeRoIHeads(LeanRoIHeads):
    """:class:`LeanRoIHeads` followed by refinement stages, as in Cascade R-CNN (Cai & Vasconcelos,
    CVPR 2018): each stage pools the previous stage's boxes again and regresses them once more,
    trained on samples from a higher IoU (``cascade_fg_iou``). A box lying between two crowded
    stalks overlaps both at IoU ≈ 0.5, a stalk sample for the first head; a stage trained from 0.6
    learns to move it onto one of them. The stalk score is the mean of every stage's probabilities.
    """

    REFINE_FLOOR = 0.02   # stalk probability of the first head below which a proposal is not refined

    def forward(self, features, proposals, image_shapes, targets=None):
        losses = {}
        if self.training:
            proposals, _, labels, box_targets = self.select_training_samples(proposals, targets)
        logits, deltas = self.box_predictor(self.box_head(self.box_roi_pool(features, proposals, image_shapes)))
        if self.training:
            losses["loss_classifier"], losses["loss_box_reg"] = fastrcnn_loss(logits, deltas, labels, box_targets)
        probs = [torch.softmax(logits, -1)]
        decoded = self._decode(self.box_coder, deltas, proposals)
        if not self.training:
            # refine only what the first head does not already call background (speed: ~1000 proposals a frame)
            flat = torch.cat(proposals)
            image_of = torch.repeat_interleave(torch.arange(len(proposals), device=flat.device),
                                               torch.tensor([len(q) for q in proposals], device=flat.device))
            keep = torch.where(1.0 - probs[0][:, 0] >= self.REFINE_FLOOR)[0]    # ascending: images stay in order
            probs, decoded, flat, image_of = [probs[0][keep]], decoded[keep], flat[keep], image_of[keep]
            proposals = [flat[image_of == i] for i in range(len(proposals))]
        for k, (head, predictor) in enumerate(zip(self.stage_heads, self.stage_predictors)):
            boxes = self._best_class_boxes(decoded, probs[-1], proposals, image_shapes)
            if self.training:
                boxes, labels, box_targets = self._stage_samples(k, boxes, targets)
            logits, deltas = predictor(head(self.box_roi_pool(features, boxes, image_shapes)))
            if self.training:
                cls, reg = fastrcnn_loss(logits, deltas, labels, box_targets)
                losses[f"loss_classifier_{k + 2}"] = cls * self.stage_loss_weights[k]
                losses[f"loss_box_reg_{k + 2}"] = reg * self.stage_loss_weights[k]
            probs.append(torch.softmax(logits, -1))
            decoded = self._decode(self.stage_coders[k], deltas, boxes)
            proposals = boxes
        if self.training:
            return [], losses
        # the later stages score boxes the earlier ones placed: their mean is the ensemble Cascade R-CNN uses
        n = [p.shape[0] for p in proposals]
        score = torch.stack(probs).mean(0)
        boxes, scores, labels = self.final_step(decoded, score, n, image_shapes)
        return [{"boxes": b, "scores": s, "labels": lab} for b, s, lab in zip(boxes, scores, labels)], {}

    @staticmethod
    def _decode(coder, deltas, boxes) -> torch.Tensor:
        """P × classes × 4 boxes; torchvision leaves them flat when no box is left (a blank frame)."""
        return coder.decode(deltas, boxes).reshape(deltas.shape[0], deltas.shape[1] // 4, 4)

    @staticmethod
    def _best_class_boxes(decoded, probs, proposals, image_shapes) -> list[torch.Tensor]:
        """Each proposal's box of its most likely stalk class, clipped, detached, split per image."""
        boxes = most_likely_lean(decoded, probs)[0].detach()
        return [box_ops.clip_boxes_to_image(b, shape)
                for b, shape in zip(boxes.split([p.shape[0] for p in proposals], 0), image_shapes)]

    def _stage_samples(self, k: int, boxes, targets):
        # torchvision's sampling with this stage's matcher and box coder in place of the first head's
        saved = self.proposal_matcher, self.box_coder
        self.proposal_matcher, self.box_coder = self.stage_matchers[k], self.stage_coders[k]
        try:
            boxes, _, labels, box_targets = self.select_training_samples(boxes, targets)
        finally:
            self.proposal_matcher, self.box_coder = saved
        return boxes, labels, box_targets

    def init_stages_from_first(self) -> None:
        """Start every refinement stage as a copy of the first box head (fine-tuning a detector
        trained without them: the stages then begin by repeating its regression, at their finer scale)."""
        for head, predictor in zip(self.stage_heads, self.stage_predictors):
            head.load_state_dict(self.box_head.state_dict())
            predictor.load_state_dict(self.box_predictor.state_dict())


def build_detector(config: dict | None = None, pretrained_backbone: bool = True) -> FasterRCNN:
    """Faster R-CNN for stalks from DETECTOR_DEFAULTS updated by ``config``.

    Classes: 0 background, 1 stalk; with ``lean_classes`` 1 upright, 2 down-right, 3 down-left
    (see :class:`LeanRoIHeads`). ``pretrained_backbone`` loads the ImageNet weights into the
    backbone (for training); a model whose weights come from a phenocli weights file is built without.
    """
    c = resolve_config(DETECTOR_DEFAULTS, config, "detector")
    if not 0.0 < float(c["box_bg_iou_thresh"]) <= float(c["box_fg_iou_thresh"]) <= 1.0:
        raise ValueError(f"box_bg_iou_thresh ({c['box_bg_iou_thresh']}) and box_fg_iou_thresh "
                         f"({c['box_fg_iou_thresh']}) must satisfy 0 < bg <= fg <= 1")
    if float(c["box_fg_margin"]) and not c["lean_classes"]:
        raise ValueError("box_fg_margin needs lean_classes")
    body = build_backbone(pretrained=pretrained_backbone, frozen_bn=bool(c["frozen_bn"]),
                          frozen_blocks=int(c["frozen_blocks"]))
    backbone = BackboneWithFPN(body, int(c["fpn_channels"]), c["fpn_strides"])
    sizes = tuple(tuple(int(s) for s in level) for level in c["anchor_sizes"])
    n_levels = len(backbone.strides) + 1
    if len(sizes) != n_levels:
        raise ValueError(f"anchor_sizes needs one entry per FPN level ({n_levels}), got {len(sizes)}")
    ratios = (tuple(float(r) for r in c["aspect_ratios"]),) * n_levels
    anchors = AnchorGenerator(sizes=sizes, aspect_ratios=ratios)
    res = int(c["roi_output_size"])
    rep = int(c["representation_size"])
    lean = bool(c["lean_classes"])
    model = FasterRCNN(
        backbone,
        num_classes=None,
        **transform_and_rpn_kwargs(c, anchors),
        rpn_nms_thresh=float(c["rpn_nms_thresh"]),
        box_roi_pool=MultiScaleRoIAlign(featmap_names=[str(i) for i in range(len(backbone.strides))], output_size=res,
                                        sampling_ratio=2),
        box_head=TwoMLPHead(backbone.out_channels * res * res, rep),
        box_predictor=FastRCNNPredictor(rep, 4 if lean else 2),
        box_nms_thresh=float(c["box_nms_thresh"]),
        box_score_thresh=float(c["box_score_thresh"]),
        box_detections_per_img=int(c["box_detections_per_img"]),
        box_fg_iou_thresh=float(c["box_fg_iou_thresh"]),
        box_bg_iou_thresh=float(c["box_bg_iou_thresh"]),
    )
    if lean:
        # same heads, same parameters; only the final step differs, so the class is swapped in place
        model.roi_heads.__class__ = LeanRoIHeads
        model.roi_heads.band_thresh = float(c["band_nms_thresh"])
        model.roi_heads.band_fraction = float(c["band_fraction"])
        model.roi_heads.fg_margin = float(c["box_fg_margin"])
    stages = [float(v) for v in c["cascade_fg_iou"]]
    if stages:
        if not lean:
            raise ValueError("cascade_fg_iou needs lean_classes")
        if len(stages) > min(len(c["cascade_box_weights"]), len(c["cascade_loss_weights"])):
            raise ValueError("cascade_box_weights and cascade_loss_weights need an entry per cascade stage")
        h = model.roi_heads
        h.__class__ = CascadeRoIHeads
        h.stage_heads = nn.ModuleList(TwoMLPHead(backbone.out_channels * res * res, rep) for _ in stages)
        h.stage_predictors = nn.ModuleList(FastRCNNPredictor(rep, 4) for _ in stages)
        h.stage_matchers = [det_utils.Matcher(t, t, allow_low_quality_matches=False) for t in stages]
        h.stage_coders = [det_utils.BoxCoder(tuple(float(v) for v in w))
                          for w in c["cascade_box_weights"][: len(stages)]]
        h.stage_loss_weights = [float(v) for v in c["cascade_loss_weights"][: len(stages)]]
    return model


def _device(model: nn.Module) -> torch.device:
    try:
        return next(model.parameters()).device
    except StopIteration:
        return torch.device("cpu")


def to_tensor(image_bgr_uint8: np.ndarray, device: torch.device | str = "cpu") -> torch.Tensor:
    """BGR uint8 H×W×3 -> RGB float 3×H×W on 0..1 (torchvision detection's input)."""
    img = np.asarray(image_bgr_uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected a BGR uint8 image H×W×3, got {img.dtype} {img.shape}")
    rgb = np.ascontiguousarray(img[:, :, ::-1])
    return torch.from_numpy(rgb).to(device).permute(2, 0, 1).to(torch.float32).div_(255.0)


def rotate_cw(image: np.ndarray) -> np.ndarray:
    """The image turned 90° clockwise: pixel (x, y) of an H-row image goes to (H − 1 − y, x)."""
    return np.ascontiguousarray(np.rot90(image, k=-1))


def unrotate_boxes(boxes: np.ndarray, height: int) -> np.ndarray:
    """Boxes (x1, y1, x2, y2, …) found in :func:`rotate_cw` of an image with ``height`` rows, in the original.

    In continuous pixel-edge coordinates the clockwise turn maps (x, y) to (H − y, x), so its
    inverse maps (x', y') to (y', H − x'): x1 = y1', x2 = y2', y1 = H − x2', y2 = H − x1'.
    Extra columns (score) pass through.
    """
    b = np.asarray(boxes, dtype=np.float64)
    if b.size == 0:
        return np.zeros((0, b.shape[-1] if b.ndim == 2 else 4))
    b = b.reshape(-1, b.shape[-1])
    out = b.copy()
    out[:, 0] = b[:, 1]
    out[:, 2] = b[:, 3]
    out[:, 1] = height - b[:, 2]
    out[:, 3] = height - b[:, 0]
    return out


def one_pass(model: nn.Module, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes N×4 px, scores N, leans N) of one forward pass (no grad; the caller sets eval mode)."""
    with torch.no_grad():
        out = model([to_tensor(img, _device(model))])[0]
    boxes = out["boxes"].detach().to("cpu", torch.float64).numpy().reshape(-1, 4)
    scores = out["scores"].detach().to("cpu", torch.float64).numpy().reshape(-1)
    labels = out["labels"].detach().to("cpu").numpy().reshape(-1)
    lean_heads = isinstance(getattr(model, "roi_heads", None), LeanRoIHeads)
    leans = np.array([LEAN_OF_LABEL[int(v)] if lean_heads else 0 for v in labels], np.int64)
    return boxes, scores, leans


def final_nms(model: nn.Module, boxes: np.ndarray, scores: np.ndarray, leans: np.ndarray) -> np.ndarray:
    """Indices kept by the model's own final NMS: band NMS for a lean-class detector, else box NMS."""
    heads = model.roi_heads
    if isinstance(heads, LeanRoIHeads):
        return band_nms(boxes, scores, leans, heads.band_thresh, heads.band_fraction)
    if not len(boxes):
        return np.zeros(0, np.int64)
    return box_ops.nms(torch.from_numpy(boxes).float(), torch.from_numpy(scores).float(),
                       float(heads.nms_thresh)).numpy()


@contextmanager
def final_nms_off(model: nn.Module, score_floor: float) -> Iterator[None]:
    """Within the block the model returns its raw candidates: every box scoring at least
    ``score_floor``, up to 1000 per image, its final NMS off (band NMS for a lean-class detector,
    whose boxes of one lean that nearly coincide are still merged; box NMS otherwise). The model's
    own settings are restored on leaving, also after an error. For tuning and diagnostics."""
    heads = model.roi_heads
    lean = isinstance(heads, LeanRoIHeads)
    saved = (heads.score_thresh, heads.nms_thresh, heads.detections_per_img, heads.band_thresh if lean else None)
    heads.score_thresh, heads.detections_per_img = float(score_floor), 1000
    if lean:
        heads.band_thresh = 1.0      # band IoU never exceeds 1
    else:
        heads.nms_thresh = 1.01
    try:
        yield
    finally:
        heads.score_thresh, heads.nms_thresh, heads.detections_per_img = saved[:3]
        if lean:
            heads.band_thresh = saved[3]


@contextmanager
def score_threshold(model: nn.Module, min_score: float | None) -> Iterator[None]:
    """Within the block the detector keeps boxes scoring at least ``min_score`` (None or 0: the
    weights' own threshold, chosen with them on tuning rows). Restored on leaving, also after an error."""
    if not min_score:
        yield
        return
    heads = model.roi_heads
    saved = heads.score_thresh
    heads.score_thresh = float(min_score)
    try:
        yield
    finally:
        heads.score_thresh = saved


@contextmanager
def proposals_limited(model: nn.Module, proposals: int | None) -> Iterator[None]:
    """Within the block the detector scores at most ``proposals`` region proposals per image at
    inference (its RPN's best after NMS; None or 0: the weights' own ``rpn_post_nms_top_n_test``).
    The model's own setting is restored on leaving, also after an error."""
    if not proposals:
        yield
        return
    counts = model.rpn._post_nms_top_n
    saved = counts["testing"]
    counts["testing"] = int(proposals)
    try:
        yield
    finally:
        counts["testing"] = saved


def scaled_max_size(min_size: int, max_size: int, image_size: int) -> int:
    """The longer-side cap, px, for shorter side ``image_size`` that keeps ``max_size``'s ratio to
    ``min_size`` (never below ``image_size``), so a frame resized to the new size is not capped back."""
    return max(int(image_size), int(round(max_size * int(image_size) / min_size)))


@contextmanager
def resized_input(model: nn.Module, image_size: int | None) -> Iterator[None]:
    """Within the block the detector resizes each image to shorter side ``image_size`` px inside
    (None or 0: the weights' own ``min_size``), its longer-side cap scaled by the same factor so a
    frame is not capped back. The model's own sizes are restored on leaving, also after an error."""
    if not image_size:
        yield
        return
    t = model.transform
    saved = (t.min_size, t.max_size)
    t.min_size = (int(image_size),)
    t.max_size = scaled_max_size(saved[0][0], saved[1], image_size)
    try:
        yield
    finally:
        t.min_size, t.max_size = saved


def mirrored_pass(model: nn.Module, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`one_pass` on the left–right mirror of ``img``, its boxes and leans mapped back to ``img``."""
    from . import tta
    boxes, scores, leans = one_pass(model, np.ascontiguousarray(img[:, ::-1]))
    boxes, leans = tta.unmirror(boxes, leans, img.shape[1])
    return boxes, scores, leans


def detect_mirrored(model: nn.Module, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes, scores, leans) of the image and its mirror fused (:mod:`phenocli.models.tta`), then
    the model's score threshold and final NMS. Each pass keeps boxes down to ``tta.SCORE_FLOOR``."""
    from . import tta
    heads = model.roi_heads
    own = float(heads.score_thresh)
    heads.score_thresh = min(own, tta.SCORE_FLOOR)
    try:
        a = one_pass(model, img)
        b = mirrored_pass(model, img)
    finally:
        heads.score_thresh = own
    boxes, scores, leans = tta.fuse_passes(a, b)
    k = np.flatnonzero(scores >= own)
    boxes, scores, leans = boxes[k], scores[k], leans[k]
    keep = final_nms(model, boxes, scores, leans)[: int(heads.detections_per_img)]
    return boxes[keep], scores[keep], leans[keep]


def detect(model: nn.Module, image_bgr_uint8: np.ndarray, rotate90: bool = False, with_lean: bool = False,
           mirror: bool = False, proposals: int | None = None, image_size: int | None = None,
           min_score: float | None = None) -> list[tuple]:
    """Stalk boxes ``(x1, y1, x2, y2, score)`` in the image's pixels, best first; with ``with_lean``
    ``(x1, y1, x2, y2, score, lean)``, lean as in :mod:`phenocli.models.lean` (0 upright, +1
    down-right, −1 down-left; always 0 for a detector without lean classes).

    Runs in eval mode under torch.no_grad on the model's device. With ``rotate90`` the image is
    turned 90° clockwise before detection (the paper's option, for detectors trained that way) and
    the boxes mapped back to the image as given (a turn swaps the diagonals, so leans flip sign).
    With ``mirror`` it also detects on the mirrored image and fuses the two (:func:`detect_mirrored`).
    ``proposals`` caps the region proposals scored per image (:func:`proposals_limited`);
    ``image_size`` overrides the shorter side it resizes images to inside (:func:`resized_input`);
    ``min_score`` the score a box needs (:func:`score_threshold`).
    """
    img = np.asarray(image_bgr_uint8)
    height = img.shape[0]
    if rotate90:
        img = rotate_cw(img)
    model.eval()
    with proposals_limited(model, proposals), resized_input(model, image_size), score_threshold(model, min_score):
        boxes, scores, leans = detect_mirrored(model, img) if mirror else one_pass(model, img)
    rows = np.concatenate([boxes, scores.reshape(-1, 1), leans.reshape(-1, 1).astype(np.float64)], axis=1)
    if rotate90:
        rows = unrotate_boxes(rows, height)
        rows[:, 5] = -rows[:, 5]
    rows = rows[np.argsort(-rows[:, 4], kind="stable")]
    if not with_lean:
        return [tuple(float(v) for v in r[:5]) for r in rows]
    return [tuple(float(v) for v in r[:5]) + (int(r[5]),) for r in rows]
