"""Disparity stage: rectified stereo pair -> float32 disparity map (pixels, left frame).

The core is OpenCV's StereoSGBM, wrapped with the pieces a phenotyping pipeline needs
and SGBM lacks or does poorly:

* full-width search: both images are padded so that pixels near the left border still
  get candidates (plain SGBM blanks the first min+num disparities columns); only
  pixels whose match would fall outside the right image (x - d < 0) are invalid;
* a two-view left-right consistency check: the right-view disparity is computed by
  running SGBM on the horizontally flipped, swapped pair, and left pixels whose
  disparity disagrees with the right view's at the matched column are dropped.  This
  removes the region seen only by the left camera and many mismatches that SGBM's
  built-in one-way check (disp12_max_diff, from the left cost volume only) keeps;
* sub-pixel refinement: SGBM's parabola fit on the aggregated cost is quantised to
  1/16 px and pulled toward whole pixels ("pixel locking", ~0.1 px mean error on a
  fractional shift); a few Gauss-Newton (Lucas-Kanade) steps along the epipolar line
  on locally normalised images, with a cubic-interpolated warp, bring that to ~0.01 px;
* optional correction of a residual vertical misalignment between the two images
  (imperfect rectification), estimated by phase correlation (row_offset='auto').

Invalid pixels are NaN.  Depth follows from ``phenocli.geometry.depth_from_disparity`` (Z = f * B / d).
"""

from __future__ import annotations

from numbers import Real

import cv2
import numpy as np

# Defaults suit 1280x960 field images: stalks at 0.55-0.85 m with fx ~ 1155 px and a
# 0.06 m baseline give d = 69.3 / Z = 82-126 px; leaves reaching toward the camera and
# the rows behind spread that to roughly 60-200 px.  A search of 0..223 px covers every
# depth beyond 0.31 m, including the far background (d < 16), which is then matched
# where it really is instead of aliasing onto a wrong in-range disparity.
DEFAULTS: dict = {
    "min_disparity": 0,          # smallest disparity searched, px (may be negative)
    "num_disparities": 224,      # search range width, px; positive multiple of 16 (0..223 here)
    "block_size": 5,             # SGBM matching block side, px; odd, 1..11
    "p1": 8,                     # SGBM penalty for a +-1 px step, as a multiple of channels*block_size**2
    "p2": 32,                    # SGBM penalty for larger jumps, same units; > p1 (OpenCV-sample 8/32;
                                 #   higher smooths more but also rounds off stalk edges)
    "pre_filter_cap": 63,        # clip of SGBM's x-derivative prefilter, 1..63
    "uniqueness_ratio": 10,      # % margin the best cost must win by over the second best, 0..100
    "speckle_window": 100,       # blobs up to this many px that differ from their surroundings are removed; 0 = off
    "speckle_range": 2,          # max disparity step (px) inside one blob for the speckle filter
    "disp12_max_diff": 1,        # SGBM's built-in one-way LR check (from the left cost volume), px; >= 1, as
                                 #   OpenCV reads <= 0 as 1; a value >= num_disparities switches it off
    "mode": "sgbm_3way",         # 'sgbm_3way' (fastest), 'sgbm' (5 paths, ~2x slower) or 'hh' (8 paths, ~6x
                                 #   slower, ~1.2 GB at 1280x960x224); they scored alike on the IUHM pairs
    "lr_check": True,            # compute the right view too and drop pixels the two views disagree on
    "lr_max_diff_px": 1.0,       # largest allowed |d_left(x) - d_right(x - d_left)|, px
    "subpixel": True,            # refine SGBM's 1/16-px output with Lucas-Kanade steps on the images
    "subpixel_window": 7,        # side of the refinement window, px; odd >= 3
    "subpixel_iterations": 3,    # Gauss-Newton steps of the refinement, 1..10
    "row_offset": 0.0,           # right row y + row_offset matches left row y, px; 'auto' = estimate it
                                 #   per pair by phase correlation (for drifting rectification)
    "depth_png_unit_mm": 1.0,    # depth/NAME.png given with the input (used instead of matching): millimetres per
                                 #   stored unit (0.1 for a RealSense D405, 0.2 for TUM RGB-D); a unit that does not
                                 #   fit the stereo pair, where another does, is an error naming the one that fits
}

MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh": cv2.STEREO_SGBM_MODE_HH,
}

# Allowed type per key: int keys reject bool (bool is an int in Python), real keys accept ints.
_INT_KEYS = {"min_disparity", "num_disparities", "block_size", "pre_filter_cap",
             "uniqueness_ratio", "speckle_window", "speckle_range", "disp12_max_diff",
             "subpixel_window", "subpixel_iterations"}
_REAL_KEYS = {"p1", "p2", "lr_max_diff_px", "depth_png_unit_mm"}
_BOOL_KEYS = {"lr_check", "subpixel"}
# Absolute P2 for a colour image must stay well inside int16; results degrade before
# this (e.g. 9x9 blocks with p2 = 48) but beyond it nothing at all is matched.
_P2_MAX = 16000
# Disparity spread (px) within a refinement window above which the window is taken to
# straddle a depth edge.  A slanted surface spans well under this over a 7-15 px
# window (ground at 0.2 px/row: 1.4 px over 7 rows); a stalk edge spans tens of px.
_EDGE_RANGE_PX = 2.0


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, (bool, np.bool_)) and np.isfinite(v)


def validate_params(params: dict) -> list[str]:
    """Check a (possibly partial) parameter dict against DEFAULTS.

    Returns a list of human-readable problems, empty when the parameters are usable;
    every problem is reported, not just the first, so a config validator can show them
    all at once.  Missing keys are fine (they take their DEFAULTS value).
    """
    if not isinstance(params, dict):
        return [f"disparity parameters must be a mapping, got {type(params).__name__}"]
    problems: list[str] = []
    for key in params:
        if key not in DEFAULTS:
            problems.append(f"unknown disparity parameter '{key}' (known: {', '.join(DEFAULTS)})")

    typed_ok: dict = {}
    for key, value in params.items():
        if key in _INT_KEYS:
            ok, want = _is_int(value), "an integer"
        elif key in _REAL_KEYS:
            ok, want = _is_real(value), "a finite number"
        elif key in _BOOL_KEYS:
            ok, want = isinstance(value, (bool, np.bool_)), "true or false"
        elif key == "mode":
            ok, want = isinstance(value, str) and value in MODES, "one of " + ", ".join(MODES)
        elif key == "row_offset":
            ok, want = _is_real(value) or value == "auto", "a number of pixels or 'auto'"
        else:
            continue
        if ok:
            typed_ok[key] = value
        else:
            problems.append(f"disparity parameter '{key}' must be {want}, got {value!r}")

    # Range checks on the merged values, so cross-key rules (p2 > p1) see both sides;
    # each rule fires only when the user set one of its keys.
    p = {**DEFAULTS, **typed_ok}

    def bad(key: str, msg: str) -> None:
        problems.append(f"disparity parameter '{key}' {msg}, got {p[key]!r}")

    if "num_disparities" in typed_ok and (p["num_disparities"] <= 0 or p["num_disparities"] % 16):
        bad("num_disparities", "must be a positive multiple of 16")
    elif "num_disparities" in typed_ok and p["num_disparities"] > 1024:
        # SGBM's cost volume is width × height × this: 1280×960×1024 is already 2.5 GB
        bad("num_disparities", "must be at most 1024")
    if "block_size" in typed_ok and not (1 <= p["block_size"] <= 11 and p["block_size"] % 2 == 1):
        bad("block_size", "must be odd and between 1 and 11")
    if "p1" in typed_ok and p["p1"] < 0:
        bad("p1", "must be >= 0")
    if "depth_png_unit_mm" in typed_ok and not p["depth_png_unit_mm"] > 0:
        bad("depth_png_unit_mm", "must be > 0")
    if ("p1" in typed_ok or "p2" in typed_ok) and not p["p2"] > p["p1"]:
        problems.append(f"disparity parameter 'p2' ({p['p2']!r}) must be greater than 'p1' ({p['p1']!r})")
    # OpenCV accumulates path costs in int16: past this SGBM silently returns no matches.
    p2_abs = p["p2"] * 3 * p["block_size"] ** 2
    if ("p2" in typed_ok or "block_size" in typed_ok) and p2_abs > _P2_MAX:
        problems.append(f"disparity parameters 'p2' x 3 channels x 'block_size'^2 = {p2_abs:g} would overflow "
                        f"OpenCV's 16-bit SGBM costs (max {_P2_MAX}); lower 'p2' or 'block_size'")
    if "pre_filter_cap" in typed_ok and not 1 <= p["pre_filter_cap"] <= 63:
        bad("pre_filter_cap", "must be between 1 and 63")
    if "uniqueness_ratio" in typed_ok and not 0 <= p["uniqueness_ratio"] <= 100:
        bad("uniqueness_ratio", "must be between 0 and 100")
    for key in ("speckle_window", "speckle_range"):
        if key in typed_ok and p[key] < 0:
            bad(key, "must be >= 0")
    if "disp12_max_diff" in typed_ok and p["disp12_max_diff"] < 1:
        bad("disp12_max_diff", "must be >= 1 (OpenCV cannot switch it off; use a value >= num_disparities)")
    if "lr_max_diff_px" in typed_ok and p["lr_max_diff_px"] < 0:
        bad("lr_max_diff_px", "must be >= 0")
    if "subpixel_window" in typed_ok and not (p["subpixel_window"] >= 3 and p["subpixel_window"] % 2 == 1):
        bad("subpixel_window", "must be odd and >= 3")
    if "subpixel_iterations" in typed_ok and not 1 <= p["subpixel_iterations"] <= 10:
        bad("subpixel_iterations", "must be between 1 and 10")
    if "row_offset" in typed_ok and p["row_offset"] != "auto" and abs(p["row_offset"]) > 64:
        bad("row_offset", "must be within +-64 px (is the pair rectified?)")
    return problems


