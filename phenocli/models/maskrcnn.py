"""The stem Mask R-CNN: torchvision Mask R-CNN on EfficientNet-Lite0 with an FPN, one class (stem).

Used twice by ``phenocli stems``: on the image (method ``maskrcnn``) and, trained on images that
show only the duality-edge method's stem regions, as the cascade's filter of those regions
(method ``cascade``). :func:`stem_mask` returns the union of the instance masks, which is what the
pixel-level scores of the tomato paper compare.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import MultiScaleRoIAlign

from .backbone import build_backbone
from .detector import BackboneWithFPN, _device, resolve_config, to_tensor, transform_and_rpn_kwargs

MASKRCNN_DEFAULTS: dict = {
    "min_size": 480,                    # shorter side inside the model (640x480 images are not resized)
    "max_size": 640,
    "fpn_channels": 96,
    "anchor_sizes": [[32], [64], [128], [256]],   # per FPN level (strides 8, 16, 32, 64)
    "aspect_ratios": [0.25, 0.5, 1.0, 2.0, 4.0, 8.0],  # h/w: main stems are tall, laterals lean either way
    "rpn_pre_nms_top_n_train": 2000,
    "rpn_pre_nms_top_n_test": 1000,
    "rpn_post_nms_top_n_train": 1000,
    "rpn_post_nms_top_n_test": 500,
    "box_nms_thresh": 0.4,
    "box_score_thresh": 0.3,
    "box_detections_per_img": 50,
    "representation_size": 256,
    "mask_layers": [96, 96, 96, 96],    # mask head: four 3x3 convolutions (torchvision's are 256 wide)
    "image_mean": [127 / 255] * 3,
    "image_std": [128 / 255] * 3,
    "frozen_bn": True,
    "frozen_blocks": 3,
}


def build_stem_maskrcnn(config: dict | None = None, pretrained_backbone: bool = True) -> MaskRCNN:
    """Mask R-CNN for stems (classes: 0 background, 1 stem) from MASKRCNN_DEFAULTS updated by ``config``."""
    c = resolve_config(MASKRCNN_DEFAULTS, config, "stem Mask R-CNN")
    body = build_backbone(pretrained=pretrained_backbone, frozen_bn=bool(c["frozen_bn"]),
                          frozen_blocks=int(c["frozen_blocks"]))
    backbone = BackboneWithFPN(body, int(c["fpn_channels"]))
    n_levels = len(backbone.strides) + 1
    sizes = tuple(tuple(int(s) for s in level) for level in c["anchor_sizes"])
    if len(sizes) != n_levels:
        raise ValueError(f"anchor_sizes needs one entry per FPN level ({n_levels}), got {len(sizes)}")
    anchors = AnchorGenerator(sizes=sizes, aspect_ratios=(tuple(float(r) for r in c["aspect_ratios"]),) * n_levels)
    ch = backbone.out_channels
    rep = int(c["representation_size"])
    layers = [int(v) for v in c["mask_layers"]]
    return MaskRCNN(
        backbone,
        num_classes=None,
        **transform_and_rpn_kwargs(c, anchors),
        box_roi_pool=MultiScaleRoIAlign(featmap_names=["0", "1", "2"], output_size=7, sampling_ratio=2),
        box_head=TwoMLPHead(ch * 7 * 7, rep),
        box_predictor=FastRCNNPredictor(rep, 2),
        box_nms_thresh=float(c["box_nms_thresh"]),
        box_score_thresh=float(c["box_score_thresh"]),
        box_detections_per_img=int(c["box_detections_per_img"]),
        mask_roi_pool=MultiScaleRoIAlign(featmap_names=["0", "1", "2"], output_size=14, sampling_ratio=2),
        mask_head=MaskRCNNHeads(ch, layers, 1),
        mask_predictor=MaskRCNNPredictor(layers[-1], layers[-1], 2),
    )


def stem_instances(model: nn.Module, image_bgr_uint8: np.ndarray, score_threshold: float = 0.5,
                   mask_threshold: float = 0.5) -> list[tuple[np.ndarray, float]]:
    """(bool H×W mask, score) per stem instance scoring at least ``score_threshold``, best first."""
    model.eval()
    with torch.no_grad():
        out = model([to_tensor(image_bgr_uint8, _device(model))])[0]
    scores = out["scores"].detach().cpu().numpy()
    masks = out["masks"].detach().cpu().numpy()[:, 0] if len(scores) else np.zeros((0,) + image_bgr_uint8.shape[:2])
    keep = np.flatnonzero(scores >= score_threshold)
    return [(masks[i] > mask_threshold, float(scores[i])) for i in keep[np.argsort(-scores[keep], kind="stable")]]


def stem_mask(model: nn.Module, image_bgr_uint8: np.ndarray, score_threshold: float = 0.5,
              mask_threshold: float = 0.5) -> np.ndarray:
    """Bool H×W: the union of the stem instances' masks (the pixel-level prediction)."""
    out = np.zeros(np.asarray(image_bgr_uint8).shape[:2], bool)
    for m, _ in stem_instances(model, image_bgr_uint8, score_threshold, mask_threshold):
        out |= m
    return out
