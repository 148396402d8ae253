"""The training loop and the validation figures, in the spirit of torchvision's detection references.

* :func:`train_one_epoch`: one pass over a loader with a tqdm bar of the running loss, gradient
  clipping, an optional GradScaler (mixed precision on CUDA) and a linear warm-up of the learning
  rate over the first epoch (from 1/1000 of it, as the references do).
* :func:`evaluate_detector`: precision, recall and F1 at a score threshold and AP at IoU 0.5 (all-
  point interpolation, as PASCAL VOC since 2010 and COCO's AP50 up to its 101-point sampling).
* :func:`evaluate_segmenter`: pixel precision, recall, F1 and IoU over all snips together.

The metrics are small pure functions on numpy arrays (:func:`box_iou`, :func:`match_boxes`,
:func:`average_precision`, :func:`precision_recall_f1`, :func:`pixel_counts`,
:func:`pixel_metrics`) so they can be checked by hand. Conventions: boxes are x1 y1 x2 y2 pixel
edges, area (x2 − x1)·(y2 − y1); a ratio whose denominator is 0 is 1.0 when there was nothing to
find and nothing was found, else 0.0; AP is NaN when there is no ground truth at all.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ..metrics import (_ratio, average_precision, box_iou, detection_metrics, match_boxes,  # noqa: F401
                       pixel_counts, pixel_metrics, precision_recall_f1)

from ..errors import PhenoError
from .datasets import resize_snip

# ----------------------------------------------------------------------------------------------
# metrics


# ----------------------------------------------------------------------------------------------
# training


def _to_device(images, targets, device):
    if isinstance(images, torch.Tensor):
        images = images.to(device, non_blocking=True)
    else:
        images = [im.to(device, non_blocking=True) for im in images]
    if isinstance(targets, dict):
        targets = {k: v.to(device, non_blocking=True) for k, v in targets.items()}
    else:
        targets = [{k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in t.items()}
                   for t in targets]
    return images, targets


def segmentation_loss(logits: torch.Tensor, targets: dict) -> dict:
    """Binary cross-entropy plus soft Dice over the valid (not padding) pixels.

    ``targets``: ``mask`` B×1×H×W (0/1) and ``valid`` B×1×H×W (0/1). Dice counters the imbalance
    between the stalk and its background; cross-entropy keeps the edges sharp.
    """
    mask, valid = targets["mask"].float(), targets["valid"].float()
    logits = logits.float()
    bce = F.binary_cross_entropy_with_logits(logits, mask, reduction="none")
    n = valid.sum().clamp(min=1.0)
    prob = torch.sigmoid(logits) * valid
    inter = (prob * mask).sum()
    dice = 1.0 - (2.0 * inter + 1.0) / (prob.sum() + (mask * valid).sum() + 1.0)
    return {"loss_bce": (bce * valid).sum() / n, "loss_dice": dice}


def train_one_epoch(model, optimizer, loader, device, epoch: int, scaler=None, progress: bool = True, *,
                    loss_fn=None, max_norm: float = 10.0, warmup_iters: int = 1000,
                    warmup_factor: float = 1e-3) -> dict:
    """Train for one epoch; returns the mean of every loss term, their sum ``loss`` and the last ``lr``.

    ``loader`` yields (images, targets). Without ``loss_fn`` the model computes its own losses
    (torchvision detection models: ``model(images, targets)`` returns a dict of losses); with it,
    the losses are ``loss_fn(model(images), targets)``. In ``epoch`` 0 the learning rate climbs
    linearly from ``warmup_factor`` of its value over min(``warmup_iters``, batches − 1) steps.
    Gradients are clipped to norm ``max_norm`` (None: not clipped). A loss that is not finite stops
    training with a PhenoError (usually a learning rate that is too high).
    """
    device = torch.device(device)
    model.train()
    warmup = None
    n_batches = len(loader)
    if epoch == 0 and warmup_iters > 0 and n_batches > 1:
        warmup = torch.optim.lr_scheduler.LinearLR(optimizer, start_factor=warmup_factor,
                                                   total_iters=min(warmup_iters, n_batches - 1))
    sums: dict[str, float] = defaultdict(float)
    n = 0
    params = [p for g in optimizer.param_groups for p in g["params"]]
    bar = tqdm(loader, desc=f"epoch {epoch + 1}", unit="batch", disable=not progress, leave=False, dynamic_ncols=True)
    for step, (images, targets) in enumerate(bar):
        images, targets = _to_device(images, targets, device)
        with torch.autocast(device_type=device.type, enabled=scaler is not None):
            losses = model(images, targets) if loss_fn is None else loss_fn(model(images), targets)
            loss = sum(losses.values())
        if not torch.isfinite(loss):
            terms = ", ".join(f"{k} {float(v):.4g}" for k, v in losses.items())
            raise PhenoError(None, f"training diverged: loss is {float(loss)} at epoch {epoch + 1}, batch {step + 1} "
                                   f"({terms}); try a lower learning rate")
        optimizer.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(loss).backward()
            if max_norm:
                scaler.unscale_(optimizer)
                torch.nn.utils.clip_grad_norm_(params, max_norm)
            scaler.step(optimizer)
            scaler.update()
        else:
            loss.backward()
            if max_norm:
                torch.nn.utils.clip_grad_norm_(params, max_norm)
            optimizer.step()
        if warmup is not None:
            warmup.step()
        n += 1
        sums["loss"] += float(loss.detach())
        for k, v in losses.items():
            sums[k] += float(v.detach())
        bar.set_postfix(loss=f"{sums['loss'] / n:.4f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
    bar.close()
    out = {k: v / max(n, 1) for k, v in sums.items()}
    out["lr"] = float(optimizer.param_groups[0]["lr"])
    out["batches"] = n
    return out


# ----------------------------------------------------------------------------------------------
# evaluation


def image_tensor(image: np.ndarray) -> torch.Tensor:
    """uint8 H×W×3 RGB to float 3×H×W on 0..1."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


