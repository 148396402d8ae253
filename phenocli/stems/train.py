"""Train the stem Mask R-CNN, for the ``maskrcnn`` method or as the cascade's filter of DEM regions.

    phenocli train stems   --data DIR --out weights/stems_maskrcnn.pt [--epochs 12] ...
    phenocli train cascade --data DIR --out weights/stems_cascade.pt  [--epochs 12] ...

DIR holds ``coco.json`` (instance masks as RLE or polygons, ``images[].file_name`` relative to
DIR) as ``phenocli stems-synth`` writes it, or ``images/NAME.*`` + ``masks/NAME.png`` (255 = stem;
each connected region becomes an instance). ``cascade`` first runs the duality-edge method on
every image and trains on what it lets through: the image blacked out outside DEM's stem regions,
with the true stems inside them as targets, which is what the cascade sees at run time.

A plain loop (torchvision's detection reference, :func:`phenocli.training.engine.train_one_epoch`):
SGD with warm-up and a cosine schedule, flips and brightness/contrast jitter, validation each epoch
by pixel F1 of the union of the instance masks on images held out by a hash of their names, the
best epoch kept. Writes OUT (fp16 weights with the command, data and figures) and OUT.ckpt.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from ..atomic import atomic_write
from ..detections import decode_rle, rasterize_polygons
from ..errors import PhenoError
from ..imagefiles import read_image
from ..inputs import IMAGE_EXTS
from ..metrics import pixel_counts, pixel_metrics
from ..models.detector import to_tensor
from ..models.maskrcnn import build_stem_maskrcnn, stem_mask
from ..models.weights import save_weights
from ..training.datasets import split
from ..training.engine import train_one_epoch
from .stage import read_truth

KIND = "stem_maskrcnn"


def load_stem_set(folder: Path | str) -> list[dict]:
    """Samples {name, image (BGR uint8), masks (N×H×W bool), truth (H×W bool)} of a stems folder."""
    folder = Path(folder)
    coco = folder / "coco.json"
    samples = []
    if coco.is_file():
        data = json.loads(coco.read_text())
        anns: dict[int, list] = {}
        for a in data.get("annotations", []):
            anns.setdefault(a["image_id"], []).append(a)
        for im in data["images"]:
            path = folder / im["file_name"]
            image = read_image(path)
            h, w = image.shape[:2]
            if (im.get("height"), im.get("width")) not in ((None, None), (h, w)):
                raise PhenoError(coco, f"says image '{im['file_name']}' is {im.get('width')}×{im.get('height')} "
                                       f"but the file is {w}×{h}")
            masks = []
            for a in anns.get(im["id"], []):
                seg = a.get("segmentation")
                if isinstance(seg, dict) and list(seg.get("size", (h, w))) != [h, w]:
                    raise PhenoError(coco, f"annotation {a.get('id')}: its RLE mask is {seg.get('size')} (H, W) "
                                           f"but image '{im['file_name']}' is {h}×{w}")
                m = decode_rle(seg, h, w) if isinstance(seg, dict) else rasterize_polygons(seg or [], h, w)
                if m.any():
                    masks.append(m)
            masks = np.array(masks, bool).reshape(-1, h, w)
            samples.append({"name": Path(im["file_name"]).stem, "image": image, "masks": masks,
                            "truth": masks.any(axis=0) if len(masks) else np.zeros((h, w), bool)})
        return samples
    if not (folder / "images").is_dir() or not (folder / "masks").is_dir():
        raise PhenoError(folder, "expected coco.json, or images/ with masks/ (255 = stem)")
    unmasked = []
    for p in sorted((folder / "images").iterdir()):
        m = folder / "masks" / f"{p.stem}.png"
        if not m.is_file():
            if p.suffix.lower() in IMAGE_EXTS:
                unmasked.append(p.name)
            continue
        image = read_image(p)
        truth = read_truth(m, image.shape[:2])   # as the evaluation reads it: RGBA, JPEG and 0/1 masks alike
        n, lab = cv2.connectedComponents(truth.astype(np.uint8))
        masks = np.array([lab == k for k in range(1, n) if (lab == k).sum() >= 30], bool).reshape(-1, *truth.shape)
        samples.append({"name": p.stem, "image": image, "masks": masks, "truth": truth})
    if not samples:
        raise PhenoError(folder, "no image with a mask found")
    if unmasked:   # an image not yet labelled is left out, not taken for one with no stem
        print(f"note: {folder / 'images'}: {len(unmasked)} image(s) without a mask in masks/ left out, e.g. "
              f"{unmasked[0]} (give an empty mask for an image that shows no stem)", file=sys.stderr)
    return samples


def dem_view(image: np.ndarray, dem_mask: np.ndarray, grow_px: int = 3) -> np.ndarray:
    """The image blacked out outside DEM's stem regions (grown by ``grow_px`` for context): the cascade's input."""
    region = cv2.dilate(dem_mask.astype(np.uint8), np.ones((2 * grow_px + 1,) * 2, np.uint8)) > 0
    out = image.copy()
    out[~region] = 0
    return out


def cascade_samples(samples: list[dict], dem_params=None, min_area: int = 30) -> list[dict]:
    """Training samples for the cascade: each image as DEM lets it through, with the true stems
    inside DEM's regions as targets (DEM's false positives become background)."""
    from .dem import DemParams, recognise
    params = dem_params or DemParams()
    out = []
    for s in samples:
        dem = recognise(s["image"], params).mask
        masks = np.array([m & dem for m in s["masks"] if (m & dem).sum() >= min_area], bool)
        masks = masks.reshape(-1, *dem.shape)
        out.append({"name": s["name"], "image": dem_view(s["image"], dem), "masks": masks,
                    "truth": s["truth"] & dem, "dem": dem})
    return out


def augment(sample: dict, rng: np.random.Generator) -> dict:
    """A flipped, re-lit copy: horizontal flip (p 0.5), contrast ×0.75–1.25, brightness ±20, blur (p 0.2)."""
    img, masks = sample["image"], sample["masks"]
    if rng.random() < 0.5:
        img, masks = img[:, ::-1], masks[:, :, ::-1]
    img = img.astype(np.float32) * rng.uniform(0.75, 1.25) + rng.uniform(-20, 20)
    img = np.clip(img, 0, 255).astype(np.uint8)
    if rng.random() < 0.2:
        img = cv2.GaussianBlur(img, (3, 3), 0)
    return {**sample, "image": np.ascontiguousarray(img), "masks": np.ascontiguousarray(masks)}


def target_of(masks: np.ndarray) -> dict:
    """torchvision Mask R-CNN target (boxes x1 y1 x2 y2 px, labels, uint8 masks) of bool instance masks."""
    boxes = []
    for m in masks:
        ys, xs = np.nonzero(m)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return {"boxes": torch.tensor(np.array(boxes, np.float32).reshape(-1, 4)),
            "labels": torch.ones(len(masks), dtype=torch.int64),
            "masks": torch.from_numpy(masks.astype(np.uint8))}


class _Loader:
    """Batches of (image tensors, targets) in a seeded order, augmented afresh each epoch."""

    def __init__(self, samples, batch_size: int, seed: int):
        self.samples = [s for s in samples if len(s["masks"])]   # torchvision wants at least one box
        self.batch_size, self.seed, self.epoch = batch_size, seed, 0

    def __len__(self) -> int:
        return math.ceil(len(self.samples) / self.batch_size)

    def __iter__(self):
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.samples))
        for i in range(0, len(order), self.batch_size):
            batch = [augment(self.samples[j], rng) for j in order[i:i + self.batch_size]]
            yield [to_tensor(s["image"]) for s in batch], [target_of(s["masks"]) for s in batch]


def evaluate(model, samples, score_threshold: float = 0.5) -> dict:
    """Pooled pixel precision/recall/F1 of the union of instance masks against each sample's truth."""
    tp = fp = fn = 0
    for s in samples:
        pred = stem_mask(model, s["image"], score_threshold)
        a, b, c = pixel_counts(pred, s["truth"])
        tp, fp, fn = tp + a, fp + b, fn + c
    return pixel_metrics(tp, fp, fn)


