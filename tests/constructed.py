"""A constructed stereo scene with closed-form truth: flat ground 0.3 m below a level camera, one round stalk."""

import math
from types import SimpleNamespace

import numpy as np

from phenocli.detections import Detection, encode_rle

CAM = SimpleNamespace(fx=1000.0, fy=1000.0, cx=319.5, cy=239.5, baseline_m=0.1)
H, W = 600, 640
CAM_HEIGHT = 0.3


def scene(diameter_m=0.02, x0=0.0, z0=1.0):
    """Disparity of ground + stalk, and the stalk's exact silhouette mask."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    disp = np.full((H, W), np.nan)
    below = v > CAM.cy + 1
    z_ground = CAM_HEIGHT * CAM.fy / (v[below] - CAM.cy)
    disp[below] = CAM.fx * CAM.baseline_m / z_ground
    r = diameter_m / 2
    dist = math.hypot(x0, z0)
    phi, alpha = math.atan2(x0, z0), math.asin(r / dist)
    u1, u2 = CAM.cx + CAM.fx * math.tan(phi - alpha), CAM.cx + CAM.fx * math.tan(phi + alpha)
    v_foot = CAM.cy + CAM_HEIGHT * CAM.fy / z0
    mask = (u >= u1) & (u <= u2) & (v <= v_foot)
    disp[mask] = CAM.fx * CAM.baseline_m / (z0 - r)
    x1, x2 = np.nonzero(mask.any(0))[0][[0, -1]]
    det = Detection(1, float(x1), 0.0, float(x2 + 1), float(v_foot + 1), 1.0)
    return disp.astype(np.float32), mask, det


def with_mask(det, mask):
    det.rle = encode_rle(mask)
    return det




def write_input_folder(root, frames=("f0", "f1", "f2"), x_offsets=(0.0, 0.05, -0.05)):
    """An input folder the CLI can run on: textured stereo images, calibration form (c), precomputed
    disparity/NAME.npy of the constructed scene, frames.csv, and a COCO file with each stalk's mask.

    Returns the path of the COCO detections file. The stalk is 20 mm wide in every frame.
    """
    import json
    from pathlib import Path

    import cv2

    root = Path(root)
    rng = np.random.default_rng(0)
    (root / "calibration").mkdir(parents=True, exist_ok=True)
    (root / "calibration" / "calib.yaml").write_text(
        f"fx: {CAM.fx}\nfy: {CAM.fy}\ncx: {CAM.cx}\ncy: {CAM.cy}\nbaseline_m: {CAM.baseline_m}\n"
        f"image_width: {W}\nimage_height: {H}\n")
    images, anns = [], []
    for k, (name, x0) in enumerate(zip(frames, x_offsets)):
        disp, mask, det = scene(0.02, x0=x0)
        img = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        for side in ("left", "right"):
            (root / side).mkdir(exist_ok=True)
            cv2.imwrite(str(root / side / f"{name}.png"), img)
        (root / "disparity").mkdir(exist_ok=True)
        np.save(root / "disparity" / f"{name}.npy", disp)
        images.append({"id": k, "file_name": f"left/{name}.png", "width": W, "height": H})
        rle = encode_rle(mask)
        anns.append({"id": 100 + k, "image_id": k, "category_id": 1, "segmentation": rle,
                     "bbox": [det.x1, det.y1, det.x2 - det.x1, det.y2 - det.y1], "diameter_mm": 20.0})
    (root / "frames.csv").write_text("frame,position_m\n" + "".join(f"{n},{0.1 * k}\n" for k, n in enumerate(frames)))
    coco = root / "detections.json"
    coco.write_text(json.dumps({"images": images, "annotations": anns, "categories": [{"id": 1, "name": "stalk"}]}))
    return coco


def traced_scene(lean_deg=0.0, pitch_deg=0.0, cam_h=0.3, depth_m=0.7, diameter_m=0.02, size=(960, 1280), f=1155.0,
                 baseline_m=0.06):
    """A round stalk standing on flat ground, ray-traced pixel by pixel: (disparity, mask, detection, cam).

    The camera is ``cam_h`` m above the ground and pitched down by ``pitch_deg``; the stalk's foot lies
    ``depth_m`` m ahead on the ground, and it leans ``lean_deg`` sideways (in the image plane of a
    level camera). Every pixel's depth is where its viewing ray meets the cylinder or the ground, so
    widths and heights are known exactly: the diameter across the stalk's own axis, the height along
    the ground's normal.
    """
    h, w = size
    cam = SimpleNamespace(fx=f, fy=f, cx=(w - 1) / 2, cy=(h - 1) / 2, baseline_m=baseline_m)
    p = math.radians(pitch_deg)
    R = np.array([[1, 0, 0], [0, math.cos(p), math.sin(p)], [0, -math.sin(p), math.cos(p)]])   # camera → level frame
    v, u = np.mgrid[0:h, 0:w].astype(float)
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], -1)   # t along these is Z
    wr = rays @ R.T
    with np.errstate(divide="ignore"):
        t_ground = np.where(wr[..., 1] > 0, cam_h / wr[..., 1], np.inf)
    lean = math.radians(lean_deg)
    a = np.array([math.sin(lean), -math.cos(lean), 0.0])        # the stalk's axis, up (level frame: Y down)
    foot = np.array([0.0, cam_h, depth_m])
    wp = wr - (wr @ a)[..., None] * a
    fp = foot - (foot @ a) * a
    A, B, C = (wp * wp).sum(-1), -2 * (wp @ fp), fp @ fp - (diameter_m / 2) ** 2
    disc = B * B - 4 * A * C
    with np.errstate(invalid="ignore"):       # rays that miss: inf · 0
        t_stalk = np.where(disc >= 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * A), np.inf)
        above = ((t_stalk[..., None] * wr - foot) @ a) >= 0
    t_stalk = np.where(above, t_stalk, np.inf)
    mask = t_stalk < t_ground
    t = np.minimum(t_ground, t_stalk)
    t[t > 5] = np.nan
    disp = (cam.fx * cam.baseline_m / t).astype(np.float32)
    ys, xs = np.nonzero(mask)
    det = Detection(1, float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1), 1.0)
    det.rle = encode_rle(mask)
    return disp, mask, det, cam


def depth_unit_pair(unit_mm=0.1, seed=0):
    """A stereo pair that the constructed scene's depth explains exactly, and that depth as a uint16
    depth PNG of ``unit_mm`` mm a unit: left(x) = right(x − d) for whole-pixel disparities d (the
    scene's, with a far wall at 20 px where the ground is farther or there is none). Returns (left, right, raw depth), BGR uint8."""
    import cv2

    disp, _, _ = scene()
    d = np.rint(np.where(np.isfinite(disp) & (disp >= 20), disp, 20.0)).astype(np.int64)   # 5 m at most: uint16
    rng = np.random.default_rng(seed)
    right = cv2.GaussianBlur(rng.integers(0, 256, (H, W), dtype=np.uint8), (0, 0), 1.0)
    xs = np.arange(W)[None, :] - d
    left = np.where(xs >= 0, np.take_along_axis(right, np.clip(xs, 0, W - 1), axis=1), 0).astype(np.uint8)
    raw = np.rint(CAM.fx * CAM.baseline_m / d * 1000.0 / unit_mm).astype(np.uint16)
    return (cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR), raw)
