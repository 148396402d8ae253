"""Reading and writing disparity maps.

Every map in memory is a float32 H x W array of disparities in pixels, NaN where
invalid.  Problems with a user's file raise PhenoError naming the file.

Formats:
* ``.npy``  - any floating dtype, H x W (or H x W x 1);
* ``.pfm``  - 1-channel ("Pf"), either endianness (sign of the scale line), rows stored
  bottom-up as the PFM spec says; +-inf (Middlebury's "unknown") becomes NaN;
* ``.tif`` / ``.tiff`` - single-channel float32/float64, read with OpenCV;
* depth PNG - uint16, millimetres unless told otherwise (``unit_mm``: 0.1 for a RealSense D405,
  0.2 for TUM RGB-D's 1/5000 m), 0 = invalid, converted with d = fx * B / Z.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import cv2
import numpy as np

from phenocli.atomic import atomic_write
from phenocli.errors import PhenoError

_PFM_DIMS = re.compile(rb"^\s*(\d+)\s+(\d+)\s*$")


def _check_exists(path: Path) -> None:
    if not path.exists():
        raise PhenoError(path, "file not found")
    if not path.is_file():
        raise PhenoError(path, "not a regular file")


def _as_disparity(arr: np.ndarray, path: Path) -> np.ndarray:
    """float32 H x W copy of a loaded array, or PhenoError if it cannot be a disparity map."""
    if arr.dtype.kind != "f":
        hint = " (an OpenCV fixed-point map? divide by 16 and save as float)" if arr.dtype == np.int16 else ""
        raise PhenoError(path, f"disparity must be floating point, got {arr.dtype}{hint}")
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim != 2:
        raise PhenoError(path, f"disparity must be a 2-D H x W array, got shape {arr.shape}")
    if arr.size == 0:
        raise PhenoError(path, "disparity map is empty")
    out = np.array(arr, dtype=np.float32)  # copy: never hand back a view of a file buffer
    out[np.isinf(out)] = np.nan
    finite = out[np.isfinite(out)]
    neg = finite[finite < 0]
    # a few negative codes (-1, -16) mark "no match"; a map of varied negative values is the other
    # convention (right x minus left x), which would read as no depth anywhere
    sample = neg[:100_000]
    if (len(neg) and (finite > 0).sum() < 0.1 * len(neg) and len(np.unique(sample)) > 10
            and np.percentile(sample, 95) - np.percentile(sample, 5) > 2.0):
        raise PhenoError(path, f"{len(neg) / len(finite):.0%} of the disparities are negative: a right-minus-left "
                               "map? phenocli reads left x minus right x (positive); negate it")
    return out


def _read_pfm(path: Path) -> np.ndarray:
    with open(path, "rb") as fh:
        magic = fh.readline().strip()
        if magic == b"PF":
            raise PhenoError(path, "PFM has 3 colour channels ('PF'); a disparity map needs 1 ('Pf')")
        if magic != b"Pf":
            raise PhenoError(path, f"not a PFM file (header {magic[:8]!r}, expected b'Pf')")
        dims = fh.readline()
        m = _PFM_DIMS.match(dims)
        if not m:
            raise PhenoError(path, f"bad PFM size line {dims.strip()[:40]!r}, expected 'WIDTH HEIGHT'")
        width, height = int(m.group(1)), int(m.group(2))
        scale_line = fh.readline()
        try:
            scale = float(scale_line)
        except ValueError:
            raise PhenoError(path, f"bad PFM scale line {scale_line.strip()[:40]!r}") from None
        if scale == 0 or not np.isfinite(scale):
            raise PhenoError(path, f"bad PFM scale {scale} (its sign gives the byte order)")
        dtype = "<f4" if scale < 0 else ">f4"  # negative scale = little-endian
        data = fh.read()
    need = width * height * 4
    if len(data) < need:
        raise PhenoError(path, f"PFM data truncated: {len(data)} bytes for a {width}x{height} map, need {need}")
    arr = np.frombuffer(data, dtype=dtype, count=width * height).reshape(height, width)
    return arr[::-1]  # PFM rows run bottom to top


def read_disparity(path: str | Path) -> np.ndarray:
    """Disparity map from a .npy, .pfm or .tif/.tiff file.

    Returns a float32 H x W array in pixels with NaN where invalid (+-inf is read as
    NaN; other values, including 0 and negatives, are returned as stored).  Raises
    PhenoError naming the file if it is missing, unreadable, not floating point, or
    not 2-D.
    """
    path = Path(path)
    _check_exists(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:  # numpy raises ValueError, OSError, EOFError, UnpicklingError...
            raise PhenoError(path, f"cannot read as .npy: {exc}") from None
        if not isinstance(arr, np.ndarray):
            raise PhenoError(path, "expected one array, not an archive")
    elif suffix == ".pfm":
        try:
            arr = _read_pfm(path)
        except OSError as exc:
            raise PhenoError(path, f"cannot read: {exc.strerror or exc}") from None
    elif suffix in (".tif", ".tiff"):
        arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if arr is None:
            raise PhenoError(path, "cannot read as a TIFF image (corrupt or unsupported)")
    else:
        raise PhenoError(path, f"unsupported disparity format '{path.suffix}' (use .npy, .pfm, .tif or .tiff; "
                               "depth PNGs go through read_depth_png)")
    return _as_disparity(arr, path)


def read_depth_raw(path: str | Path) -> np.ndarray:
    """The stored values of a depth PNG (uint16 H×W, 0 = no depth). PhenoError naming the file if
    it is missing, unreadable, not 16-bit or not single-channel."""
    path = Path(path)
    _check_exists(path)
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if depth is None:
        raise PhenoError(path, "cannot read as an image (corrupt or not a PNG)")
    if depth.dtype != np.uint16:
        raise PhenoError(path, f"depth PNG must be 16-bit, got {depth.dtype}")
    if depth.ndim != 2:
        raise PhenoError(path, f"depth PNG must be single-channel, got {depth.shape[2]} channels")
    return depth


def depth_to_disparity(raw: np.ndarray, fx: float, baseline_m: float, unit_mm: float = 1.0) -> np.ndarray:
    """Disparity (float32 px, NaN where 0) of stored depth values ``raw`` of ``unit_mm`` millimetres
    each: d = fx · B / Z, fx in pixels, B in metres, Z = raw · unit_mm / 1000 m."""
    if not (fx > 0 and baseline_m > 0 and unit_mm > 0):
        raise ValueError(f"fx, baseline and unit must be positive, got fx={fx}, baseline_m={baseline_m}, "
                         f"unit_mm={unit_mm}")
    z_m = raw.astype(np.float32) * np.float32(unit_mm / 1000.0)
    with np.errstate(divide="ignore"):
        disp = np.float32(fx * baseline_m) / z_m
    disp[raw == 0] = np.nan
    return disp


def read_depth_png(path: str | Path, fx: float, baseline_m: float, unit_mm: float = 1.0) -> np.ndarray:
    """Disparity (float32 px, NaN where invalid) from a uint16 depth PNG of ``unit_mm`` mm a unit
    (:func:`depth_to_disparity`). Raises PhenoError naming the file if it is missing, unreadable,
    not 16-bit or not single-channel; ValueError for fx, baseline or unit <= 0.
    """
    return depth_to_disparity(read_depth_raw(path), fx, baseline_m, unit_mm)


# depth units cameras and data sets store, mm: 0.1 (RealSense D405), 0.2 (TUM RGB-D, 1/5000 m), 0.25,
# 0.5, 1 (most: D435, Kinect, ZED), 10 (cm)
DEPTH_UNITS_MM = (0.1, 0.2, 0.25, 0.5, 1.0, 10.0)


def depth_unit_errors(left_gray: np.ndarray, right_gray: np.ndarray, raw: np.ndarray, fx: float,
                      baseline_m: float, units_mm=DEPTH_UNITS_MM, samples: int = 20000,
                      seed: int = 0) -> dict[float, float]:
    """How well a depth PNG in each of ``units_mm`` explains the stereo pair: {unit: median
    |left(x) − right(x − d)|} (grey levels) over textured pixels with a depth, d from the depth in
    that unit; inf for a unit whose disparities send most of them out of the right image.

    Textured: the strongest fifth of the horizontal gradients, where a wrong disparity shows (on a
    flat patch every disparity matches). A depth PNG in another unit than the one assumed scales
    every disparity by the ratio, so at its true unit the error drops to the pair's noise.
    """
    h, w = raw.shape
    lg, rg = left_gray.astype(np.float32), right_gray.astype(np.float32)
    grad = np.abs(cv2.Sobel(lg, cv2.CV_32F, 1, 0, ksize=3))
    ys, xs = np.nonzero((raw > 0) & (grad > 0))
    if ys.size < 100:
        return {u: math.inf for u in units_mm}
    strong = grad[ys, xs] >= np.quantile(grad[ys, xs], 0.8)
    ys, xs = ys[strong], xs[strong]
    if ys.size > samples:
        pick = np.random.default_rng(seed).choice(ys.size, samples, replace=False)
        ys, xs = ys[pick], xs[pick]
    out = {}
    for u in units_mm:
        d = fx * baseline_m / (raw[ys, xs].astype(np.float64) * u / 1000.0)
        xr = xs - d
        ok = (xr >= 0) & (xr <= w - 1)
        if ok.mean() < 0.3:
            out[u] = math.inf
            continue
        x0 = np.floor(xr[ok]).astype(np.int64)
        x1 = np.minimum(x0 + 1, w - 1)
        t = (xr[ok] - x0).astype(np.float32)
        rv = rg[ys[ok], x0] * (1 - t) + rg[ys[ok], x1] * t
        out[u] = float(np.median(np.abs(lg[ys[ok], xs[ok]] - rv)))
    return out


def better_depth_unit(errors: dict[float, float], unit_mm: float, margin: float = 0.5) -> float | None:
    """The unit that explains the pair clearly better than ``unit_mm`` (its error under ``margin``
    times that unit's), or None: only a clear winner, since a pair the depth was not made from (a
    colour camera beside the depth sensor) fits no unit."""
    own = errors.get(unit_mm, math.inf)
    best = min(errors, key=errors.get)
    if not math.isfinite(own):
        # the set unit sends most textured pixels out of the right image (a unit set ten times too
        # small does): name another only when it clearly beats the other units that can be judged,
        # since a pair textured on one side only can do that at its true unit
        others = sorted(v for u, v in errors.items() if u not in (unit_mm, best) and math.isfinite(v))
        if len(others) >= 2 and math.isfinite(errors[best]) and errors[best] < margin * float(np.median(others)):
            return best
        return None
    if best != unit_mm and math.isfinite(errors[best]) and errors[best] < margin * own:
        return best
    return None


def _check_writable(arr: np.ndarray) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim != 2:
        raise ValueError(f"disparity must be 2-D H x W, got shape {arr.shape}")
    return arr.astype(np.float32, copy=False)


def write_disparity_npy(path: str | Path, arr: np.ndarray) -> None:
    """Write a float32 H x W disparity map (px, NaN invalid) to ``path`` atomically."""
    path = Path(path)
    data = _check_writable(arr)
    atomic_write(path, lambda fh: np.save(fh, data, allow_pickle=False))


def write_pfm(path: str | Path, arr: np.ndarray) -> None:
    """Write a 1-channel little-endian PFM (rows bottom-up), atomically.

    NaN is stored as +inf, the "unknown" value Middlebury tools expect; read_disparity
    turns it back into NaN.
    """
    path = Path(path)
    data = _check_writable(arr)
    h, w = data.shape
    body = np.where(np.isnan(data), np.inf, data).astype("<f4")[::-1]

    def write(fh) -> None:
        fh.write(b"Pf\n%d %d\n-1.0\n" % (w, h))
        fh.write(np.ascontiguousarray(body).tobytes())

    atomic_write(path, write)


def check_shape(disparity: np.ndarray, image_shape: tuple[int, ...], path: str | Path | None) -> None:
    """Raise PhenoError naming ``path`` unless the disparity is H x W of the image.

    ``image_shape`` is the image array's shape, (H, W) or (H, W, C).  The message gives
    sizes as width x height, e.g. "disparity is 100×80 but the image is 1280×960".
    """
    ih, iw = tuple(image_shape)[:2]
    if np.ndim(disparity) != 2:
        raise PhenoError(path, f"disparity has shape {np.shape(disparity)}, expected {iw}×{ih} (W×H)")
    dh, dw = np.shape(disparity)
    if (dh, dw) != (ih, iw):
        raise PhenoError(path, f"disparity is {dw}×{dh} but the image is {iw}×{ih}")
