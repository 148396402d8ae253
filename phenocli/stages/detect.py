"""Stalk detection: the learned Faster R-CNN's boxes on a frame's (rectified) left image.

Pure core: a model and a BGR image in, ``Detection`` boxes out. Models are loaded once per run by
``load_model`` from a phenocli weights file (default: the shipped ``weights/detector.pt``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..detections import Detection
from ..errors import PhenoError

WEIGHTS_DIR = Path(__file__).resolve().parents[2] / "weights"

IMAGE_SIZE_RANGE = (32, 4096)   # shorter image sides (px) the detector may run at; `phenocli train` takes the same

DEFAULTS = {
    "weights": "",              # detector weights file; empty = the shipped weights/detector.pt
    "rotate90": False,          # detect on the image turned 90° clockwise (the paper's option), boxes mapped back
    "min_score": 0.0,           # keep boxes scoring at least this; 0 = the weights file's own threshold (0.6
                                # for the shipped detector, chosen with its band NMS settings on tuning rows)
    "mirror": False,            # also detect on the mirrored image and fuse (models/tta.py): fewer misses and
                                # spurious boxes for twice the detection time
    "proposals": 200,           # region proposals scored per image (the RPN's best after its NMS); 0 = the
                                # weights file's own (1000 for the shipped detector). Fewer is faster, and on
                                # the tuning rows 200 kept the recall and dropped a third of the false positives
    "image_size": 0,            # shorter image side inside the network, px; 0 = the weights file's own (560
                                # for the shipped detector; 480 is about 0.03 s a frame faster, F1 0.014
                                # lower on the tuning rows)
    "threads": 0,               # CPU threads for the network; 0 = the process's own (torch: one per core, or
                                # OMP_NUM_THREADS). Set 1 when several runs share the machine
}


def validate_params(p: dict) -> list[str]:
    errs = []
    if not 0.0 <= float(p.get("min_score", -1)) <= 1.0:
        errs.append("min_score must be between 0 and 1")
    if not isinstance(p.get("mirror", False), bool):
        errs.append("mirror must be true or false")
    errs += threads_errors(p)
    v = p.get("proposals", 0)
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        errs.append("proposals must be a whole number >= 0 (0: the weights file's own)")
    v, (lo, hi) = p.get("image_size", 0), IMAGE_SIZE_RANGE
    if not isinstance(v, int) or isinstance(v, bool) or (v != 0 and not lo <= v <= hi):
        errs.append(f"image_size must be 0 (the weights file's own) or a whole number of px in {lo}..{hi}")
    return errs


def threads_errors(p: dict) -> list[str]:
    """The problem with a network stage's ``threads`` setting, if any (detect's and segment's)."""
    v = p.get("threads")
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        return ["threads must be a whole number >= 0 (0: one per core)"]
    return []


def weights_path(param: str, kind: str) -> Path:
    """The weights file a stage uses: the parameter's path, or the shipped ``weights/KIND.pt``."""
    return Path(param) if param else WEIGHTS_DIR / f"{kind}.pt"


_CORES: int | None = None   # torch's own thread count, before any stage set one


def use_threads(threads: int) -> None:
    """Give torch ``threads`` CPU threads (0: its own default, one per core). The setting is the
    process's, so each network stage sets its own before it runs, not only when its model loads."""
    import torch
    global _CORES
    if _CORES is None:
        _CORES = torch.get_num_threads()
    want = int(threads) or _CORES
    if torch.get_num_threads() != want:
        torch.set_num_threads(want)


def load_model(param: str, kind: str, threads: int = 0):
    """(model, info) from a phenocli weights file, ready for inference (eval mode, sped up by
    :func:`phenocli.models.inference.prepare_for_inference`: not for training or saving); PhenoError
    naming the file when it is unusable. ``threads``: see :func:`use_threads`."""
    import torch

    from ..models.inference import prepare_for_inference
    from ..models.weights import load_weights
    path = weights_path(param, kind)
    if not path.exists():
        raise PhenoError(path, f"{kind} weights file does not exist (train one with `phenocli train {kind}`, "
                               f"or pass --{kind} FILE)")
    use_threads(threads)
    model, info = load_weights(path, kind)
    return prepare_for_inference(model), info


def detect_frame(model, image_bgr: np.ndarray, params: dict) -> list[Detection]:
    """Boxes (pixel edges, x2/y2 exclusive) with scores, best first, for one image."""
    from ..models.detector import detect
    use_threads(int(params.get("threads", 0)))
    boxes = detect(model, image_bgr, rotate90=bool(params.get("rotate90", False)), with_lean=True,
                   mirror=bool(params.get("mirror", False)), proposals=int(params.get("proposals", 0)),
                   image_size=int(params.get("image_size", 0)), min_score=float(params.get("min_score", 0.0)))
    return [Detection(k, float(x1), float(y1), float(x2), float(y2), float(s), lean=int(lean))
            for k, (x1, y1, x2, y2, s, lean) in enumerate(boxes)]
