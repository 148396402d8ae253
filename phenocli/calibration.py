"""Stereo calibration: load it in any of the three forms a field rig produces, rectify, give depth.

Everything downstream measures in millimetres through two formulas that only hold on a
*rectified* pair (rows aligned, same intrinsics in both views, zero disparity at infinity)::

    Z = fx * B / d            (metres; d in pixels, B = baseline in metres)
    width = px * Z / fx       (metres; px = width in pixels in the rectified left view)

so this module's job is to turn a calibration file into ``fx, fy, cx, cy`` of the rectified left
camera, the baseline ``B`` in metres, and (when the images are raw) the maps that rectify them.

Accepted inputs (a directory, or the path of a file in it):

(a) ``ros_camera_info``: ``left.yaml`` + ``right.yaml`` (or ``.yml``) as written by the ROS
    ``camera_calibration`` tool (K, D, R = rectification_matrix, P = projection_matrix), or a
    CameraInfo message as ``rostopic echo`` / ``ros2 topic echo`` prints it.
(b) ``opencv_stereo``: ``stereo.yaml/.yml/.xml`` written by ``cv2.FileStorage`` with
    ``M1 D1 M2 D2 R T`` and optionally ``R1 R2 P1 P2 Q`` and the image size.
(c) ``rectified``: a minimal YAML ``fx fy cx cy baseline_m`` (optionally ``image_width``,
    ``image_height``), e.g. ``calib.yaml``, for pairs that are already rectified.

The form is decided from the keys a file holds, not from its name. Every problem with the
input raises :class:`~phenocli.errors.PhenoError` naming the file and the problem in one line.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import threading
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from phenocli.atomic import atomic_write_bytes
from phenocli.errors import PhenoError

FORM_ROS = "ros_camera_info"
FORM_OPENCV = "opencv_stereo"
FORM_RECTIFIED = "rectified"
FORM_NONE = "none"   # no calibration: a run that reads no depth (detect, segment) on images as they are

# Names looked for in a directory, in this order (the first match wins).
_ROS_SUFFIXES = (".yaml", ".yml")
_SINGLE_FILE_NAMES = ("stereo.yaml", "stereo.yml", "stereo.xml", "calib.yaml", "calib.yml")

# Units OpenCV calibrations are commonly written in: T is in the unit of the board's square size.
_UNIT_TO_M = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# A field stereo head's baseline is well under 1 m, so |T| > 1 without units is most likely in cm,
# mm or board squares (OpenCV's sample calibrates with squareSize 1): refuse to guess.
_MAX_UNITLESS_T = 1.0
# Where a principal point may lie, as fractions of the image's width and height, for a file
# without an image size to be taken for the frames' resolution.
_CENTRE_BAND = (0.35, 0.65)  # catches frames 1.5x or 2/3 the calibrated size, too

_DISTORTION_COUNTS = (4, 5, 8, 12, 14)  # what OpenCV's pinhole model accepts
_SUPPORTED_DISTORTION_MODELS = ("plumb_bob", "rational_polynomial")

# Tolerances. Files written by camera_calibration carry 5 decimals for K and P, 8 for R, so two
# values that were equal when written agree far inside these.
_PX_TOL = 1e-4  # pixels: "the same intrinsic value"
_IDENTITY_TOL = 1e-7  # "R is the identity"
_ROTATION_TOL = 1e-3  # how far R·Rᵀ may be from I and still count as a rotation


# --------------------------------------------------------------------------------------------
# The calibration object
# --------------------------------------------------------------------------------------------


def _new_state() -> dict[str, Any]:
    return {"lock": threading.Lock(), "maps": {}}


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A stereo calibration reduced to what depth and width measurement need.

    ``fx, fy, cx, cy`` are the intrinsics of the *rectified* left camera in pixels; ``baseline_m``
    is the distance between the rectified camera centres in metres (> 0). Depth is then
    ``Z = fx * baseline_m / disparity`` (see :meth:`depth_m`).

    When ``needs_rectification`` is true, the raw model ``K1 D1 K2 D2 R1 R2 P1 P2`` (OpenCV
    conventions; the translation column of ``P2`` in metres, ``P2[0,3] = -fx * baseline_m``)
    is kept and :meth:`rectify` remaps raw image pairs; otherwise those fields are None and
    :meth:`rectify` returns its inputs.

    Frozen, with one deliberate exception: when the file gave no image size, the first pair
    passed to :meth:`rectify` (or :meth:`fix_image_size`) fixes ``image_size``; for an OpenCV
    stereo file without ``R1 R2 P1 P2`` that is also when the rectification is computed, so
    until then ``fx, fy, cx, cy`` are NaN (``resolved`` is False) and :meth:`depth_m` refuses.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    image_size: tuple[int, int] | None  # (width, height) in pixels, or None if not known yet
    needs_rectification: bool
    form: str  # FORM_ROS | FORM_OPENCV | FORM_RECTIFIED
    files: tuple[Path, ...] = ()
    sha256: str = ""
    K1: np.ndarray | None = field(default=None, repr=False)
    D1: np.ndarray | None = field(default=None, repr=False)
    K2: np.ndarray | None = field(default=None, repr=False)
    D2: np.ndarray | None = field(default=None, repr=False)
    R1: np.ndarray | None = field(default=None, repr=False)
    R2: np.ndarray | None = field(default=None, repr=False)
    P1: np.ndarray | None = field(default=None, repr=False)
    P2: np.ndarray | None = field(default=None, repr=False)
    # Internal: (R, T, metres-per-T-unit) of an OpenCV stereo file whose rectification waits
    # for the image size.
    _pending: tuple[np.ndarray, np.ndarray, float] | None = field(default=None, repr=False)
    # Internal, never compared or pickled: remap tables per image size, and a lock for them.
    _state: dict[str, Any] = field(init=False, repr=False, default_factory=_new_state)

    def __post_init__(self) -> None:
        if self.needs_rectification and self._pending is None:
            missing = [n for n in ("K1", "D1", "K2", "D2", "R1", "R2", "P1", "P2") if getattr(self, n) is None]
            if missing:
                raise ValueError(f"needs_rectification=True but {', '.join(missing)} not given")

    # pickling (for worker processes): drop the lock and the cached maps
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state.pop("_state", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__["_state"] = _new_state()

    # ---------------------------------------------------------------------------------------

    @property
    def resolved(self) -> bool:
        """True once ``fx, fy, cx, cy`` are known (False only for a pending OpenCV stereo file)."""
        return self._pending is None

    def fix_image_size(self, size: tuple[int, int]) -> None:
        """Fix the image size (width, height) in pixels if it was not known, else check it.

        Computes a pending rectification for it. Raises PhenoError(None, ...) on a mismatch.
        """
        width, height = int(size[0]), int(size[1])
        if self.image_size is not None:
            if self.image_size != (width, height):
                cw, ch = self.image_size
                raise PhenoError(
                    None,
                    f"image size {width}x{height} does not match the calibration's {cw}x{ch} "
                    f"({self._source()})",
                )
            return
        with self._state["lock"]:
            if self.image_size is not None:  # another thread got here first
                return self.fix_image_size((width, height))
            self._check_principal_point(width, height)
            if self._pending is not None:
                R, T, scale = self._pending
                path = self.files[0] if self.files else None
                R1, R2, P1, P2 = _stereo_rectify(path, self.K1, self.D1, self.K2, self.D2, (width, height), R, T)
                P2 = _translation_to_metres(P2, scale)
                self._set(
                    R1=R1, R2=R2, P1=P1, P2=P2,
                    fx=float(P1[0, 0]), fy=float(P1[1, 1]), cx=float(P1[0, 2]), cy=float(P1[1, 2]),
                    baseline_m=_baseline_m(path, P2, "P2 (computed by cv2.stereoRectify)"),
                    _pending=None,
                )
            self._set(image_size=(width, height))

    def _check_principal_point(self, width: int, height: int) -> None:
        """Refuse frames of another resolution than a file without an image size was made for.

        Such a file cannot be checked against the frames' size, but its principal point can: real
        lenses put it within a few per cent of the image centre, while a calibration made at twice
        (or half) the frames' resolution puts it at their corner (or a quarter in). Its fx and cx
        would then be wrong by that factor, and every depth and width with them, without a word.
        """
        K = self.K1 if self._pending is not None else None
        cx, cy = (float(K[0, 2]), float(K[1, 2])) if K is not None else (self.cx, self.cy)
        lo, hi = _CENTRE_BAND
        if lo * width <= cx <= hi * width and lo * height <= cy <= hi * height:
            return
        raise PhenoError(
            None,
            f"the calibration's principal point ({cx:.1f}, {cy:.1f}) px fits images of about "
            f"{2 * cx:.0f}x{2 * cy:.0f}, but the frames are {width}x{height} ({self._source()} gives no image "
            "size): was it made at another resolution? Scale it to the frames, or add image_width/image_height "
            "to the file if it is right",
        )

    def rectify(self, left: np.ndarray, right: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """Return the rectified (left, right) images, same size and dtype as the inputs.

        For an already rectified calibration (or :func:`no_calibration`) the inputs themselves are
        returned. Otherwise both views are remapped (bilinear; pixels from outside the raw image
        are 0) with maps built once per image size. ``right`` None (a left image alone, for a run
        that reads no depth): the left one only. Raises PhenoError(None, ...) if the two images
        differ in size or their size differs from ``image_size``.
        """
        if self.form == FORM_NONE:
            return left, right
        for name, image in (("left", left), ("right", right)):
            if image is not None and (not isinstance(image, np.ndarray) or image.ndim not in (2, 3)):
                raise ValueError(f"{name} image must be a 2-D or 3-D numpy array")
        hl, wl = left.shape[:2]
        if right is not None and right.shape[:2] != (hl, wl):
            raise PhenoError(None, f"left image is {wl}x{hl} but right image is {right.shape[1]}x{right.shape[0]}")
        self.fix_image_size((wl, hl))
        if not self.needs_rectification:
            return left, right
        (l1, l2), (r1, r2) = self._maps((wl, hl))
        return (
            cv2.remap(left, l1, l2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            None if right is None else cv2.remap(right, r1, r2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
        )

    def depth_m(self, disparity: np.ndarray | float) -> np.ndarray:
        """Depth in metres along the rectified left optical axis: ``fx * baseline_m / d``.

        ``disparity`` is in pixels of the rectified pair (left x minus right x). NaN where
        ``d <= 0`` or ``d`` is NaN. Float input keeps its dtype; anything else gives float64.
        """
        if not self.resolved:
            raise PhenoError(
                None,
                f"{self._source()} gives no image size, so the rectified focal length is not known "
                "until the first image pair is rectified (or add image_width/image_height to the file)",
            )
        d = np.asarray(disparity)
        dtype = d.dtype if np.issubdtype(d.dtype, np.floating) else np.dtype(np.float64)
        d = d.astype(dtype, copy=False)
        depth = np.full(d.shape, np.nan, dtype=dtype)
        valid = np.isfinite(d) & (d > 0)
        depth[valid] = (self.fx * self.baseline_m) / d[valid]
        return depth

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary for provenance: form, files, sha256, fx fy cx cy (px), baseline_m,
        image_size [w, h] (or None) and needs_rectification. Unknown values are None."""

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "form": self.form,
            "files": [str(p) for p in self.files],
            "sha256": self.sha256,
            "fx": num(self.fx),
            "fy": num(self.fy),
            "cx": num(self.cx),
            "cy": num(self.cy),
            "baseline_m": num(self.baseline_m),
            "image_size": None if self.image_size is None else list(self.image_size),
            "needs_rectification": self.needs_rectification,
        }

    # ---------------------------------------------------------------------------------------

    def _set(self, **values: Any) -> None:
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def _source(self) -> str:
        return "+".join(str(p) for p in self.files) if self.files else "calibration"

    def _maps(self, size: tuple[int, int]):
        with self._state["lock"]:
            maps = self._state["maps"].get(size)
            if maps is None:
                # Both views get the left view's rectified camera matrix P1[:3,:3]. For files made
                # with CALIB_ZERO_DISPARITY that is P2[:3,:3] anyway; for one that is not (its
                # P2 has another cx) this shifts the right view so that d = fx*B/Z still holds.
                new_k = self.P1[:3, :3]
                maps = (
                    cv2.initUndistortRectifyMap(self.K1, self.D1, self.R1, new_k, size, cv2.CV_16SC2),
                    cv2.initUndistortRectifyMap(self.K2, self.D2, self.R2, new_k, size, cv2.CV_16SC2),
                )
                self._state["maps"][size] = maps
            return maps


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def no_calibration() -> StereoCalibration:
    """The stand-in for a run that reads no depth (``phenocli detect``, ``segment``) on a folder
    without a calibration: images are used as they are (boxes in their own pixels, unrectified),
    every metric value is NaN, and provenance records the form ``none``."""
    nan = math.nan
    return StereoCalibration(nan, nan, nan, nan, nan, None, False, FORM_NONE)


