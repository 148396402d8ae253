"""Train the stalk detector and the stalk segmenter on your own labels.

::

    python -m phenocli.training.train detector --data LABELS --out weights/stalk_detector.pt --epochs 20
    python -m phenocli.training.train segmenter --data LABELS --out weights/stalk_segmenter.pt --epochs 30
    ... --resume weights/stalk_detector.pt.ckpt --epochs 30      # continue (or extend) a run

``LABELS`` is anything :func:`phenocli.training.datasets.find_records` reads (COCO, LabelMe, mask
PNGs; several folders are combined). Images are split into training and validation by a hash of
their names (``val_fraction``, ``seed``), so the split is the same on every run and adding images
never moves old ones across. After every epoch the validation figures are printed, a checkpoint
``OUT.ckpt`` is written (model, optimiser, schedule, epoch, best figure, best weights) from which
``resume`` continues exactly, and the best model so far is written to ``OUT`` with
:func:`phenocli.models.weights.save_weights`, its meta recording the command line, the data, the
image counts, the epochs and the validation figures. ``keep="last"`` (``--keep last``) writes the
latest epoch's model instead: when validation figures of the last epochs differ by less than
their noise, the end of the learning-rate schedule is the better pick.

Choices:

* **Detector**: SGD, momentum 0.9, weight decay 1e-4, lr 0.0025 per image in the batch (0.01 at
  the default batch of 4): torchvision's own Faster R-CNN recipe, scaled to the batch; Adam-type
  optimisers are less stable on the region-proposal losses. Best epoch by AP50.
* **Segmenter**: AdamW, lr 3e-4, weight decay 1e-4: a pretrained encoder with a freshly initialised
  decoder fine-tunes fastest and with the least tuning on a few hundred snips. Best epoch by IoU.
  Snips are cut from the ground-truth boxes grown by ``pad`` px (boxes jittered by up to 10 % per
  edge while training, since at run time the boxes come from the detector), each with its own
  object's mask. They keep their own size by default, as ``phenocli.models.segmenter.segment``
  sees them at run time (no resize: a stalk's width in pixels is what is measured later); batches
  of different sizes are padded to a common one and the padding is left out of the loss (binary
  cross-entropy + Dice). ``image_size=H`` resizes every snip to H rows instead (aspect kept); the
  run-time code must then do the same (the weights' meta says ``snip_height``).
* **Scale jitter**: snips are rescaled by 0.8–1.25. The detector resizes every image itself to its
  ``min_size``, which would undo a resize done beforehand, so its jitter (0.7–1.3) is done by
  letting its transform draw the size while training (torchvision's multi-scale training).
* **Schedule**: cosine from lr to lr/100 over ``epochs`` (stepped per epoch) after a linear warm-up
  over the first epoch. Resuming with a larger ``epochs`` stretches the cosine to the new end.
* **Reproducible**: augmentations and batch order are seeded by (seed, epoch), and torch's own
  generator is reseeded every epoch, so a resumed run follows the same path as an unbroken one.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import math
import os
import re
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..atomic import atomic_write
from ..errors import PhenoError
from . import engine
from .datasets import (MAX_SNIP_SIDE, DetectionDataset, SnipDataset, check_records, detection_collate, find_records,
                       snip_collate, snips_of, split)
from .transforms import FieldAugment, SnipAugment

CHECKPOINT_VERSION = 1
DEFAULT_EPOCHS = {"detector": 20, "segmenter": 30}


# ----------------------------------------------------------------------------------------------
# the models (phenocli.models): looked up when needed; tests put stand-ins here

def _build_model(kind: str, config, pretrained: bool):
    if kind == "detector":
        from ..models.detector import build_detector
        return build_detector(config, pretrained_backbone=pretrained)
    from ..models.segmenter import build_segmenter
    return build_segmenter(config, pretrained_backbone=pretrained)


def _detector_defaults() -> dict:
    try:
        from ..models.detector import DETECTOR_DEFAULTS
        return DETECTOR_DEFAULTS
    except ImportError:
        return {"min_size": 480, "max_size": 640}


def _save_weights(path, model, kind: str, config, meta: dict) -> str:
    from ..models.weights import save_weights
    return save_weights(path, model, kind, config, meta)


# ----------------------------------------------------------------------------------------------
# helpers

def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """'auto' → cuda when torch sees a GPU, else cpu. PhenoError for cuda without a GPU."""
    name = str(device)
    if name != "auto" and not re.fullmatch(r"cpu|cuda(:\d+)?", name):
        raise PhenoError(None, f"unknown device '{name}': use auto, cpu or cuda")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PhenoError(None, f"device '{name}' asked for, but torch sees no CUDA GPU (use --device cpu or auto)")
    try:
        return torch.device(name)
    except RuntimeError:
        raise PhenoError(None, f"unknown device '{name}': use auto, cpu or cuda") from None


def cosine_factor(epoch: int, epochs: int, final: float = 0.01) -> float:
    """The learning-rate factor of epoch ``epoch`` (0-based) of ``epochs``: 1 → ``final``, cosine."""
    t = min(epoch, max(epochs - 1, 1)) / max(epochs - 1, 1)
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * t))


def _plain(x):
    """JSON-safe copy of metrics and settings (numpy scalars, tuples, paths, NaN → None)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return None if math.isnan(float(x)) else float(x)
    if isinstance(x, (Path, str)):
        return str(x)   # also str subclasses such as torch.__version__, which weights-only loading refuses
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


