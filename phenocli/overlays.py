"""Overlay pictures for a person to check a frame at a glance: boxes, masks, the width axis and its value."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pandas as pd

OK_COLOUR = (80, 220, 80)       # BGR
OTHER_COLOUR = (0, 170, 255)
AXIS_COLOUR = (40, 40, 255)


def draw_overlay(image: np.ndarray, detections, masks, stalks: pd.DataFrame) -> np.ndarray:
    """Return a copy of ``image`` (BGR) with each stalk's mask tinted, its box, width axis and label drawn."""
    out = image.copy()
    tint = out.copy()
    for m in masks:
        if m is not None:
            tint[m] = (0.6 * tint[m] + 0.4 * np.array([255, 120, 40])).astype(np.uint8)
    out = cv2.addWeighted(tint, 0.7, out, 0.3, 0)
    scale = max(0.4, image.shape[1] / 1600)
    thick = max(1, int(round(image.shape[1] / 640)))
    for det, row in zip(detections, stalks.itertuples(index=False)):
        ok = row.status == "ok"
        colour = OK_COLOUR if ok else OTHER_COLOUR
        cv2.rectangle(out, (int(det.x1), int(det.y1)), (int(det.x2) - 1, int(det.y2) - 1), colour, thick)
        if math.isfinite(row.axis_x1):
            cv2.line(out, (int(round(row.axis_x1)), int(round(row.axis_y1))),
                     (int(round(row.axis_x2)), int(round(row.axis_y2))), AXIS_COLOUR, thick + 1)
        label = f"{row.width_mm:.1f} mm" if math.isfinite(row.width_mm) else row.status
        if math.isfinite(row.axis_x2):  # beside the axis, where a person looks
            org = (int(row.axis_x2) + 6, int(row.axis_y2) + 5)
        else:
            org = (int(det.x1), int(0.5 * (det.y1 + det.y2)))
        # kept inside the image: a label beside a stalk at the right edge would be cut off
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thick + 2)
        org = (int(min(max(org[0], 0), out.shape[1] - tw - 2)), int(min(max(org[1], th + 2), out.shape[0] - base - 2)))
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thick, cv2.LINE_AA)
    return out
