"""The stalk segmenter: a fully convolutional net marking stalk pixels in one box crop ("snip").

As in the StalkNet paper, each detected box is cut out and segmented on its own. The network is
EfficientNet-Lite0 with a light FPN / U-Net-style decoder: 1×1 laterals on the stride-32, 16, 8,
4 and 2 maps, fused top-down (sum) with bilinear upsampling and a 3×3 conv (GroupNorm, ReLU) at
each level, narrowing from 96 channels at stride 32 to 24 at stride 2, then a 1-channel logit at
stride 2 upsampled bilinearly to the input. GroupNorm, not BatchNorm: it does not depend on the
batch, which is one snip or a few. A snip of any size is
padded (edge-replicated) to a multiple of 32 inside ``forward`` and the logits cropped back, so
the output is exactly the input's height and width.

``forward`` takes RGB float N×3×H×W on 0..1, as the detector does; :func:`segment` takes one
BGR uint8 snip and gives a bool mask.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .backbone import LEVEL_CHANNELS, build_backbone
from .detector import _device, resolve_config, to_tensor

SEGMENTER_DEFAULTS: dict = {
    "decoder_strides": [32, 16, 8, 4, 2],       # backbone levels fused, coarse to fine (must start at 32; the finest is the logits' stride)
    "decoder_channels": [96, 64, 48, 32, 24],   # decoder width at each of those levels (narrow where maps are large: CPU time)
    "frozen_bn": True,                  # backbone batch-norm keeps ImageNet statistics (snips differ in size: batches are small)
    "frozen_blocks": 0,                 # stem and first N blocks not trained (0: fine-tune all: stalk edges need the fine layers)
}

MULTIPLE = 32   # the backbone's total stride: inputs are padded to a multiple of it
MAX_SNIP_SIDE = 1024   # px: native-size snips longer than this are scaled down (memory)


def snip_scale(h: int, w: int, height: int | None = None, max_width: int | None = None,
               max_side: int = MAX_SNIP_SIDE) -> float:
    """The factor a snip of h×w px is resized by for the segmenter, in training and at run time alike.

    ``height`` None (the default): the snip's own size (1.0), unless its longer side exceeds
    ``max_side``. ``height`` given (``phenocli train segmenter --image-size``): ``height`` rows, or
    fewer when it would then be wider than ``max_width`` (default 2·height).
    """
    if height:
        return min(height / h, (max_width or 2 * height) / w)
    return min(1.0, max_side / max(h, w))


def snip_size_of(meta: dict) -> dict:
    """How the weights' training resized snips, from their meta: {height, max_width, max_side, pad}
    (height None: each snip at its own size; files from before these were recorded: the defaults)."""
    st = (meta or {}).get("settings") or {}
    return {"height": st.get("snip_height"), "max_width": st.get("snip_max_width"),
            "max_side": int(st.get("snip_max_side") or MAX_SNIP_SIDE), "pad": st.get("snip_pad")}


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c), c)


class StalkSegmenter(nn.Module):
    def __init__(self, config: dict | None = None, pretrained_backbone: bool = True):
        super().__init__()
        c = resolve_config(SEGMENTER_DEFAULTS, config, "segmenter")
        self.config = c
        strides = [int(s) for s in c["decoder_strides"]]
        if not strides or strides[0] != 32 or any(s not in LEVEL_CHANNELS for s in strides) \
                or strides != sorted(strides, reverse=True) or len(set(strides)) != len(strides):
            raise ValueError(f"decoder_strides must be distinct strides from {list(LEVEL_CHANNELS)[::-1]}, "
                             f"coarse to fine, starting at 32; got {c['decoder_strides']}")
        self.strides = strides
        chs = c["decoder_channels"]
        chs = [int(chs)] * len(strides) if isinstance(chs, (int, float)) else [int(v) for v in chs]
        if len(chs) != len(strides) or min(chs) < 1:
            raise ValueError(f"decoder_channels needs one positive width per decoder stride {strides}, got {c['decoder_channels']}")
        self.backbone = build_backbone(pretrained=pretrained_backbone, frozen_bn=bool(c["frozen_bn"]),
                                       frozen_blocks=int(c["frozen_blocks"]))
        # level i: 1x1 lateral to chs[i], plus the coarser level upsampled; a 3x3 conv then maps it to
        # the next finer level's width (the finest keeps its own), ready to add to that lateral
        outs = chs[1:] + chs[-1:]
        self.lateral = nn.ModuleDict({str(s): nn.Conv2d(LEVEL_CHANNELS[s], ch, 1) for s, ch in zip(strides, chs)})
        self.refine = nn.ModuleDict({
            str(s): nn.Sequential(nn.Conv2d(ch, out, 3, padding=1, bias=False), _gn(out), nn.ReLU(inplace=True))
            for s, ch, out in zip(strides, chs, outs)})
        self.head = nn.Conv2d(outs[-1], 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """RGB float N×3×H×W on 0..1 -> stalk logits N×1×H×W."""
        h, w = x.shape[-2:]
        ph, pw = (-h) % MULTIPLE, (-w) % MULTIPLE
        z = (x * 255.0 - 127.0) / 128.0
        if ph or pw:
            z = F.pad(z, (0, pw, 0, ph), mode="replicate")
        levels = self.backbone.forward_levels(z)
        p = None
        for s in self.strides:
            lat = self.lateral[str(s)](levels[s])
            if p is not None:
                lat = lat + F.interpolate(p, size=lat.shape[-2:], mode="bilinear", align_corners=False)
            p = self.refine[str(s)](lat)
        logits = F.interpolate(self.head(p), size=z.shape[-2:], mode="bilinear", align_corners=False)
        return logits[..., :h, :w]


def build_segmenter(config: dict | None = None, pretrained_backbone: bool = True) -> StalkSegmenter:
    """The stalk segmenter from SEGMENTER_DEFAULTS updated by ``config`` (unknown keys: ValueError)."""
    return StalkSegmenter(config, pretrained_backbone=pretrained_backbone)


def segment(model: nn.Module, snip_bgr_uint8: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Bool H×W mask of stalk pixels (probability above ``threshold``) for one BGR uint8 snip.

    The snip is resized as the weights' training resized its snips (``model.snip_size``, set from
    the file by :func:`phenocli.models.weights.load_weights`: its own size up to ``MAX_SNIP_SIDE``,
    or ``--image-size`` rows) and the probabilities are resized back, so the mask is the snip's size.
    Runs in eval mode under torch.no_grad on the model's device. An empty snip gives an empty mask.
    """
    snip = np.asarray(snip_bgr_uint8)
    if snip.shape[0] == 0 or snip.shape[1] == 0:
        return np.zeros(snip.shape[:2], dtype=bool)
    h, w = snip.shape[:2]
    size = getattr(model, "snip_size", None) or {}
    s = snip_scale(h, w, size.get("height"), size.get("max_width"), size.get("max_side", MAX_SNIP_SIDE))
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    if (nh, nw) != (h, w):
        snip = cv2.resize(snip, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    model.eval()
    with torch.no_grad():
        logits = model(to_tensor(snip, _device(model))[None])[:, :1].float()
        if (nh, nw) != (h, w):
            logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
        prob = torch.sigmoid(logits[0, 0])
    return (prob > threshold).cpu().numpy()