def _merged(params: dict | None) -> dict:
    params = {} if params is None else params
    problems = validate_params(params)
    if problems:
        raise ValueError("; ".join(problems))
    return {**DEFAULTS, **params}


# ----------------------------------------------------------------------------- helpers

def _gray_f32(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img.astype(np.float32)


def estimate_row_offset(left: np.ndarray, right: np.ndarray, max_abs_px: float = 16.0,
                        grid: tuple[int, int] = (3, 4)) -> float:
    """Residual vertical misalignment of a rectified pair, in pixels.

    Returns dy such that right row ``y + dy`` matches left row ``y`` (0.0 when it cannot be told).
    Phase correlation finds the dominant 2-D translation; its horizontal part is some mean
    disparity and is ignored, its vertical part should be 0 for a well-rectified pair. Over the
    whole image a repeated texture (rows of leaves) can win with a false vertical shift (8 px on
    a pair with none), so the whole image's value, the finer one, is taken only where a grid of
    tiles bears it out: within a pixel of their middle half (the tiles differ where the offset
    drifts across the image); else the tiles' median.
    """
    a, b = _gray_f32(left), _gray_f32(right)
    h, w = a.shape
    th, tw = h // grid[0], w // grid[1]
    dys = []
    if th >= 16 and tw >= 16:
        win = cv2.createHanningWindow((tw, th), cv2.CV_32F)
        for i in range(grid[0]):
            for j in range(grid[1]):
                (_, dy), response = cv2.phaseCorrelate(a[i * th:(i + 1) * th, j * tw:(j + 1) * tw],
                                                       b[i * th:(i + 1) * th, j * tw:(j + 1) * tw], win)
                if response >= 0.05 and abs(dy) <= max_abs_px:
                    dys.append(dy)
    if len(dys) < 3:
        return 0.0
    q25, q50, q75 = (float(v) for v in np.percentile(dys, [25, 50, 75]))
    window = cv2.createHanningWindow((w, h), cv2.CV_32F)
    (_, dy), response = cv2.phaseCorrelate(a, b, window)
    return float(dy) if response >= 0.03 and q25 - 1.0 <= dy <= q75 + 1.0 else q50


def _shift_rows(img: np.ndarray, dy: float) -> np.ndarray:
    """Image whose row y holds the input's row y + dy (sub-pixel, bicubic)."""
    m = np.float32([[1, 0, 0], [0, 1, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]),
                          flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _sgbm_left(left: np.ndarray, right: np.ndarray, p: dict) -> np.ndarray:
    """SGBM disparity of ``left`` (float32 px, NaN invalid), defined over the full width.

    SGBM leaves the first min_disparity + num_disparities columns invalid (and, for a
    negative min_disparity, the last -min_disparity ones) because some candidates there
    fall off the right image.  Padding both images with replicated edge columns gives
    those pixels their in-image candidates back; matches that land in the padding,
    x - d < 0 or x - d > W - 1, are removed afterwards.
    """
    channels = 1 if left.ndim == 2 else left.shape[2]
    bs = p["block_size"]
    pad_l = max(p["min_disparity"] + p["num_disparities"], 0)
    pad_r = max(-p["min_disparity"], 0)
    lp = cv2.copyMakeBorder(left, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
    rp = cv2.copyMakeBorder(right, 0, 0, pad_l, pad_r, cv2.BORDER_REPLICATE)
    sgbm = cv2.StereoSGBM_create(
        minDisparity=p["min_disparity"],
        numDisparities=p["num_disparities"],
        blockSize=bs,
        P1=int(round(p["p1"] * channels * bs * bs)),
        P2=int(round(p["p2"] * channels * bs * bs)),
        disp12MaxDiff=p["disp12_max_diff"],
        preFilterCap=p["pre_filter_cap"],
        uniquenessRatio=p["uniqueness_ratio"],
        speckleWindowSize=p["speckle_window"],
        speckleRange=p["speckle_range"],
        mode=MODES[p["mode"]],
    )
    raw = sgbm.compute(lp, rp)[:, pad_l:pad_l + left.shape[1]]
    disp = raw.astype(np.float32) / 16.0
    disp[raw < p["min_disparity"] * 16] = np.nan  # SGBM marks misses with (min_disparity - 1) * 16
    xr = np.arange(disp.shape[1], dtype=np.float32)[None, :] - disp
    with np.errstate(invalid="ignore"):
        disp[(xr < 0) | (xr > disp.shape[1] - 1)] = np.nan  # match outside the right image
    return disp


def _flat_blocks(img: np.ndarray, block: int) -> np.ndarray:
    """Boolean mask of pixels whose block x block window holds no horizontal intensity change at
    all (in any channel): every disparity matches such a block equally well, so SGBM's pick there
    (the smallest disparity, for a constant frame) says nothing about depth."""
    img = img if img.ndim == 3 else img[:, :, None]
    dx = np.abs(np.diff(img.astype(np.int16), axis=1)).max(axis=2).astype(np.uint8)
    dx = np.pad(dx, ((0, 0), (0, 1)), mode="edge")
    return cv2.dilate(dx, np.ones((block, block), np.uint8), borderType=cv2.BORDER_REPLICATE) == 0


def _lr_consistent(disp_l: np.ndarray, disp_r: np.ndarray, max_diff: float) -> np.ndarray:
    """Boolean mask of left pixels whose disparity agrees with the right view's.

    For left pixel x with disparity d the right-view disparity is read at the matched
    column round(x - d); pixels with no valid right value there fail.
    """
    h, w = disp_l.shape
    valid = np.isfinite(disp_l)
    xs = np.arange(w, dtype=np.float32)[None, :]
    xr = np.rint(xs - np.where(valid, disp_l, 0.0)).astype(np.int64)
    inside = valid & (xr >= 0) & (xr < w)
    xr = np.clip(xr, 0, w - 1)
    dr = np.take_along_axis(disp_r, xr, axis=1)
    with np.errstate(invalid="ignore"):
        return inside & (np.abs(disp_l - dr) <= max_diff)


def _speckle_filter(disp: np.ndarray, window: int, step_px: int) -> np.ndarray:
    """Remove connected blobs of <= window pixels (NaN), grouping neighbours within step_px."""
    if window <= 0:
        return disp
    fixed = np.where(np.isfinite(disp), np.rint(disp * 16.0), -32768).clip(-32768, 32767).astype(np.int16)
    cv2.filterSpeckles(fixed, -32768, window, max(int(step_px * 16), 1))
    out = disp.copy()
    out[fixed == -32768] = np.nan
    return out


def _local_normalise(img: np.ndarray, win: int) -> np.ndarray:
    """Zero-mean, unit-contrast image over win x win windows (ZNCC-style).

    Removes the gain and offset differences between two cameras so that the
    brightness-constancy assumption of the refinement holds; the floor on the local
    standard deviation keeps sensor noise in flat areas from being blown up.
    """
    mean = cv2.boxFilter(img, -1, (win, win), borderType=cv2.BORDER_REFLECT)
    sq = cv2.boxFilter(img * img, -1, (win, win), borderType=cv2.BORDER_REFLECT)
    std = np.sqrt(np.maximum(sq - mean * mean, 0.0))
    return (img - mean) / np.maximum(std, 2.0)


def _refine_subpixel(left: np.ndarray, right: np.ndarray, disp: np.ndarray, win: int,
                     iterations: int, max_step: float = 1.0) -> np.ndarray:
    """Sub-pixel disparity by Gauss-Newton minimisation of the windowed SSD.

    The right image is warped by the current disparity with a cubic interpolant and the
    residual r = L - R(x - d) is linearised with g, the mean of the two images'
    horizontal gradients (symmetric / ESM form).  Solving for one disparity per window
    gives  d_new(x) = sum_w(g^2 d - g r) / sum_w(g^2),  i.e. the texture-weighted window
    mean of the corrected disparities.  (Adding the window-mean correction to each
    pixel's own d instead would amplify high-frequency noise at every step.)  Unlike a
    parabola fit on integer costs this has no pull toward whole pixels.

    Returns float32 px.  Pixels whose window has too little texture, or whose refined
    value drifts more than max_step from SGBM's, keep SGBM's value; invalid stay NaN.
    """
    h, w = disp.shape
    valid = np.isfinite(disp)
    if not valid.any():
        return disp
    ln = _local_normalise(_gray_f32(left), win)
    rn = _local_normalise(_gray_f32(right), win)
    gl = cv2.Sobel(ln, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REFLECT)
    gr = cv2.Sobel(rn, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REFLECT)
    mask = valid.astype(np.float32)
    d0 = np.where(valid, disp, 0.0).astype(np.float32)
    d = d0.copy()
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    box = dict(ddepth=-1, ksize=(win, win), normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = None
    for _ in range(iterations):
        mx = xs - d
        warped = cv2.remap(rn, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        gw = cv2.remap(gr, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        g = 0.5 * (gl + gw) * mask
        g2 = g * g
        num = cv2.boxFilter(g2 * d - g * (ln - warped), **box)
        den = cv2.boxFilter(g2, **box)
        d_new = num / np.maximum(den, 1e-6)
        # Keep each step inside the linearisation's reach.
        d = np.where(valid, d + np.clip(d_new - d, -0.5, 0.5), 0.0).astype(np.float32)
    # Keep SGBM's estimate where the window straddles a depth edge (the window mean
    # would blend the two surfaces and move the edge), where it has too little texture
    # for a trustworthy gradient step, or where the refinement ran away.
    kernel = np.ones((win, win), np.uint8)
    local_max = cv2.dilate(np.where(valid, disp, -1e6).astype(np.float32), kernel)
    local_min = cv2.erode(np.where(valid, disp, 1e6).astype(np.float32), kernel)
    smooth = (local_max - local_min) <= _EDGE_RANGE_PX
    textured = den > 0.05 * win * win
    ok = valid & smooth & textured & (np.abs(d - d0) <= max_step)
    out = np.where(ok, d, disp).astype(np.float32)
    out[~valid] = np.nan
    return out


# ----------------------------------------------------------------------------- public API

def compute_disparity(left: np.ndarray, right: np.ndarray, params: dict | None = None) -> np.ndarray:
    """Disparity of a rectified stereo pair, in the left image frame.

    ``left`` and ``right`` are uint8 images of the same shape, gray (H x W) or BGR
    (H x W x 3), rectified so that left pixel (x, y) matches right pixel (x - d, y).
    ``params`` overrides entries of DEFAULTS (ValueError listing every problem if
    invalid).  Returns float32 H x W disparities in pixels, NaN where no trustworthy
    match exists: occluded or LR-inconsistent pixels, speckles, textureless areas (SGBM's
    rejections, and blocks of the left image with no horizontal change at all: a constant or
    clipped region), and pixels whose match would fall outside the right image.
    """
    p = _merged(params)
    left = np.asarray(left)
    right = np.asarray(right)
    if left.shape != right.shape:
        raise ValueError(f"left image is {left.shape} but right image is {right.shape}")
    if left.dtype != np.uint8 or right.dtype != np.uint8:
        raise ValueError(f"images must be uint8, got {left.dtype} and {right.dtype}")
    if not (left.ndim == 2 or (left.ndim == 3 and left.shape[2] in (1, 3))):
        raise ValueError(f"images must be H x W gray or H x W x 3 BGR, got shape {left.shape}")
    if left.ndim == 3 and left.shape[2] == 1:
        left, right = left[:, :, 0], right[:, :, 0]

    dy = estimate_row_offset(left, right) if p["row_offset"] == "auto" else float(p["row_offset"])
    if dy != 0.0:
        right = _shift_rows(right, dy)
    left = np.ascontiguousarray(left)
    right = np.ascontiguousarray(right)

    disp = _sgbm_left(left, right, p)
    disp[_flat_blocks(left, p["block_size"])] = np.nan
    if p["lr_check"]:
        # Right-view disparity: mirrored, the right image becomes a left image whose
        # matches lie at smaller x in the mirrored left image, so the same SGBM applies.
        disp_r = _sgbm_left(np.ascontiguousarray(right[:, ::-1]),
                            np.ascontiguousarray(left[:, ::-1]), p)[:, ::-1]
        disp[~_lr_consistent(disp, disp_r, p["lr_max_diff_px"])] = np.nan
        # The check cuts holes that leave small isolated islands: filter them again.
        disp = _speckle_filter(disp, p["speckle_window"], p["speckle_range"])
    if p["subpixel"]:
        disp = _refine_subpixel(left, right, disp, p["subpixel_window"], p["subpixel_iterations"])
    return disp



def matched_fractions(left: np.ndarray, right: np.ndarray, params: dict | None = None,
                      scale: float = 0.25) -> tuple[float, float]:
    """(share of pixels matched as the pair is given, share matched with both images mirrored), from
    a quick match at ``scale`` of the size (0.2 s at 1280×960). Mirroring both images turns a pair
    whose left and right were swapped into a proper one: on the example row 0.55–0.62 of the pixels
    match the right way round and 0.10–0.14 the wrong way, so a pair that matches far better
    mirrored has its images swapped."""
    p = _merged(params)
    small = {**p, "num_disparities": max(16, int(round(p["num_disparities"] * scale / 16)) * 16),
             "min_disparity": int(round(p["min_disparity"] * scale)), "subpixel": False,
             "block_size": max(3, (int(p["block_size"] * scale) // 2) * 2 + 1),
             # a rig's vertical offset at the same scale ('auto' is estimated on the small pair); mirroring
             # keeps rows, so it holds for both
             "row_offset": p["row_offset"] if p["row_offset"] == "auto" else float(p["row_offset"]) * scale}
    shrink = lambda im: cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    given = compute_disparity(shrink(left), shrink(right), small)
    mirrored = compute_disparity(shrink(cv2.flip(left, 1)), shrink(cv2.flip(right, 1)), small)
    return float(np.isfinite(given).mean()), float(np.isfinite(mirrored).mean())