def load_calibration(path: Path | str) -> StereoCalibration:
    """Load a stereo calibration from a directory or a file (see the module docstring).

    Returns a :class:`StereoCalibration`; raises PhenoError naming the file for any bad input.
    """
    path = Path(path)
    if not path.exists():
        raise PhenoError(path, "no such file or directory")
    if path.is_dir():
        return _load_directory(path)
    return _load_file(path)


def _load_directory(directory: Path) -> StereoCalibration:
    left = _first_existing(directory / f"left{s}" for s in _ROS_SUFFIXES)
    right = _first_existing(directory / f"right{s}" for s in _ROS_SUFFIXES)
    if left and right:
        return _load_ros_pair(left, right)
    if left or right:
        have = left or right
        missing = directory / ("right.yaml" if left else "left.yaml")
        raise PhenoError(
            missing, f"not found (next to {have.name}: a ROS camera_info pair needs both left.yaml and right.yaml)"
        )
    single = _first_existing(directory / name for name in _SINGLE_FILE_NAMES)
    if single:
        return _load_file(single)
    raise PhenoError(
        None,
        f"calibration: no calibration found in {directory} "
        "(looked for left.yaml+right.yaml, stereo.yaml/.yml/.xml, calib.yaml/.yml)",
    )


def unused_calibrations(directory: Path | str, calib: StereoCalibration) -> list[Path]:
    """The other calibration files in ``directory`` that loading it passed over for ``calib``'s (a
    ROS pair wins over stereo.yaml, which wins over calib.yaml): two calibrations of one rig in one
    folder may disagree, and which one a run used should not be a surprise."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    names = [f"left{s}" for s in _ROS_SUFFIXES] + [f"right{s}" for s in _ROS_SUFFIXES] + list(_SINGLE_FILE_NAMES)
    used = {Path(f).resolve() for f in calib.files}
    return [directory / n for n in dict.fromkeys(names)
            if (directory / n).is_file() and (directory / n).resolve() not in used]


def _load_file(path: Path) -> StereoCalibration:
    doc, data = _read_document(path)
    form = _detect_form(path, doc)
    if form == FORM_OPENCV:
        return _load_opencv_stereo(path, doc, data)
    if form == FORM_RECTIFIED:
        return _load_rectified(path, doc, data)
    side, partner = _ros_partner(path)
    return _load_ros_pair(path, partner) if side == "left" else _load_ros_pair(partner, path)


def _detect_form(path: Path, doc: dict[str, Any]) -> str:
    if "M1" in doc:
        return FORM_OPENCV
    if "camera_matrix" in doc or "projection_matrix" in doc or _camera_info_message(doc) is not None:
        return FORM_ROS
    if any(k in doc for k in ("P_rect_02", "P_rect_00")) or all(k in doc for k in ("P2", "P3", "Tr")):
        raise PhenoError(
            path,
            "a KITTI calibration file is not read: write a calib.yaml with fx, fy, cx, cy from the left "
            "camera's rectified P (P[0], P[5], P[2], P[6]) and baseline_m = (P_left[3] - P_right[3]) / fx",
        )
    if "fx" in doc or "baseline_m" in doc:
        return FORM_RECTIFIED
    found = ", ".join(sorted(map(str, doc))[:12]) or "none"
    raise PhenoError(
        path,
        "not a stereo calibration: expected OpenCV stereo keys (M1 D1 M2 D2 R T), ROS camera_info "
        f"keys (camera_matrix, projection_matrix, ...) or rectified keys (fx fy cx cy baseline_m); found keys: {found}",
    )


def _ros_partner(path: Path) -> tuple[str, Path]:
    """Which side a ROS camera_info file is (from its name) and the path of the other side."""
    for this, other in (("left", "right"), ("right", "left")):
        for a, b in ((this, other), (this.capitalize(), other.capitalize()), (this.upper(), other.upper())):
            if a in path.name:
                name = path.name.replace(a, b, 1)
                stem, suffix = os.path.splitext(name)
                candidates = [path.parent / name]
                if suffix in _ROS_SUFFIXES:
                    candidates += [path.parent / (stem + s) for s in _ROS_SUFFIXES if s != suffix]
                partner = _first_existing(candidates)
                if partner is None:
                    raise PhenoError(candidates[0], f"not found (needed as the {other} camera for {path})")
                return this, partner
    raise PhenoError(
        path,
        "ROS camera_info file, but its name says neither left nor right, so its partner can't be found "
        "(name them left.yaml and right.yaml, or pass their directory)",
    )


# -- form (a): ROS camera_info pair -------------------------------------------------------------


@dataclass
class _RosCamera:
    path: Path
    data: bytes
    size: tuple[int, int]
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    P: np.ndarray


def _camera_info_message(doc: dict[str, Any]) -> dict[str, Any] | None:
    """A sensor_msgs/CameraInfo message as ``rostopic echo`` (K D R P) or ``ros2 topic echo``
    (k d r p) prints it, in the keys of a camera_calibration file; None when ``doc`` is not one."""
    def get(*names):
        return next((doc[n] for n in names if n in doc), None)

    K, P = get("K", "k"), get("P", "p")
    if K is None or P is None or "width" not in doc or "height" not in doc:
        return None
    D, R = get("D", "d"), get("R", "r")
    return {"image_width": doc["width"], "image_height": doc["height"], "camera_matrix": K,
            "distortion_model": doc.get("distortion_model") or "plumb_bob",
            "distortion_coefficients": [] if D is None else D,
            "rectification_matrix": np.eye(3).ravel().tolist() if R is None else R, "projection_matrix": P}


def _read_ros_camera(path: Path) -> _RosCamera:
    doc, data = _read_document(path)
    doc = _camera_info_message(doc) or doc
    width = _positive_int(path, doc, "image_width")
    height = _positive_int(path, doc, "image_height")
    K = _camera_matrix(path, doc, "camera_matrix")
    model = doc.get("distortion_model", "plumb_bob")  # old files lack it; plumb_bob was the only model
    if model not in _SUPPORTED_DISTORTION_MODELS:
        supported = ", ".join(_SUPPORTED_DISTORTION_MODELS)
        raise PhenoError(path, f"distortion_model {model!r} is not supported (only {supported})")
    D = _distortion(path, doc, "distortion_coefficients")
    R = _rotation(path, doc, "rectification_matrix")
    P = _projection_matrix(path, doc, "projection_matrix")
    return _RosCamera(path, data, (width, height), K, D, R, P)


def _load_ros_pair(left_path: Path, right_path: Path) -> StereoCalibration:
    left = _read_ros_camera(left_path)
    right = _read_ros_camera(right_path)
    if left.size != right.size:
        raise PhenoError(
            right_path,
            f"image size {right.size[0]}x{right.size[1]} differs from {left_path.name}'s {left.size[0]}x{left.size[1]}",
        )
    _check_reference_projection(left_path, left.P, "projection_matrix")
    baseline = _baseline_m(right_path, right.P, "projection_matrix")
    needs = _rectification_needed(left.K, left.D, left.R, left.P, right.K, right.D, right.R, right.P)
    model = dict(K1=left.K, D1=left.D, K2=right.K, D2=right.D, R1=left.R, R2=right.R, P1=left.P, P2=right.P)
    return StereoCalibration(
        fx=float(left.P[0, 0]), fy=float(left.P[1, 1]), cx=float(left.P[0, 2]), cy=float(left.P[1, 2]),
        baseline_m=baseline,
        image_size=left.size,
        needs_rectification=needs,
        form=FORM_ROS,
        files=(left_path, right_path),
        sha256=_sha256(left.data, right.data),
        **(model if needs else {}),
    )


# -- form (b): OpenCV FileStorage stereo file -------------------------------------------------


def _load_opencv_stereo(path: Path, doc: dict[str, Any], data: bytes) -> StereoCalibration:
    K1 = _camera_matrix(path, doc, "M1")
    D1 = _distortion(path, doc, "D1")
    K2 = _camera_matrix(path, doc, "M2")
    D2 = _distortion(path, doc, "D2")
    R = _rotation(path, doc, "R")
    T = _vector(path, doc, "T", (3,)).reshape(3, 1)
    if not np.any(T):
        raise PhenoError(path, "T is [0, 0, 0]: the two cameras would be at the same place (baseline 0)")
    scale = _t_units_to_m(path, doc, T)
    size = _opencv_image_size(path, doc)

    given = [k for k in ("R1", "R2", "P1", "P2") if k in doc]
    if given and len(given) < 4:
        absent = [k for k in ("R1", "R2", "P1", "P2") if k not in doc]
        raise PhenoError(
            path, f"has {' '.join(given)} but not {' '.join(absent)}: give all of R1 R2 P1 P2, or none to have them computed"
        )

    common = dict(form=FORM_OPENCV, files=(path,), sha256=_sha256(data))
    if not given and size is None:
        # The rectified intrinsics depend on the image size (alpha=0 crops to valid pixels), so
        # they wait for the first image. The baseline does not: get it now from any size.
        provisional = (max(1, round(2 * K1[0, 2])), max(1, round(2 * K1[1, 2])))
        _, _, _, P2 = _stereo_rectify(path, K1, D1, K2, D2, provisional, R, T)
        baseline = _baseline_m(path, _translation_to_metres(P2, scale), "P2 (computed by cv2.stereoRectify)")
        nan = float("nan")
        return StereoCalibration(
            fx=nan, fy=nan, cx=nan, cy=nan, baseline_m=baseline, image_size=None, needs_rectification=True,
            K1=K1, D1=D1, K2=K2, D2=D2, _pending=(R, T, scale), **common,
        )

    if given:
        R1 = _rotation(path, doc, "R1")
        R2 = _rotation(path, doc, "R2")
        P1 = _projection_matrix(path, doc, "P1")
        P2 = _projection_matrix(path, doc, "P2")
        what = "P2"
    else:
        R1, R2, P1, P2 = _stereo_rectify(path, K1, D1, K2, D2, size, R, T)
        what = "P2 (computed by cv2.stereoRectify)"
    _check_reference_projection(path, P1, "P1")
    P2 = _translation_to_metres(P2, scale)
    baseline = _baseline_m(path, P2, what)
    needs = _rectification_needed(K1, D1, R1, P1, K2, D2, R2, P2)
    model = dict(K1=K1, D1=D1, K2=K2, D2=D2, R1=R1, R2=R2, P1=P1, P2=P2)
    return StereoCalibration(
        fx=float(P1[0, 0]), fy=float(P1[1, 1]), cx=float(P1[0, 2]), cy=float(P1[1, 2]),
        baseline_m=baseline, image_size=size, needs_rectification=needs,
        **(model if needs else {}), **common,
    )


def _stereo_rectify(path, K1, D1, K2, D2, size, R, T):
    """cv2.stereoRectify with alpha=0 (only valid pixels) and CALIB_ZERO_DISPARITY (same cx)."""
    try:
        R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
            K1, D1, K2, D2, tuple(int(v) for v in size), R, T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
        )
    except cv2.error as exc:
        raise PhenoError(path, f"cv2.stereoRectify failed: {_cv_error_text(exc)}") from None
    if not (np.all(np.isfinite(P1)) and np.all(np.isfinite(P2))):
        raise PhenoError(path, "cv2.stereoRectify gave non-finite projection matrices (degenerate R or T?)")
    return R1, R2, P1, P2


def _t_units_to_m(path: Path, doc: dict[str, Any], T: np.ndarray) -> float:
    """Metres per unit of T, from T_units (or units); refuses to guess when |T| > 1."""
    key = "T_units" if "T_units" in doc else "units" if "units" in doc else None
    if key is None:
        near = [str(k) for k in doc if "unit" in str(k).lower()]
        if near:   # a misspelt key would leave T taken as metres
            raise PhenoError(path, f"has {near[0]!r}, which is not read: the unit of T is given as T_units (m, cm or mm)")
        norm = float(np.linalg.norm(T))
        if norm > _MAX_UNITLESS_T:
            raise PhenoError(
                path,
                f"T has length {norm:.4g} and no T_units: a {norm:.4g} m baseline is unlikely, so T is "
                "probably in mm, cm or calibration-board squares; add T_units: mm (or cm, or m)",
            )
        return 1.0
    unit = doc[key]
    if not isinstance(unit, str) or unit.strip().lower() not in _UNIT_TO_M:
        raise PhenoError(path, f"{key} is {unit!r}; expected 'm', 'cm' or 'mm'")
    return _UNIT_TO_M[unit.strip().lower()]


def _opencv_image_size(path: Path, doc: dict[str, Any]) -> tuple[int, int] | None:
    """(width, height) from image_width/image_height or size/imageSize = [w, h]; None if absent."""
    if "image_width" in doc or "image_height" in doc:
        return _positive_int(path, doc, "image_width"), _positive_int(path, doc, "image_height")
    for key in ("size", "imageSize"):
        if key in doc:
            values = _vector(path, doc, key, (2,))
            width, height = (_as_positive_int(path, f"{key}[{i}]", v) for i, v in enumerate(values))
            return width, height
    return None


# -- form (c): already rectified ------------------------------------------------------------


def _load_rectified(path: Path, doc: dict[str, Any], data: bytes) -> StereoCalibration:
    fx, fy = _number(path, doc, "fx", positive=True), _number(path, doc, "fy", positive=True)
    cx, cy = _number(path, doc, "cx"), _number(path, doc, "cy")
    baseline = _plausible_baseline(path, _number(path, doc, "baseline_m", positive=True), "baseline_m")
    size = None
    if "image_width" in doc or "image_height" in doc:
        size = (_positive_int(path, doc, "image_width"), _positive_int(path, doc, "image_height"))
    return StereoCalibration(
        fx=fx, fy=fy, cx=cx, cy=cy, baseline_m=baseline, image_size=size, needs_rectification=False,
        form=FORM_RECTIFIED, files=(path,), sha256=_sha256(data),
    )


# -- shared geometry checks -----------------------------------------------------------------


def _rectification_needed(K1, D1, R1, P1, K2, D2, R2, P2) -> bool:
    """False only when remapping would change nothing: no distortion, R = I, P[:3,:3] = K for
    both views and both views share the same rectified camera matrix."""
    eye = np.eye(3)
    for K, D, R, P in ((K1, D1, R1, P1), (K2, D2, R2, P2)):
        if np.any(D != 0) or not np.allclose(R, eye, rtol=0, atol=_IDENTITY_TOL):
            return True
        if not np.allclose(P[:3, :3], K, rtol=0, atol=_PX_TOL):
            return True
    return not np.allclose(P1[:3, :3], P2[:3, :3], rtol=0, atol=_PX_TOL)


def _check_reference_projection(path: Path, P: np.ndarray, key: str) -> None:
    """The left view is the reference of the rectified frame, so its P has no translation."""
    if np.any(np.abs(P[:, 3]) > _PX_TOL):
        raise PhenoError(
            path,
            f"{key} has translation column {_fmt_list(P[:, 3])}, expected zeros for the left (reference) camera: "
            "are left and right swapped?",
        )


def _baseline_m(path: Path | None, P2: np.ndarray, key: str) -> float:
    """Baseline in metres from the right view's rectified projection, -P2[0,3] / P2[0,0]."""
    tx, ty, tz = P2[:, 3]
    if abs(ty) > _PX_TOL + 1e-3 * abs(tx) or abs(tz) > 1e-9:
        raise PhenoError(
            path,
            f"{key} has translation column {_fmt_list(P2[:, 3])}: only a horizontal left/right pair "
            "is supported (rectified P2 must have only an x translation)",
        )
    baseline = -tx / P2[0, 0]
    if not math.isfinite(baseline) or baseline <= 0:
        raise PhenoError(
            path,
            f"baseline from {key} is {baseline:.6g} m (-P[0,3]/P[0,0]); it must be > 0: are left and right swapped?",
        )
    return _plausible_baseline(path, float(baseline), f"the baseline from {key}")