def train_stems(data, out, *, cascade: bool = False, epochs: int = 12, batch_size: int = 2, lr: float = 0.0025,
                val_fraction: float = 0.15, seed: int = 0, config: dict | None = None, progress: bool = True,
                log=print, command: list[str] | None = None, init: Path | None = None) -> dict:
    """Train and write OUT; return the best epoch's validation figures. ``init``: a stem weights
    file to start from (a further round of training) instead of the ImageNet backbone alone."""
    t0 = time.time()
    out = Path(out)
    if not isinstance(epochs, int) or epochs < 1:
        raise PhenoError(None, f"epochs must be a whole number >= 1, got {epochs!r}")
    samples = load_stem_set(data)
    fmt = "COCO instance masks" if (Path(data) / "coco.json").is_file() else "images/ + masks/ (regions as instances)"
    if cascade:
        log(f"cascade: running the duality-edge method on {len(samples)} image(s)")
        samples = cascade_samples(samples)
    train_set, val_set = split(samples, val_fraction, seed)
    log(f"{'cascade' if cascade else 'stems'}: {len(samples)} images ({len(train_set)} train, {len(val_set)} "
        f"validation) from {data}")
    torch.manual_seed(seed)
    if init is not None:
        from ..models.weights import load_weights
        model, _ = load_weights(init, KIND)
        log(f"starting from {init}")
    else:
        model = build_stem_maskrcnn(config, pretrained_backbone=True)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.SGD(params, lr=lr, momentum=0.9, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda e: 0.5 * (1 + math.cos(math.pi * e / max(epochs, 1))))
    loader = _Loader(train_set, batch_size, seed)
    best, best_state, history = None, None, []
    for epoch in range(epochs):
        loader.epoch = epoch
        t = time.time()
        losses = train_one_epoch(model, opt, loader, "cpu", epoch, progress=progress, warmup_iters=100)
        sched.step()
        val = evaluate(model, val_set or train_set)
        history.append({"epoch": epoch + 1, "loss": losses["loss"], **val, "seconds": round(time.time() - t, 1)})
        mark = ""
        if best is None or val["f1"] > best["f1"]:
            best, best_state, mark = {"epoch": epoch + 1, **val}, {k: v.detach().clone() for k, v in
                                                                  model.state_dict().items()}, "  (best)"
        log(f"epoch {epoch + 1}/{epochs}  loss {losses['loss']:.4f}  val pixel P {val['precision']:.3f} "
            f"R {val['recall']:.3f} F1 {val['f1']:.3f}{mark}  {time.time() - t:.0f} s")
        atomic_write(str(out) + ".ckpt", lambda f: torch.save({"model": model.state_dict(), "epoch": epoch,
                                                               "history": history}, f))
    model.load_state_dict(best_state)
    from .. import __version__
    meta = {"command": command or sys.argv, "data": str(Path(data).absolute()), "images": len(samples), "train": len(train_set),
            "validation": len(val_set), "cascade": cascade, "epochs": epochs, "epochs_run": epochs,
            "best_epoch": best["epoch"], "best": best, "history": history, "seconds": round(time.time() - t0),
            "sources": [{"path": str(Path(data).absolute()), "format": fmt, "images": len(samples),
                         "objects": int(sum(len(s["masks"]) for s in samples))}],
            "phenocli": __version__, "torch": torch.__version__, "init": str(init) if init else None}
    save_weights(out, model, KIND, config, meta)
    log(f"best epoch {best['epoch']} (pixel F1 {best['f1']:.3f}) -> {out}")
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="phenocli train stems|cascade",
                                 description="Train the stem Mask R-CNN (stems) or the cascade's filter of DEM regions.")
    ap.add_argument("kind", choices=["stems", "cascade"])
    ap.add_argument("--data", required=True, help="folder with coco.json, or images/ + masks/")
    ap.add_argument("--out", required=True, help="weights file to write")
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--lr", type=float, default=0.0025)
    ap.add_argument("--val-fraction", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    ap.add_argument("--init", default=None, help="stem weights file to start from (another round of training)")
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    try:
        train_stems(a.data, a.out, cascade=a.kind == "cascade", epochs=a.epochs, batch_size=a.batch_size, lr=a.lr,
                    val_fraction=a.val_fraction, seed=a.seed, progress=not a.quiet, init=a.init,
                    command=["phenocli", "train", *(argv if argv is not None else sys.argv[1:])])
    except PhenoError as exc:
        print(f"phenocli: {exc}", file=sys.stderr)
        return 2
    return 0
