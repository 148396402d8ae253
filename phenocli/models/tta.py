"""Mirror test-time augmentation for the stalk detector: detect on the image and on its mirror, fuse.

A stalk the detector sees in both passes is kept with the mean of its two scores and the
score-weighted mean of its two boxes; one seen in only one pass keeps half its score, so a
spurious box (a leaf edge, a second box on one stalk) that the mirrored pass does not repeat
falls below the score threshold. On generated validation rows this lifts detection F1 from 0.93
to 0.94 for twice the detection time (benchmarks/detector_tuning.py).
"""

from __future__ import annotations

import numpy as np

from ..metrics import box_iou

MATCH_IOU = 0.5      # boxes of the two passes closer than this (box IoU) are one stalk
SCORE_FLOOR = 0.2    # each pass keeps boxes down to this score, so a stalk scoring 0.6 + 0.9 is not lost


def unmirror(boxes: np.ndarray, leans: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N×4, px) and leans found in the left–right mirror of a ``width``-column image, in the
    image itself: x1 = W − x2', x2 = W − x1'; the mirror swaps the diagonals, so leans change sign."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4).copy()
    b[:, [0, 2]] = width - b[:, [2, 0]]
    return b, -np.asarray(leans, np.int64).reshape(-1)


def fuse_passes(a: tuple, b: tuple, match_iou: float = MATCH_IOU) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse two passes' ``(boxes N×4, scores N, leans N)`` into one ``(boxes, scores, leans)``.

    Greedy from the best score of pass ``a``: each box takes the unused box of pass ``b`` it
    overlaps most, if by at least ``match_iou``. A pair becomes one box (score-weighted mean of the
    two, mean score, the lean of the more confident pass); an unpaired box keeps half its score.
    """
    ba, sa, la = (np.asarray(v) for v in a)
    bb, sb, lb = (np.asarray(v) for v in b)
    ba, bb = ba.reshape(-1, 4).astype(np.float64), bb.reshape(-1, 4).astype(np.float64)
    iou = box_iou(ba, bb) if len(ba) and len(bb) else np.zeros((len(ba), len(bb)))
    used = np.zeros(len(bb), bool)
    boxes, scores, leans = [], [], []
    for i in np.argsort(-sa, kind="stable"):
        j = -1
        if iou.shape[1]:
            free = np.where(used, -1.0, iou[i])
            j = int(np.argmax(free)) if free.max() >= match_iou else -1
        if j >= 0:
            used[j] = True
            boxes.append((ba[i] * sa[i] + bb[j] * sb[j]) / (sa[i] + sb[j]))
            scores.append(0.5 * (sa[i] + sb[j]))
            leans.append(la[i] if sa[i] >= sb[j] else lb[j])
        else:
            boxes.append(ba[i])
            scores.append(0.5 * sa[i])
            leans.append(la[i])
    for j in np.flatnonzero(~used):
        boxes.append(bb[j])
        scores.append(0.5 * sb[j])
        leans.append(lb[j])
    return (np.array(boxes, np.float64).reshape(-1, 4), np.array(scores, np.float64),
            np.array(leans, np.int64))