MAX_BASELINE_M = 5.0  # no field stereo head is wider: a larger value is millimetres or centimetres


def _plausible_baseline(path: Path | None, baseline_m: float, what: str) -> float:
    """Refuse a baseline that can only be in the wrong unit, rather than report widths 1000× too big."""
    if baseline_m > MAX_BASELINE_M:
        raise PhenoError(path, f"{what} is {baseline_m:.6g} m, more than {MAX_BASELINE_M:g} m: it looks like "
                               "millimetres or centimetres; give it in metres")
    return baseline_m


def _translation_to_metres(P: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1.0:
        return P
    P = P.copy()
    P[:, 3] *= scale
    return P


# --------------------------------------------------------------------------------------------
# Reading documents and typed values
# --------------------------------------------------------------------------------------------


def _read_document(path: Path) -> tuple[dict[str, Any], bytes]:
    """Parse a YAML or OpenCV FileStorage file into a dict; also return its bytes (for sha256).

    OpenCV matrices come back as {'rows', 'cols', 'dt', 'data'}, the layout ROS uses too.
    """
    if not path.is_file():
        raise PhenoError(path, "no such file" if not path.exists() else "not a file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise PhenoError(path, f"cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise PhenoError(path, "not a text file (expected YAML or OpenCV XML/YAML)") from None
    # OpenCV's YAML dialect ('%YAML:1.0', '!!opencv-matrix') is not YAML that PyYAML accepts.
    head = text.lstrip()
    if path.suffix.lower() == ".xml" or head.startswith(("%YAML", "<?xml", "<opencv_storage")) or "!!opencv-" in text:
        doc = _read_filestorage(path)
    else:
        doc = _read_yaml(path, text)
    if doc is None or doc == {}:
        raise PhenoError(path, "file is empty")
    if not isinstance(doc, dict):
        if re.search(r"^\s*cam0\s*=", text, re.M):
            raise PhenoError(
                path,
                "a Middlebury calib.txt is not read: write a calib.yaml with fx = fy = cam0[0,0], cx = cam0[0,2], "
                "cy = cam0[1,2], baseline_m = baseline / 1000 and image_width/image_height = width/height "
                "(a doffs other than 0 is not supported)",
            )
        raise PhenoError(path, f"expected a mapping of keys at the top level, found a {type(doc).__name__}")
    return doc, data


def _read_yaml(path: Path, text: str) -> Any:
    try:
        return yaml.safe_load(text)
    except yaml.composer.ComposerError as exc:
        if "another document" not in str(exc):
            raise PhenoError(path, f"unreadable YAML: {_one_line(exc.problem or str(exc))}") from None
        # several documents: `rostopic echo` ends each message with '---'; the first is the file
        try:
            return next((d for d in yaml.safe_load_all(text) if d is not None), None)
        except yaml.YAMLError as exc2:
            raise PhenoError(path, f"unreadable YAML: {_one_line(str(exc2))}") from None
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = _one_line(exc.problem or exc.context or "syntax error")
        raise PhenoError(path, f"unreadable YAML{where}: {problem}") from None
    except yaml.YAMLError as exc:
        raise PhenoError(path, f"unreadable YAML: {_one_line(str(exc))}") from None


def _read_filestorage(path: Path) -> Any:
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise PhenoError(path, f"cannot read: {exc.strerror or exc}") from None
    try:
        if data.startswith(b"\xef\xbb\xbf"):   # a UTF-8 BOM (Windows editors): OpenCV's parser stops at it
            fs = cv2.FileStorage(data[3:].decode("utf-8", "replace"),
                                 cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        else:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the binding wraps parse errors in SystemError
        cause = exc.__cause__ or exc
        text = str(cause)
        found = re.search(r"\((\d+)\):\s*([^'\n]*)", text)
        if found:
            detail = f" at line {found.group(1)}: {found.group(2).strip()}"
        else:
            detail = f": {_cv_error_text(cause)}"
        raise PhenoError(path, f"unreadable OpenCV FileStorage file{detail}") from None
    try:
        if not fs.isOpened():
            raise PhenoError(path, "cv2.FileStorage cannot open it")
        return _node_to_python(fs.root())
    finally:
        fs.release()


def _node_to_python(node: Any) -> Any:
    if node.isMap():
        return {key: _node_to_python(node.getNode(key)) for key in node.keys()}
    if node.isSeq():
        return [_node_to_python(node.at(i)) for i in range(node.size())]
    if node.isInt():
        return int(node.real())
    if node.isReal():
        return float(node.real())
    if node.isString():
        return node.string()
    return None


def _to_float(path: Path, what: str, value: Any) -> float:
    # bool is an int in Python but 'fx: true' is surely a mistake; numeric strings such as
    # '1e-05' are accepted because YAML 1.1 (PyYAML) reads exponents without a dot as strings.
    if isinstance(value, bool):
        raise PhenoError(path, f"{what} must be a number, got {value!r}")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        with suppress(ValueError):
            return float(value)
    raise PhenoError(path, f"{what} must be a number, got {value!r}")


def _number(path: Path, doc: dict[str, Any], key: str, *, positive: bool = False) -> float:
    if key not in doc:
        raise PhenoError(path, f"missing key '{key}'")
    value = _to_float(path, key, doc[key])
    if not math.isfinite(value):
        raise PhenoError(path, f"{key} is {value} (not a finite number)")
    if positive and value <= 0:
        raise PhenoError(path, f"{key} is {value:g}, must be > 0")
    return value


def _as_positive_int(path: Path, what: str, value: Any) -> int:
    number = _to_float(path, what, value)
    if not math.isfinite(number) or number != int(number) or number <= 0:
        raise PhenoError(path, f"{what} is {value!r}, expected a positive whole number of pixels")
    return int(number)


def _positive_int(path: Path, doc: dict[str, Any], key: str) -> int:
    if key not in doc:
        raise PhenoError(path, f"missing key '{key}'")
    return _as_positive_int(path, key, doc[key])


def _array(path: Path, doc: dict[str, Any], key: str) -> np.ndarray:
    """A numeric value as a 2-D float64 array: {rows, cols, data}, a flat list (1xN) or a list of rows."""
    if key not in doc:
        raise PhenoError(path, f"missing key '{key}'")
    value = doc[key]
    if isinstance(value, dict):
        for part in ("rows", "cols", "data"):
            if part not in value:
                raise PhenoError(path, f"{key}: missing key '{part}'")
        rows = _as_int(path, f"{key}.rows", value["rows"])
        cols = _as_int(path, f"{key}.cols", value["cols"])
        data = value["data"]
        if not isinstance(data, list):
            data = [data]  # FileStorage gives a lone number for a 1-element matrix
        if rows * cols != len(data):
            raise PhenoError(path, f"{key}: rows*cols = {rows}*{cols} = {rows * cols} but data has {len(data)} values")
        flat = [_to_float(path, f"{key}.data[{i}]", v) for i, v in enumerate(data)]
        array = np.array(flat, dtype=np.float64).reshape(rows, cols)
    elif isinstance(value, list):
        if value and all(isinstance(row, list) for row in value):
            if len({len(row) for row in value}) != 1:
                raise PhenoError(path, f"{key}: rows have different lengths")
            array = np.array(
                [[_to_float(path, f"{key}[{i}][{j}]", v) for j, v in enumerate(row)] for i, row in enumerate(value)],
                dtype=np.float64,
            )
        else:
            flat = [_to_float(path, f"{key}[{i}]", v) for i, v in enumerate(value)]
            array = np.array(flat, dtype=np.float64).reshape(1, -1)
    else:
        raise PhenoError(path, f"{key} must be a matrix (rows, cols, data) or a list of numbers, got {value!r}")
    if not np.all(np.isfinite(array)):
        raise PhenoError(path, f"{key} has non-finite values")
    return array


def _as_int(path: Path, what: str, value: Any) -> int:
    number = _to_float(path, what, value)
    if not math.isfinite(number) or number != int(number) or number < 0:
        raise PhenoError(path, f"{what} is {value!r}, expected a whole number >= 0")
    return int(number)


def _matrix(path: Path, doc: dict[str, Any], key: str, shape: tuple[int, int]) -> np.ndarray:
    array = _array(path, doc, key)
    if array.shape == shape:
        return array
    if array.shape[0] == 1 and array.size == shape[0] * shape[1] and not isinstance(doc[key], dict):
        return array.reshape(shape)  # a flat list in row-major order
    raise PhenoError(path, f"{key} is {array.shape[0]}x{array.shape[1]}, expected {shape[0]}x{shape[1]}")


def _vector(path: Path, doc: dict[str, Any], key: str, counts: tuple[int, ...]) -> np.ndarray:
    array = _array(path, doc, key)
    if array.ndim == 2 and min(array.shape) > 1:
        raise PhenoError(path, f"{key} is {array.shape[0]}x{array.shape[1]}, expected a vector")
    if array.size not in counts:
        expected = ", ".join(map(str, counts[:-1])) + " or " + str(counts[-1]) if len(counts) > 1 else str(counts[0])
        raise PhenoError(path, f"{key} has {array.size} elements, expected {expected}")
    return array.ravel()


def _camera_matrix(path: Path, doc: dict[str, Any], key: str) -> np.ndarray:
    K = _matrix(path, doc, key, (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise PhenoError(path, f"{key} has fx = {K[0, 0]:g}, fy = {K[1, 1]:g}; both must be > 0")
    if not np.allclose(K[2], [0, 0, 1], atol=1e-9) or K[1, 0] != 0:
        raise PhenoError(path, f"{key} is not a camera matrix [fx s cx; 0 fy cy; 0 0 1]")
    return K


def _projection_matrix(path: Path, doc: dict[str, Any], key: str) -> np.ndarray:
    P = _matrix(path, doc, key, (3, 4))
    if P[0, 0] <= 0 or P[1, 1] <= 0:
        raise PhenoError(path, f"{key} has fx = {P[0, 0]:g}, fy = {P[1, 1]:g}; both must be > 0")
    if not np.allclose(P[2, :3], [0, 0, 1], atol=1e-9) or P[1, 0] != 0:
        raise PhenoError(path, f"{key} is not a rectified projection matrix [fx 0 cx Tx; 0 fy cy Ty; 0 0 1 0]")
    return P


def _distortion(path: Path, doc: dict[str, Any], key: str) -> np.ndarray:
    array = _array(path, doc, key)
    if array.size == 0:  # ROS writes an empty D for cameras without distortion
        return np.zeros((1, 5))
    return _vector(path, doc, key, _DISTORTION_COUNTS).reshape(1, -1)


def _rotation(path: Path, doc: dict[str, Any], key: str) -> np.ndarray:
    R = _matrix(path, doc, key, (3, 3))
    deviation = float(np.abs(R @ R.T - np.eye(3)).max())
    if deviation > _ROTATION_TOL or np.linalg.det(R) <= 0:
        det = float(np.linalg.det(R))
        raise PhenoError(path, f"{key} is not a rotation matrix (|R·Rᵀ - I| = {deviation:.2g}, det = {det:.3g})")
    return R


# --------------------------------------------------------------------------------------------
# Writing ROS camera_info YAML
# --------------------------------------------------------------------------------------------


def write_ros_camera_info(
    path: Path | str,
    *,
    name: str,
    width: int,
    height: int,
    K: Any,
    D: Any,
    R: Any,
    P: Any,
    distortion_model: str | None = None,
) -> None:
    """Write one camera's calibration as ROS camera_info YAML, atomically (temp file + os.replace).

    Same keys, order and layout as the ROS ``camera_calibration`` tool, but with every number
    written exactly (shortest round-trip decimal) instead of camera_calibration's 5-8 decimals.
    ``K`` 3x3, ``D`` 4/5/8/12/14 coefficients (or none), ``R`` 3x3, ``P`` 3x4 with the
    translation in metres (``P[0,3] = -fx * baseline`` for a right camera). ``distortion_model``
    defaults to 'rational_polynomial' for 8 or more coefficients, else 'plumb_bob'.
    Raises ValueError for wrongly shaped or non-finite arrays.
    """
    path = Path(path)
    K = _checked_array("K", K, (3, 3))
    R = _checked_array("R", R, (3, 3))
    P = _checked_array("P", P, (3, 4))
    D = np.asarray(D, dtype=np.float64).ravel()
    if D.size not in (0, *_DISTORTION_COUNTS) or not np.all(np.isfinite(D)):
        raise ValueError(f"D must hold 0, 4, 5, 8, 12 or 14 finite coefficients, got {D.size}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    model = distortion_model or ("rational_polynomial" if D.size >= 8 else "plumb_bob")
    lines = [
        f"image_width: {int(width)}",
        f"image_height: {int(height)}",
        f"camera_name: {_yaml_scalar(str(name))}",
        "camera_matrix:",
        "  rows: 3",
        "  cols: 3",
        f"  data: {_yaml_list(K)}",
        f"distortion_model: {model}",
        "distortion_coefficients:",
        "  rows: 1",
        f"  cols: {D.size}",
        f"  data: {_yaml_list(D.reshape(1, -1))}",
        "rectification_matrix:",
        "  rows: 3",
        "  cols: 3",
        f"  data: {_yaml_list(R)}",
        "projection_matrix:",
        "  rows: 3",
        "  cols: 4",
        f"  data: {_yaml_list(P)}",
        "",
    ]
    atomic_write_bytes(path, "\n".join(lines).encode("utf-8"))


def _checked_array(what: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.size == shape[0] * shape[1]:
        array = array.reshape(shape)
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise ValueError(f"{what} must be a finite {shape[0]}x{shape[1]} matrix, got shape {np.shape(value)}")
    return array


def _yaml_list(array: np.ndarray) -> str:
    """'[a, b, c,\\n         d, ...]' one matrix row per line, numbers exact and always with a dot
    (PyYAML reads '1e-05' as a string, so no exponent notation)."""
    rows = [", ".join(np.format_float_positional(float(v), trim="0") for v in row) for row in np.atleast_2d(array)]
    return "[" + ",\n         ".join(r for r in rows if r) + "]"


def _yaml_scalar(text: str) -> str:
    # camera_calibration writes the name bare; quote it only if bare YAML would read it back
    # as something else (a number, a bool, or broken by ': ' / '#').
    if re.fullmatch(r"[A-Za-z0-9_./-]+", text):
        with suppress(yaml.YAMLError):
            if yaml.safe_load(text) == text:
                return text
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


# --------------------------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------------------------


def _first_existing(paths) -> Path | None:
    for candidate in paths:
        if candidate.is_file():
            return candidate
    return None


def _sha256(*chunks: bytes) -> str:
    digest = hashlib.sha256()
    for chunk in chunks:
        digest.update(chunk)
    return digest.hexdigest()


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _cv_error_text(exc: BaseException) -> str:
    # 'OpenCV(5.1.0) /io/.../file.cpp:123: error: (-215:Assertion failed) x in function 'f'' -> the tail
    text = _one_line(str(exc))
    found = re.search(r"error: \([-\d]+:[^)]*\)\s*(.*)", text)
    return found.group(1) if found else text


def _fmt_list(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{float(v):g}" for v in values) + "]"