def _fmt(metrics: dict, keys) -> str:
    return "  ".join(f"{k} {metrics[k]:.3f}" if isinstance(metrics.get(k), float) and not math.isnan(metrics[k])
                     else f"{k} -" for k in keys)


def _state_cpu(model) -> dict:
    return {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}


def _save_checkpoint(path: Path, obj: dict) -> None:
    atomic_write(path, lambda fh: torch.save(obj, fh))


def _load_checkpoint(path: Path, kind: str) -> dict:
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "checkpoint to resume from does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        from ..models.weights import _load_problem
        raise PhenoError(path, f"cannot read the checkpoint: {_load_problem(exc)}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != "phenocli-train-checkpoint":
        raise PhenoError(path, "not a phenocli training checkpoint")
    if ckpt.get("kind") != kind:
        raise PhenoError(path, f"is a {ckpt.get('kind')} checkpoint, not a {kind} one")
    return ckpt


def detector_config(config: dict | None, image_size: int | None) -> dict | None:
    """The detector config with ``image_size`` as its internal resize (shorter side ``min_size``;
    ``max_size`` keeps the default ratio to it unless the config sets it)."""
    if not image_size:
        return config
    from ..models.detector import scaled_max_size
    from ..stages.detect import IMAGE_SIZE_RANGE
    lo, hi = IMAGE_SIZE_RANGE
    if not isinstance(image_size, int) or isinstance(image_size, bool) or not lo <= image_size <= hi:
        raise PhenoError(None, f"image_size must be a whole number of px in {lo}..{hi}, got {image_size!r}")
    cfg = dict(config or {})
    d = _detector_defaults()
    cfg["min_size"] = int(image_size)
    if "max_size" not in (config or {}):
        cfg["max_size"] = scaled_max_size(d["min_size"], d["max_size"], image_size)
    return cfg


def _min_size(model) -> int | None:
    """The shorter side (px) a torchvision detector resizes its images to, or None."""
    size = getattr(getattr(model, "transform", None), "min_size", None)
    if isinstance(size, (tuple, list)):
        size = max(size) if size else None
    return int(size) if size else None


class MultiScale:
    """Scale jitter for a torchvision detector, whose own transform resizes every image to one size
    (so resizing the image beforehand would be undone): while training, the transform picks the
    shorter side from ``range`` × its size in steps of 16 px, the longer-side cap raised to match;
    :meth:`restore` puts the single size back for validation and run time."""

    def __init__(self, model, scale_range=(0.7, 1.3)):
        self.t = getattr(model, "transform", None)
        self.ok = self.t is not None and hasattr(self.t, "min_size") and hasattr(self.t, "max_size")
        if self.ok:
            self.sizes, self.max_size = tuple(self.t.min_size), self.t.max_size
            m = self.sizes[-1]
            lo, hi = int(round(m * scale_range[0])), int(round(m * scale_range[1]))
            self.train_sizes = tuple(sorted(set(range(lo, hi + 1, 16)) | {m}))
            self.train_max = int(round(self.max_size * scale_range[1]))

    def train(self) -> None:
        if self.ok:
            self.t.min_size, self.t.max_size = self.train_sizes, self.train_max

    def restore(self) -> None:
        if self.ok:
            self.t.min_size, self.t.max_size = self.sizes, self.max_size


# ----------------------------------------------------------------------------------------------
# the shared loop

def _read_init(path, kind: str) -> tuple[dict, dict, str]:
    """(config, state dict, sha256) of a phenocli weights file of ``kind`` to start training from."""
    from ..models.weights import read_weights, sha256_file
    obj = read_weights(path)
    if obj["kind"] != kind:
        raise PhenoError(path, f"--init needs {kind} weights, this file holds {obj['kind']} weights")
    return obj["config"], obj["state_dict"], sha256_file(path)


def _train(kind: str, data, out, *, epochs, batch_size, lr, device, resume, val_fraction, seed, config, image_size,
           progress, label, colour, tolerance, min_area, merge_gap, optimizer, weight_decay, workers, augment, amp,
           pretrained, pad, max_width, score_threshold, log, init=None, keep: str = "best",
           crowd: bool = False) -> dict:
    t_start = time.time()
    if keep not in ("best", "last"):
        raise PhenoError(None, f"keep must be 'best' or 'last', got {keep!r}")
    out = Path(out)
    ckpt_path = Path(str(out) + ".ckpt")
    dev = resolve_device(device)
    if epochs is None:   # the checkpoint's, or the default
        epochs = (_load_checkpoint(resume, kind)["epochs"] if resume is not None
                  else DEFAULT_EPOCHS[kind])
    if not isinstance(epochs, int) or isinstance(epochs, bool) or epochs < 1:
        raise PhenoError(None, f"epochs must be a whole number >= 1, got {epochs!r}")
    if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
        raise PhenoError(None, f"batch_size must be a whole number >= 1, got {batch_size!r}")
    # settings that would otherwise fail late (after the training) or train on nonsense
    if image_size is not None and not int(image_size) >= 16:
        raise PhenoError(None, f"image size must be at least 16 px, got {image_size!r}")
    if pad is not None and not int(pad) >= 0:
        raise PhenoError(None, f"pad must be >= 0 px, got {pad!r}")
    if weight_decay is not None and not float(weight_decay) >= 0:
        raise PhenoError(None, f"weight decay must be >= 0, got {weight_decay!r}")
    if config is not None and not isinstance(config, dict):
        raise PhenoError(None, f"--config must be a mapping of model settings, got {type(config).__name__}")
    if out.is_dir():
        raise PhenoError(out, "--out is a folder: give the weights file to write, e.g. weights/mine.pt")
    try:
        out.resolve().parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PhenoError(out, f"cannot create its folder: {exc.strerror or exc}") from None

    settings = {"seed": int(seed), "val_fraction": float(val_fraction), "config": config, "image_size": image_size,
                "label": label, "colour": None if colour is None else list(colour) if not isinstance(colour, str)
                else colour, "tolerance": tolerance, "min_area": min_area, "merge_gap": merge_gap,
                "batch_size": batch_size, "optimizer": optimizer, "lr": lr, "weight_decay": weight_decay,
                "augment": bool(augment), "amp": bool(amp), "pretrained_backbone": bool(pretrained), "pad": pad,
                "max_width": max_width, "score_threshold": score_threshold, "init": None,
                "crowd": bool(crowd)}
    if init is not None and resume is not None:
        raise PhenoError(None, "give --init (start from weights) or --resume (continue a run), not both")
    init_state = None
    if init is not None:
        init_config, init_state, init_sha = _read_init(init, kind)
        # the file's architecture, with this call's settings on top (shapes must still fit its tensors)
        settings["config"] = {**init_config, **(config or {})}
        settings["init"] = {"path": str(init), "sha256": init_sha}
    ckpt = None
    if resume is not None:
        ckpt = _load_checkpoint(resume, kind)
        # only what this call set itself: a setting left at its default is not a wish to change the run
        unset = _call_defaults(kind)
        differ = [k for k, v in ckpt["settings"].items()
                  if k in unset and settings.get(k) != unset[k] and settings.get(k) != v]
        settings = dict(ckpt["settings"])
        if differ:
            log(f"resuming: using the checkpoint's {', '.join(differ)} (they differ from this call's)")
    elif ckpt_path.is_file():
        log(f"note: {ckpt_path} (an earlier run's checkpoint) is replaced at the end of this run's first epoch")
    # weights that were there before this run (not the run being resumed) are not touched until it
    # ends: a new run stopped half-way must not leave a half-trained model where a good one was
    keep_old_out = out.is_file() and resume is None
    if keep_old_out:
        log(f"note: {out} exists and is replaced by this run's weights when it ends (a run stopped before "
            f"then leaves it as it is; --resume {ckpt_path} goes on)")

    if kind == "detector":
        s_opt, s_lr, s_wd = "sgd", 0.0025 * settings["batch_size"], 1e-4
    else:
        s_opt, s_lr, s_wd = "adamw", 3e-4, 1e-4
    settings["optimizer"] = (settings["optimizer"] or s_opt).lower()
    settings["lr"] = float(settings["lr"] if settings["lr"] is not None else s_lr)
    settings["weight_decay"] = float(settings["weight_decay"] if settings["weight_decay"] is not None else s_wd)
    if settings["optimizer"] not in ("sgd", "adamw"):
        raise PhenoError(None, f"optimizer must be sgd or adamw, got {settings['optimizer']!r}")
    if not settings["lr"] > 0:
        raise PhenoError(None, f"lr must be > 0, got {settings['lr']!r}")
    if settings["seed"] < 0:
        raise PhenoError(None, f"seed must be >= 0, got {settings['seed']}")
    if workers is not None and int(workers) < 0:
        raise PhenoError(None, f"workers must be >= 0 (0: load data in the training process), got {workers}")

    # data
    try:
        ds = find_records(data, label=settings["label"], colour=settings["colour"], tolerance=settings["tolerance"],
                          min_area=settings["min_area"], merge_gap=settings.get("merge_gap", 0),
                          crowd=settings.get("crowd", False))
    except PhenoError:
        # the checkpoint's label settings failing on other folders than its run's: say that first
        if ckpt is not None and ckpt.get("data") and set(ckpt["data"]) != set(_data_paths(data)):
            raise _other_data(resume, ckpt) from None
        raise
    for note in ds.notes:
        log(f"note: {note}")
    check_records(ds.records, progress)
    labels_sha = labels_sha256(ds.records)
    train_recs, val_recs = split(ds.records, settings["val_fraction"], settings["seed"])
    if not val_recs:
        log("note: no validation images (one image, or val_fraction 0): validating on the training images")
        val_recs = train_recs
    log(f"{kind}: {len(ds.records)} images ({len(train_recs)} train, {len(val_recs)} validation) from {ds.summary()}")

    # model, optimiser, schedule
    torch.manual_seed(settings["seed"])
    model_cfg = settings["config"]
    if kind == "detector":
        model_cfg = detector_config(model_cfg, settings["image_size"])
    try:
        model = _build_model(kind, model_cfg, settings["pretrained_backbone"] if ckpt is None and init_state is None
                             else False)
    except (ValueError, TypeError, RuntimeError) as exc:
        raise PhenoError(None, f"{kind} config: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if init_state is not None:
        try:
            missing, unexpected = model.load_state_dict(init_state, strict=False)
            new_stages = [k for k in missing if k.startswith(("roi_heads.stage_heads.", "roi_heads.stage_predictors."))]
            if unexpected or len(new_stages) != len(missing):
                model.load_state_dict(init_state)     # raises, naming the keys
            if new_stages:
                model.roi_heads.init_stages_from_first()
        except RuntimeError:
            from ..models.weights import _mismatch
            raise PhenoError(init, f"weights do not fit the {kind} built with this call's settings: "
                                   f"{_mismatch(model.state_dict(), init_state)}") from None
    model.to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    if settings["optimizer"] == "sgd":
        opt = torch.optim.SGD(params, lr=settings["lr"], momentum=0.9, weight_decay=settings["weight_decay"])
    else:
        opt = torch.optim.AdamW(params, lr=settings["lr"], weight_decay=settings["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: cosine_factor(e, epochs))
    use_amp = bool(settings["amp"]) and dev.type == "cuda"
    scaler = torch.amp.GradScaler("cuda") if use_amp else None

    start, best, best_epoch, best_state, best_metrics, history, resumed = 0, None, None, None, None, [], []
    command = list(sys.argv)    # the run's own command: a resumed run keeps its first one (resumed[] the others)
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        # the optimizer holds the rate of the checkpoint's schedule; with more --epochs the cosine
        # is stretched to the new end, so the next epoch's rate is this schedule's (the same when unchanged)
        for group, base in zip(opt.param_groups, sched.base_lrs):
            group["lr"] = base * cosine_factor(int(ckpt["epoch"]) + 1, epochs)
        if scaler is not None and ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        start = int(ckpt["epoch"]) + 1
        best, best_epoch, best_metrics = ckpt["best"], ckpt["best_epoch"], ckpt["best_metrics"]
        best_state = ckpt["best_state"] if ckpt["best_state"] is not None else _state_cpu(model)
        history = list(ckpt["history"])
        resumed = list(ckpt.get("resumed", [])) + [{"from": str(resume), "at_epoch": start + 1,
                                                   "command": list(sys.argv)}]
        names = [r.name for r in val_recs], [r.name for r in train_recs]
        was = ckpt.get("val_names") or [], ckpt.get("train_names", names[1])
        other = set(was[0]) != set(names[0]) or set(was[1]) != set(names[1])
        if not other and tuple(was) != names:
            log("note: the images come in another order than the checkpoint's (--data given in another order?): "
                "the batches differ from an unbroken run's")
        if other:
            # weights trained on one set and labelled as trained on another would mislead: a new run
            # on other data starts from these weights with --init instead
            raise _other_data(resume, ckpt)
        if ckpt.get("labels_sha256") and ckpt["labels_sha256"] != labels_sha:
            raise PhenoError(resume, "the labels have changed since this checkpoint was written (the same images, "
                                     "other annotations): its epochs were trained on the old ones, so the weights "
                                     "would be recorded as trained on labels they never saw; start a new run from "
                                     "its weights with --init instead")
        command = ckpt.get("command") or command
        if start >= epochs:   # a finished run: its model (the last epoch's, or the best) is written as it is
            log(f"{resume}: its run has done {start} of {epochs} epoch(s), so nothing is trained (--epochs N, more "
                f"than {start}, trains on); {out} is written from it (kept: {keep})")
        else:
            log(f"resuming from {resume} at epoch {start + 1} of {epochs}")

    # data sets
    scales = None
    if kind == "detector":
        # scale jitter goes through the detector's own resize (MultiScale); the rest here
        aug_field = FieldAugment(p_scale=0.0) if settings["augment"] else None
        scales = MultiScale(model, FieldAugment.scale_range) if settings["augment"] else None
        lean = bool((model_cfg or {}).get("lean_classes", False))
        if lean and not any(has for r in train_recs for _, has in r.shapes) and \
                not any(r.fmt == "masks" for r in train_recs):
            log("note: lean classes are read from outlines, and these labels are boxes only: "
                "every stalk trains as upright")
        # images are read at up to twice the largest size the detector trains at (it scales them down
        # to that itself): full-size masks of a 12-megapixel frame would take gigabytes
        largest = max(scales.train_sizes) if scales is not None and scales.ok else _min_size(model)
        train_ds = DetectionDataset(train_recs, aug_field, settings["seed"], lean=lean,
                                    max_short_side=2 * largest if largest else None)
        collate = detection_collate
        loss_fn, select, show = None, "ap50", ("precision", "recall", "f1", "ap50")
        n_train_obj = sum(len(r.shapes) for r in train_recs) if all(r.fmt != "masks" for r in train_recs) else None

        def validate():
            return engine.evaluate_detector(model, val_recs, dev, 0.5, settings["score_threshold"], progress)
    else:
        aug = SnipAugment() if settings["augment"] else None
        aug_field = aug.field if aug is not None else None
        height, mw = settings["image_size"], settings["max_width"]
        train_ds = SnipDataset(train_recs, settings["pad"], height, mw, aug, settings["seed"], progress)
        if not len(train_ds):
            raise PhenoError(ds.sources[0]["path"], "no object in the training images has an outline: the "
                                                    "segmenter needs polygons, RLE or mask PNGs, not boxes only")
        val_snips = [sn for r in val_recs for sn in snips_of(r, settings["pad"])]
        if not val_snips and val_recs is not train_recs:
            log("note: the validation images hold no outlined object: validating on the training snips")
            val_snips = [sn for r in train_recs for sn in snips_of(r, settings["pad"])]
        collate, loss_fn = snip_collate, engine.segmentation_loss
        select, show = "iou", ("iou", "precision", "recall", "f1")
        n_train_obj = len(train_ds)
        log(f"segmenter: {len(train_ds)} training snips, {len(val_snips)} validation snips, "
            + (f"resized to {height} px high" if height else "at their own size"))

        def validate():
            return engine.evaluate_segmenter(model, val_snips, dev, height, mw, progress)
    if kind == "detector" and n_train_obj == 0:
        raise PhenoError(ds.sources[0]["path"], "the training images hold no labelled objects")
    n_workers = workers
    if n_workers is None:   # decoding JPEGs keeps a GPU waiting; on a CPU the model is the slow part
        n_workers = min(4, max((os.cpu_count() or 1) - 1, 0)) if dev.type == "cuda" else 0

    def kept() -> tuple[int | None, dict | None]:
        """(0-based epoch, validation figures) of the model ``out`` holds: the best epoch's, or
        with keep='last' the latest's (its history row without the training columns)."""
        if keep == "best" or not history:
            return best_epoch, best_metrics
        row = history[-1]
        return row["epoch"] - 1, {k: v for k, v in row.items() if k not in ("epoch", "loss", "lr", "seconds")}

    def meta_now(last_epoch: int, complete: bool) -> dict:
        kept_epoch, kept_metrics = kept()
        return _plain({
            "kind": kind, "command": command, "phenocli": __version__, "torch": torch.__version__,
            "data": _data_paths(data), "labels_sha256": labels_sha,
            "sources": ds.sources,
            "images": {"total": len(ds.records), "train": len(train_recs), "val": len(val_recs)},
            "validated_on_training_images": val_recs is train_recs,
            "train_objects": n_train_obj,
            **({"val_snips": len(val_snips)} if kind == "segmenter" else {}),
            "split": {"rule": "sha256 of seed and image name", "seed": settings["seed"],
                      "val_fraction": settings["val_fraction"]},
            "epochs": epochs, "epochs_run": last_epoch + 1, "complete": complete,
            "best_epoch": None if best_epoch is None else best_epoch + 1, "selected_by": select,
            "kept": keep, "kept_epoch": None if kept_epoch is None else kept_epoch + 1,
            "validation": kept_metrics, "history": history,
            "settings": {**settings, "schedule": "linear warm-up over epoch 1, then cosine to lr/100",
                         "augmentation": (asdict(aug_field) if aug_field is not None else None),
                         **({"snip_height": height, "snip_max_width": mw, "snip_pad": settings["pad"],
                             "snip_box_jitter": aug.box_jitter if aug is not None else 0.0,
                             "snip_max_side": MAX_SNIP_SIDE} if kind == "segmenter" else {})},
            "device": str(dev), "resumed": resumed, "train_seconds": round(time.time() - t_start, 1),
        })

    cfg_for_save = getattr(model, "config", model_cfg)
    sha = None
    for epoch in range(start, epochs):
        t0 = time.time()
        torch.manual_seed(settings["seed"] * 100_003 + epoch)
        train_ds.set_epoch(epoch)
        gen = torch.Generator().manual_seed(settings["seed"] * 100_003 + epoch)
        loader = torch.utils.data.DataLoader(train_ds, batch_size=settings["batch_size"], shuffle=True, generator=gen,
                                             collate_fn=collate, num_workers=n_workers,
                                             pin_memory=dev.type == "cuda", drop_last=False)
        if scales is not None:
            scales.train()
        try:
            stats = engine.train_one_epoch(model, opt, loader, dev, epoch, scaler, progress, loss_fn=loss_fn)
        except RuntimeError as exc:
            # a bad image found in a loader worker comes back as a RuntimeError holding the traceback
            text = str(exc).strip()
            if "Caught PhenoError" not in text:
                raise
            raise PhenoError(None, text.splitlines()[-1].split("PhenoError: ", 1)[-1]) from None
        finally:
            if scales is not None:
                scales.restore()
        sched.step()
        metrics = validate()
        row = {"epoch": epoch + 1, "loss": stats["loss"], "lr": stats["lr"], **metrics,
               "seconds": round(time.time() - t0, 1)}
        history.append(_plain(row))
        value = metrics[select]
        if isinstance(value, float) and math.isnan(value):   # no ground truth to validate on: keep the latest
            improved, value = True, None
        else:
            improved = engine.is_better(value, best)
        if improved:
            best, best_epoch, best_metrics = value, epoch, _plain(metrics)
            best_state = _state_cpu(model)
        # the model kept so far is usable if training stops (the last epoch's file: below)
        if (improved or keep == "last") and epoch < epochs - 1 and not keep_old_out:
            sha = _save_weights(out, model, kind, cfg_for_save, meta_now(epoch, False))
        _save_checkpoint(ckpt_path, {
            "format": "phenocli-train-checkpoint", "version": CHECKPOINT_VERSION, "kind": kind,
            "epoch": epoch, "epochs": epochs, "model": _state_cpu(model), "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(), "scaler": scaler.state_dict() if scaler is not None else None,
            "best": best, "best_epoch": best_epoch, "best_metrics": best_metrics,
            "best_state": None if best_epoch == epoch else best_state, "history": history,
            "settings": settings, "val_names": [r.name for r in val_recs], "resumed": resumed,
            "train_names": [r.name for r in train_recs], "data": _data_paths(data),
            "labels_sha256": labels_sha, "command": command,
        })
        log(f"epoch {epoch + 1}/{epochs}  loss {stats['loss']:.4f}  lr {stats['lr']:.2e}  val {_fmt(metrics, show)}"
            f"{'  (best)' if improved else ''}  {time.time() - t0:.1f} s")

    last = max(start, epochs) - 1
    if keep == "last":   # the final weights: the last epoch's, with the whole run in its meta
        sha = _save_weights(out, model, kind, cfg_for_save, meta_now(last, True))
    elif best_state is not None:   # the final weights: the best epoch, with the whole run in its meta
        current = _state_cpu(model)
        model.load_state_dict(best_state)
        sha = _save_weights(out, model, kind, cfg_for_save, meta_now(last, True))
        model.load_state_dict(current)
    kept_epoch, kept_metrics = kept()
    log(f"{kind}: best epoch {None if best_epoch is None else best_epoch + 1} ({select} "
        f"{(best_metrics or {}).get(select)}); kept: {keep} epoch "
        f"{None if kept_epoch is None else kept_epoch + 1} → {out}")
    return {**(kept_metrics or {}), "best_epoch": None if best_epoch is None else best_epoch + 1,
            "kept_epoch": None if kept_epoch is None else kept_epoch + 1,
            "epochs_run": last + 1, "weights": str(out), "checkpoint": str(ckpt_path), "sha256": sha,
            "train_images": len(train_recs), "val_images": len(val_recs), "history": history}


def labels_sha256(records) -> str:
    """sha256 over the annotation files (or mask files) the records were read from, by name and
    content: what a resumed run checks its labels against, and the weights' meta records."""
    h = hashlib.sha256()
    for src in sorted({str(r.source) for r in records}):
        h.update(f"{Path(src).name}\0".encode())
        with open(src, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def _other_data(resume: Path, ckpt: dict) -> PhenoError:
    """The refusal of a checkpoint whose run trained on other images than this call's --data."""
    on = f" ({', '.join(ckpt['data'])})" if ckpt.get("data") else ""
    weights = Path(str(resume)[: -len(".ckpt")]) if str(resume).endswith(".ckpt") else None
    start = (f"--init {weights}" if weights is not None and weights.is_file()
             else "--init and the weights file its run wrote")
    return PhenoError(resume, f"holds a run on other images{on} than --data gives: resume it with its own data, "
                              f"or start a new run from its weights with {start}")


def _data_paths(data) -> list[str]:
    """The ``--data`` folders or files as absolute paths (what a run's meta and checkpoint record)."""
    return [str(Path(d).resolve()) for d in (data if isinstance(data, (list, tuple)) else [data])]


def _call_defaults(kind: str) -> dict:
    """The settings a train_detector / train_segmenter call gets when it leaves them out, by settings key."""
    fn = train_detector if kind == "detector" else train_segmenter
    d = {k: v.default for k, v in inspect.signature(fn).parameters.items() if v.default is not inspect.Parameter.empty}
    d["pretrained_backbone"] = d.pop("pretrained")
    d.setdefault("pad", None)
    return d


def _printer(progress: bool):
    from tqdm import tqdm

    def log(msg: str) -> None:
        tqdm.write(msg) if progress else print(msg, flush=True)
    return log


def train_detector(data, out, *, epochs: int | None = None, batch_size: int = 4, lr: float | None = None,
                   device: str = "auto", resume=None, val_fraction: float = 0.15, seed: int = 0, config=None,
                   image_size: int | None = None, progress: bool = True, label: str | None = None,
                   colour=None, tolerance: int = 0, min_area: int = 64, merge_gap: int = 0,
                   optimizer: str | None = None, weight_decay: float | None = None, workers: int | None = None,
                   augment: bool = True, amp: bool = False, pretrained: bool = True,
                   score_threshold: float | None = None, log=None, init=None, keep: str = "best",
                   crowd: bool = False) -> dict:
    """Fine-tune the Faster R-CNN stalk detector on the labelled images under ``data``; write the
    best model (by validation AP50) to ``out`` and a checkpoint to ``out``.ckpt after every epoch.

    ``image_size``: the detector's internal resize (shorter side, px; default: the model's own).
    ``label``/``colour``/``tolerance``/``min_area``/``merge_gap``/``crowd``: see :func:`find_records`. ``resume``: a
    checkpoint to continue from (its settings are used; ``epochs`` is the total to reach, default
    the checkpoint's; without ``resume`` the default is 20, segmenter 30). ``init``: a weights file
    to start from instead of the ImageNet backbone (fine-tuning the shipped weights on your own
    labels); its architecture is kept, ``config`` may change settings that keep the tensors' shapes.
    ``keep``: 'best' (the epoch with the best validation AP50) or 'last' (the final epoch).
    Returns the kept epoch's validation figures (precision, recall, f1, ap50, ...) and where the
    files are. Raises PhenoError for bad data or settings.
    """
    return _train("detector", data, out, epochs=epochs, batch_size=batch_size, lr=lr, device=device, resume=resume,
                  val_fraction=val_fraction, seed=seed, config=config, image_size=image_size, progress=progress,
                  label=label, colour=colour, tolerance=tolerance, min_area=min_area, merge_gap=merge_gap,
                  optimizer=optimizer, weight_decay=weight_decay, workers=workers, augment=augment, amp=amp,
                  pretrained=pretrained,
                  pad=None, max_width=None, score_threshold=score_threshold, log=log or _printer(progress), init=init,
                  keep=keep, crowd=crowd)


def train_segmenter(data, out, *, epochs: int | None = None, batch_size: int = 8, lr: float | None = None,
                    device: str = "auto", resume=None, val_fraction: float = 0.15, seed: int = 0, config=None,
                    image_size: int | None = None, progress: bool = True, label: str | None = None,
                    colour=None, tolerance: int = 0, min_area: int = 64, merge_gap: int = 0,
                    optimizer: str | None = None, weight_decay: float | None = None, workers: int | None = None,
                    augment: bool = True, amp: bool = False, pretrained: bool = True, pad: int = 4,
                    max_width: int | None = None, log=None, init=None, keep: str = "best",
                    crowd: bool = False) -> dict:
    """Fine-tune the FCN stalk segmenter on snips cut from the ground-truth boxes under ``data``
    (grown by ``pad`` px, each with its own object's mask; at their own size, or resized to
    ``image_size`` rows and at most ``max_width`` columns, default twice that); write the best model
    (by validation pixel IoU) to ``out`` and a checkpoint to ``out``.ckpt after every epoch.
    Otherwise as :func:`train_detector`."""
    return _train("segmenter", data, out, epochs=epochs, batch_size=batch_size, lr=lr, device=device, resume=resume,
                  val_fraction=val_fraction, seed=seed, config=config, image_size=image_size, progress=progress,
                  label=label, colour=colour, tolerance=tolerance, min_area=min_area, merge_gap=merge_gap,
                  optimizer=optimizer, weight_decay=weight_decay, workers=workers, augment=augment, amp=amp,
                  pretrained=pretrained,
                  pad=pad, max_width=max_width, score_threshold=None, log=log or _printer(progress), init=init, keep=keep,
                  crowd=crowd)


# ----------------------------------------------------------------------------------------------
# command line

def _load_config(text: str | None):
    if text is None:
        return None
    p = Path(text)
    if p.is_file():
        import yaml
        try:
            return yaml.safe_load(p.read_text())
        except Exception as exc:
            raise PhenoError(p, f"cannot read config: {str(exc).splitlines()[0]}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise PhenoError(p, "config is neither a YAML/JSON file nor inline JSON") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="phenocli train",
                                 description="Train the stalk detector or segmenter on your own labels (the stem "
                                             "Mask R-CNNs: phenocli train stems|cascade --help).")
    ap.add_argument("kind", choices=["detector", "segmenter"])
    ap.add_argument("--data", required=True, action="append",
                    help="labels: COCO/LabelMe/mask-PNG folder or file (repeat to combine)")
    ap.add_argument("--out", required=True, help="weights file to write (checkpoint: OUT.ckpt)")
    ap.add_argument("--epochs", type=int, default=None,
                    help="total epochs (detector 20, segmenter 30; with --resume the checkpoint's)")
    ap.add_argument("--batch-size", type=int, default=None, help="images (detector, 4) or snips (segmenter, 8)")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--optimizer", choices=["sgd", "adamw"], default=None)
    ap.add_argument("--weight-decay", type=float, default=None)
    ap.add_argument("--device", default="auto", help="auto, cpu or cuda")
    ap.add_argument("--resume", default=None, help="checkpoint to continue from (OUT.ckpt)")
    ap.add_argument("--init", default=None,
                    help="weights file to start from (e.g. weights/detector.pt to fine-tune the shipped detector)")
    ap.add_argument("--val-fraction", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=None, help="model config: YAML/JSON file or inline JSON")
    ap.add_argument("--lean", action="store_true",
                    help="detector: lean classes (upright, down-right, down-left, read from the label masks) and "
                         "band NMS, for crowded leaning stalks; same as --config "
                         "'{\"lean_classes\": true, \"box_nms_thresh\": 0.7}'")
    ap.add_argument("--image-size", type=int, default=None,
                    help="detector: shorter image side inside the model (480); segmenter: resize snips to "
                         "this height (default: keep their size)")
    ap.add_argument("--label", default=None,
                    help="class to train on: a COCO category or LabelMe label, or a shell pattern such as 'stalk*' "
                         "(needed when the labels name more than one class)")
    ap.add_argument("--colour", default=None, help="mask PNGs: the object's colour R,G,B, e.g. 128,0,0")
    ap.add_argument("--tolerance", type=int, default=0, help="mask PNGs: colour tolerance per channel")
    ap.add_argument("--min-area", type=int, default=64, help="mask PNGs: smallest object in px")
    ap.add_argument("--merge-gap", type=int, default=0,
                    help="mask PNGs: pieces of the colour at most this many px apart are one object (for "
                         "objects that other labels were drawn across, e.g. 15 for the cherry trunks)")
    ap.add_argument("--pad", type=int, default=4, help="segmenter: px added around each box")
    ap.add_argument("--crowd", action="store_true",
                    help="COCO: read iscrowd annotations as objects (CVAT's COCO export marks every mask as crowd)")
    ap.add_argument("--workers", type=int, default=None, help="data-loading processes")
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--amp", action="store_true", help="mixed precision (CUDA)")
    ap.add_argument("--no-pretrained", action="store_true", help="do not load the ImageNet backbone")
    ap.add_argument("--keep", choices=["best", "last"], default="best",
                    help="which epoch's model OUT holds: the best on validation (AP50 / pixel IoU) or the "
                         "last (the end of the learning-rate schedule)")
    ap.add_argument("--threads", type=int, default=None,
                    help="CPU threads torch may use (default: all; fewer leave room on a shared machine)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    a = ap.parse_args(argv)
    if a.threads is not None:
        if a.threads < 1:
            print(f"phenocli: --threads must be >= 1, got {a.threads}", file=sys.stderr)
            return 2
        torch.set_num_threads(a.threads)
    kw = dict(lr=a.lr, device=a.device, resume=a.resume, val_fraction=a.val_fraction, seed=a.seed,
              image_size=a.image_size, progress=not a.quiet, label=a.label, colour=a.colour, tolerance=a.tolerance,
              min_area=a.min_area, merge_gap=a.merge_gap, optimizer=a.optimizer, weight_decay=a.weight_decay,
              workers=a.workers, augment=not a.no_augment, amp=a.amp, pretrained=not a.no_pretrained, init=a.init,
              keep=a.keep, crowd=a.crowd)
    kw["epochs"] = a.epochs
    if a.batch_size is not None:
        kw["batch_size"] = a.batch_size
    data = a.data if len(a.data) > 1 else a.data[0]
    try:
        kw["config"] = _load_config(a.config)
        if a.lean:
            if a.kind != "detector":
                raise PhenoError(None, "--lean is a detector option")
            if not isinstance(kw["config"] or {}, dict):
                raise PhenoError(None, "--config must be a mapping of detector settings")
            kw["config"] = {"lean_classes": True, "box_nms_thresh": 0.7, **(kw["config"] or {})}
        if a.kind == "detector":
            res = train_detector(data, a.out, **kw)
        else:
            res = train_segmenter(data, a.out, pad=a.pad, **kw)
    except PhenoError as exc:
        print(f"phenocli: {exc}", file=sys.stderr)
        return 2
    shown = {k: v for k, v in res.items() if k != "history"}
    print(json.dumps(_plain(shown), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
