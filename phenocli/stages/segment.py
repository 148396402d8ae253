"""Stalk masks: the learned FCN run on each detection's snip (its box, padded a little).

Pure core: a model, an image and boxes in, the same detections with RLE masks out.
"""

from __future__ import annotations

import numpy as np

from ..detections import Detection, encode_rle
from .detect import load_model, threads_errors, use_threads  # noqa: F401  (load_model: the same loading for both)

DEFAULTS = {
    "weights": "",              # segmenter weights file; empty = the shipped weights/segmenter.pt
    "threshold": 0.5,           # stalk probability above which a pixel is stalk
    "pad_px": None,             # context added around each box before segmenting (pixels); null: the pad the
                                #   weights were trained with (4 for the shipped segmenter)
    "keep_existing": True,      # detections that already carry a mask keep it
    "lean_corridor": True,      # a box with a lean keeps only the mask inside its corridor (models/lean.py)
    "threads": 0,               # CPU threads for the network; 0 = the process's own (as detect.threads)
}


DEFAULT_PAD_PX = 4   # px: pad for weights that do not record theirs (phenocli train segmenter's --pad default)


def validate_params(p: dict) -> list[str]:
    errs = []
    if not 0.0 < float(p.get("threshold", 0)) < 1.0:
        errs.append("threshold must be between 0 and 1")
    pad = p.get("pad_px")
    if pad is not None and (not isinstance(pad, int) or isinstance(pad, bool) or pad < 0):
        errs.append("pad_px must be a whole number >= 0, or null for the weights' own")
    if not isinstance(p.get("lean_corridor", True), bool):
        errs.append("lean_corridor must be true or false")
    return errs + threads_errors(p)


def segment_frame(model, image_bgr: np.ndarray, detections: list[Detection], params: dict) -> list[Detection]:
    """Give each detection a mask: the segmenter's stalk pixels inside its box (the padding only adds context)."""
    from ..models.segmenter import segment
    if model is not None:
        use_threads(int(params.get("threads", 0)))
    h, w = image_bgr.shape[:2]
    pad = params.get("pad_px")
    if pad is None:   # as the weights were trained (snips are cut with it there)
        pad = (getattr(model, "snip_size", None) or {}).get("pad")
    pad = int(DEFAULT_PAD_PX if pad is None else pad)
    for det in detections:
        if det.has_mask and params.get("keep_existing", True):
            continue
        x1, y1 = max(0, int(np.floor(det.x1)) - pad), max(0, int(np.floor(det.y1)) - pad)
        x2, y2 = min(w, int(np.ceil(det.x2)) + pad), min(h, int(np.ceil(det.y2)) + pad)
        mask = np.zeros((h, w), bool)
        if x2 > x1 and y2 > y1:
            snip = segment(model, image_bgr[y1:y2, x1:x2], float(params.get("threshold", 0.5)))
            mask[y1:y2, x1:x2] = snip
            # the box bounds the stalk: pixels in the padding belong to neighbours
            # clamped both ways: a box wholly above or left of the image would otherwise index from the end
            bx1, by1 = min(w, max(0, int(np.floor(det.x1)))), min(h, max(0, int(np.floor(det.y1))))
            bx2, by2 = max(0, min(w, int(np.ceil(det.x2)))), max(0, min(h, int(np.ceil(det.y2))))
            inside = np.zeros((h, w), bool)
            inside[by1:by2, bx1:bx2] = True
            mask &= inside
            if det.lean and params.get("lean_corridor", True):
                # a leaning stalk's box also holds the far corners of its neighbours' boxes; the
                # corridor lies inside the box, so it is built for the snip window only
                from ..models.lean import corridor_mask   # here: importing phenocli.models imports torch
                box = (det.x1 - x1, det.y1 - y1, det.x2 - x1, det.y2 - y1)
                mask[y1:y2, x1:x2] &= corridor_mask(box, int(det.lean), y2 - y1, x2 - x1)
        det.rle, det.polygons = encode_rle(mask), None
    return detections