def _as_sample(s):
    return s.load(masks=False) if hasattr(s, "load") else s


@torch.inference_mode()
def predict_boxes(model, image: np.ndarray, device) -> tuple[np.ndarray, np.ndarray]:
    """The detector's boxes (N×4) and scores (N) on one uint8 RGB image: every class but background
    is a stalk (a lean-class detector has three)."""
    model.eval()
    out = model([image_tensor(image).to(device)])[0]
    keep = out["labels"] >= 1 if "labels" in out else slice(None)
    return out["boxes"][keep].float().cpu().numpy(), out["scores"][keep].float().cpu().numpy()


EVAL_SCORE_THRESH = 0.05   # boxes kept for AP (torchvision's and COCO's usual floor)


def evaluate_detector(model, samples, device, iou: float = 0.5, score_threshold: float | None = None,
                      progress: bool = False) -> dict:
    """Precision, recall, F1 and AP50 of ``model`` on ``samples`` (sample dicts, or records that
    load them), each image at its own size.

    P/R/F1 count the boxes scoring at least ``score_threshold`` (default: the model's own
    ``roi_heads.score_thresh``, what it reports at run time, else 0.5). AP needs the low-scoring
    boxes too, so a torchvision detector's score floor is lowered to 0.05 while evaluating.
    """
    was_training = model.training
    device = torch.device(device)
    heads = getattr(model, "roi_heads", None)
    own = getattr(heads, "score_thresh", None)
    if score_threshold is None:
        score_threshold = float(own) if own is not None else 0.5
    per_image = []
    try:
        if own is not None:
            heads.score_thresh = min(float(own), EVAL_SCORE_THRESH)
        for s in tqdm(samples, desc="validate", unit="image", disable=not progress, leave=False):
            s = _as_sample(s)
            boxes, scores = predict_boxes(model, s["image"], device)
            per_image.append((boxes, scores, s["boxes"]))
    finally:
        if own is not None:
            heads.score_thresh = own
        model.train(was_training)
    out = detection_metrics(per_image, iou, score_threshold)
    out["score_threshold"] = float(score_threshold)
    return out


SNIP_MULTIPLE = 32   # snip batches are padded to a multiple of the deepest stride


def pad_to(t: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Pad N×C×h×w to N×C×H×W at the bottom and right by repeating the edge."""
    if (t.shape[-2], t.shape[-1]) == (h, w):
        return t
    return F.pad(t, (0, w - t.shape[-1], 0, h - t.shape[-2]), mode="replicate")


def _round_up(v: int, m: int = SNIP_MULTIPLE) -> int:
    return -(-v // m) * m


@torch.inference_mode()
def predict_snip(model, image: np.ndarray, device, height: int | None = None,
                 max_width: int | None = None) -> np.ndarray:
    """The segmenter's logits for one snip (uint8 h×w×3 RGB), at the snip's own size (h×w float32):
    resized as in training (:func:`~phenocli.training.datasets.snip_scale`), padded to a multiple
    of 32, and the logits cropped and resized back."""
    model.eval()
    h, w = image.shape[:2]
    img, _ = resize_snip(image, None, height, max_width)
    t = image_tensor(img)[None]
    nh, nw = t.shape[-2:]
    t = pad_to(t, _round_up(nh), _round_up(nw)).to(device)
    logits = model(t)[:, :, :nh, :nw].float()
    if (nh, nw) != (h, w):
        logits = F.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
    return logits[0, 0].cpu().numpy()


def evaluate_segmenter(model, snips, device, height: int | None = None, max_width: int | None = None,
                       progress: bool = False) -> dict:
    """Pixel IoU, precision, recall and F1 of ``model`` over ``snips`` (dicts with ``image`` uint8
    h×w×3 and ``mask`` bool h×w, at their own size), all pixels pooled. Logits > 0 are the stalk
    (probability > 0.5, as ``phenocli.models.segmenter.segment``)."""
    was_training = model.training
    device = torch.device(device)
    tp = fp = fn = 0
    for s in tqdm(snips, desc="validate", unit="snip", disable=not progress, leave=False):
        pred = predict_snip(model, s["image"], device, height, max_width) > 0
        a, b, c = pixel_counts(pred, s["mask"])
        tp, fp, fn = tp + a, fp + b, fn + c
    model.train(was_training)
    out = pixel_metrics(tp, fp, fn)
    out["snips"] = len(snips)
    return out


def is_better(value: float, best: float | None) -> bool:
    """Whether a validation figure is as good as the best so far or better (NaN never is; any number
    beats None): on a tie the later epoch, trained longer, is kept."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return best is None
    return best is None or (isinstance(best, float) and math.isnan(best)) or value >= best
