"""Run a pipeline over an input folder: per-frame stages frame by frame, then the aggregate stages.

This is the file layer around the stages' pure cores. It finds the frames, loads calibration and
detections once, skips per-frame work already done under the same settings (``--force`` redoes it),
records a frame that fails in failures.csv and goes on, and writes every report atomically.
"""

from __future__ import annotations

import copy
import json
import sys
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from . import disparity_io
from .atomic import Throttled, atomic_write_bytes, check_out_folder, without_temp_names
from .batch import abs_source
from .calibration import FORM_NONE, StereoCalibration, load_calibration, no_calibration, unused_calibrations
from .detections import (IMAGE_SIZES, Detection, boxes_found_on, read_detections, read_frame_detections, write_coco,
                         write_frame_detections)
from .errors import EXIT_FAILED_FRAMES, FrameError, PhenoError
from .imagefiles import bit_depth, read_raw, stored_size, to_bgr8
from .inputs import Discovery, Frame, discover, read_frame_positions, read_plots
from .known_failures import listed, mark_first_seen, read_previous, utc_now
from .pipeline import Pipeline
from .reports import (RUN_STATE, atomic_write_csv, atomic_write_json, check_out_is_a_runs, provenance, read_stalks_csv,
                      sha256_file, sha256_listing, typed_stalks)
from .stages import count as count_stage
from .stages import detect as detect_stage
from .stages import disparity as disparity_stage
from .stages import segment as segment_stage
from .stages import width as width_stage
from .traits import plot_traits

FAILURE_COLUMNS = ["frame", "stage", "file", "problem"]
STATE_SAVE_S = 5.0   # seconds between saves of OUT/.phenocli/state.json (and the stems' state) during a run


@dataclass
class RunOptions:
    input: Path
    out: Path
    calib: Path | None = None
    detections: Path | None = None
    force: bool = False
    overlays: bool = False
    dry_run: bool = False
    progress: bool = True
    # (file, problem) found before the run on what it reads (a bag's damage): recorded in
    # failures.csv (stage "extract") and run.json's warnings, and the exit code says so
    source_problems: list[tuple[str, str]] = field(default_factory=list)
    detections_label: str | None = None   # a COCO detections file's stalk category (name or shell pattern)
    accept_known: bool = False    # exit 0 when every failure is one an earlier run recorded (--accept-known)


@dataclass
class RunResult:
    frames: int = 0
    done: int = 0
    skipped_done: int = 0
    failures: list[dict] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    skipped_inputs: int = 0
    source_problems: int = 0       # damage in what the frames came from (a bag cut short)
    new_problems: int | None = None   # failures.csv rows no earlier run recorded (None: not written yet)
    accept_known: bool = False

    @property
    def problems(self) -> int:
        """Rows of failures.csv: failed frames, skipped inputs and damage in the source."""
        return len(self.failures) + self.skipped_inputs + self.source_problems

    @property
    def exit_code(self) -> int:
        """1 when a frame failed or an input was skipped (a cron job must notice), else 0; with
        ``accept_known``, 1 only when one of those is new (not in the failures.csv it replaced)."""
        if not self.problems:
            return 0
        return 0 if self.accept_known and self.new_problems == 0 else 1


def _abs(path) -> str:
    """A path as failures.csv gives it: absolute, as a batch's records do ('' for none)."""
    return abs_source(path) if path else ""


def image_size(calib: StereoCalibration, frames: list[Frame]) -> tuple[int, int]:
    """(height, width) in pixels of the frames: the calibration's, else the first readable left
    image's; (0, 0) when neither is known."""
    if calib.image_size is not None:
        return calib.image_size[1], calib.image_size[0]
    for frame in frames:
        img = cv2.imread(str(frame.left), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)  # as read_raw: no EXIF turn
        if img is not None:
            return img.shape[:2]
    return 0, 0


def load_pair(frame: Frame, calib: StereoCalibration, left_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The frame's rectified left and right images (BGR uint8); right None for a left image alone,
    and with ``left_only`` (a run that reads no depth: the right image is neither read nor needed)."""
    if frame.right is None or left_only:
        raw = read_raw(frame.left)
        left = to_bgr8(raw, bit_depth(raw) if raw.dtype == np.uint16 else 8)
        _check_calibrated_size(frame, left, calib)
        return calib.rectify(left, None)
    raw_l, raw_r = read_raw(frame.left), read_raw(frame.right)
    if raw_l.dtype == raw_r.dtype == np.uint16:
        # one gain for both views of a 16-bit pair: stereo matching compares their intensities
        bits = bit_depth(raw_l, raw_r)
        left, right = to_bgr8(raw_l, bits), to_bgr8(raw_r, bits)
    else:   # 8-bit, or one view 16-bit (converted separately): each by its own bit depth
        left = to_bgr8(raw_l, bit_depth(raw_l) if raw_l.dtype == np.uint16 else 8)
        right = to_bgr8(raw_r, bit_depth(raw_r) if raw_r.dtype == np.uint16 else 8)
    if left.shape != right.shape:
        raise FrameError(frame.right, f"is {right.shape[1]}×{right.shape[0]} but the left image is {left.shape[1]}×{left.shape[0]}")
    _check_calibrated_size(frame, left, calib)
    return calib.rectify(left, right)


def swap_problem(left: np.ndarray, right: np.ndarray, params: dict) -> str | None:
    """Why a rectified pair looks swapped (left image given as the right), or None: it matches far
    better with both images mirrored (:func:`phenocli.stages.disparity.matched_fractions`)."""
    given, mirrored = disparity_stage.matched_fractions(left, right, params)
    if mirrored >= 0.3 and mirrored > 2 * given:
        return f"the stereo pair matches far better with left and right swapped ({mirrored:.0%} of pixels against {given:.0%})"
    return None


def bag_pair_check(params: dict):
    """For a bag's extraction (``extract(check_pair=...)``): a function of the first extracted pair's
    left and right image files and its calibration folder that raises PhenoError when the pair is
    swapped, so a bag with its topics the wrong way round fails before the rest of it is extracted,
    rather than after. A pair it cannot read or rectify is left to the run's own checks."""
    def check(left: Path, right: Path, calibration: Path) -> None:
        try:
            calib = load_calibration(calibration)
            pair = load_pair(Frame(left.stem, left, right), calib)
        except (PhenoError, FrameError):
            return
        if pair[0].shape == pair[1].shape and (problem := swap_problem(pair[0], pair[1], params)):
            raise PhenoError(None, f"{problem} in the first frame extracted: are the --left and --right topics swapped? (its "
                                   "extraction was stopped there)")
    return check


def _check_calibrated_size(frame: Frame, left: np.ndarray, calib: StereoCalibration) -> None:
    """FrameError when the frame's left image is not the size its calibration is for."""
    if calib.image_size is not None and tuple(calib.image_size) != (left.shape[1], left.shape[0]):
        raise FrameError(frame.left, f"is {left.shape[1]}×{left.shape[0]} but the calibration (or, when it names "
                                     f"no size, the first frame) is {calib.image_size[0]}×{calib.image_size[1]}")


def _version() -> str:
    from . import __version__     # read when called: the version of the code that runs
    return __version__


class Run:
    """One pipeline run; see ``run_pipeline``."""

    def __init__(self, pipeline: Pipeline, opts: RunOptions):
        self.pipeline, self.opts = pipeline, opts
        self.out = Path(opts.out)
        check_out_folder(self.out, probe=not opts.dry_run)
        if self.out.resolve() == Path(opts.input).resolve():
            raise PhenoError(self.out, "--out is the input folder: the reports would overwrite its frames.csv, "
                                       "plots.csv and disparity/; give another folder")
        # a run that reads no depth (detect, segment) takes left images alone, and no calibration
        self.disc: Discovery = discover(Path(opts.input), left_only=not pipeline.reads_depth)
        calib_path = Path(opts.calib) if opts.calib else Path(opts.input) / "calibration"
        self.warnings: list[str] = []
        if not pipeline.reads_depth and not opts.calib and not calib_path.exists():
            self.calib = no_calibration()
            self._warn(f"{Path(opts.input)}: no calibration/: boxes are in the images' own pixels, unrectified (a "
                       "width or count run rectifies the frames first: detect those with their calibration)")
        elif not opts.calib and not calib_path.exists():
            raise PhenoError(calib_path, "no such folder: give the calibration with --calib, or put it in "
                                         f"{calib_path} (for a drive of row folders, a calibration/ beside the rows "
                                         "serves every row without one)")
        else:
            self.calib = load_calibration(calib_path)
        self._check_image_size()
        self._check_depth_unit()
        self._check_swapped()
        passed_over = unused_calibrations(calib_path, self.calib)
        if passed_over:
            self._warn(f"{calib_path}: using {' + '.join(p.name for p in self.calib.files)}; "
                       f"{', '.join(p.name for p in passed_over)} beside it not read (keep one calibration per "
                       "folder, or pass the file with --calib)")
        self.reused_disparity: dict[str, dict] = {}   # settings of cached disparity a pipeline without the stage read
        self.detections: dict[str, list[Detection]] | None = None
        self.det_sizes: dict[str, tuple[int, int] | None] | None = None
        self.det_sha = ""
        needs_dets = any(pipeline.params(n) is not None for n in ("segment", "width"))
        if opts.detections is None and needs_dets and pipeline.params("detect") is None:
            default = Path(opts.input) / "detections.json"
            if not default.exists():
                raise PhenoError(Path(opts.input), "this pipeline needs stalk detections: pass --detections FILE "
                                 "(COCO JSON or CSV of boxes), put detections.json in the input folder, "
                                 "or add the detect stage")
            opts.detections = default
        if opts.detections is not None and Path(opts.detections).resolve() == (self.out / "detections.json").resolve():
            raise PhenoError(Path(opts.detections), "is the file this run writes (OUT/detections.json), so the run "
                             "would replace what it reads: give another --out, or run width or count into this "
                             "one without --detections (they reuse the boxes phenocli detect wrote there)")
        check_out_is_a_runs(self.out)      # before the detections file and the models are read
        if opts.detections_label is not None and opts.detections is None:
            raise PhenoError(None, "--label names the stalks' category of a --detections file: give the file")
        if opts.detections is not None:
            # frames skipped for a missing twin may be named too: they are already in failures.csv
            names = {f.name for f in self.disc.frames} | {s.name for s in self.disc.skipped}
            self.detections, info = read_detections(Path(opts.detections), names, opts.detections_label)
            self.det_sha = sha256_file(Path(opts.detections))
            # a COCO file lists the images its tool looked at, with their sizes (None: a CSV)
            self.det_sizes = info.get(IMAGE_SIZES)
            self._check_detection_sizes()
            made_on = boxes_found_on(info)
            if made_on is not None and made_on != self._images_seen():
                self._warn(f"{opts.detections}: its boxes were found on "
                           + ("the images as they are" if made_on == "as-is" else "images rectified by another calibration")
                           + " and this run " + ("uses them as they are" if self._images_seen() == "as-is" else
                                                 "rectifies them") + ": the boxes may be off their stalks")
        self.models: dict[str, tuple] = {}  # kind -> (model, info), loaded before any work
        if self.detections is not None and (pipeline.params("detect") or {}).get("weights"):
            self._warn(f"{pipeline.params('detect')['weights']}: detector weights not used, since the boxes come "
                       f"from {opts.detections}")
        if pipeline.params("detect") is not None and self.detections is None:
            p = pipeline.params("detect")
            self.models["detector"] = detect_stage.load_model(p["weights"], "detector", p["threads"])
        if pipeline.params("segment") is not None:
            p = pipeline.params("segment")
            # detections from a file that all carry masks need no segmenter (unless asked to redo them)
            boxes_only = self.detections is None or any(not d.has_mask for dl in self.detections.values() for d in dl)
            if boxes_only or not p["keep_existing"]:
                self.models["segmenter"] = segment_stage.load_model(p["weights"], "segmenter", p["threads"])
            elif p.get("weights"):
                self._warn(f"{p['weights']}: segmenter weights not used, since every box of {opts.detections} has "
                           "its mask and segment.keep_existing is true")
        for kind, (_, info) in self.models.items():
            if (meta := info.get("meta") or {}).get("complete") is False:
                # the file a training run keeps while it runs: usable, but not what it was meant to give
                self._warn(f"{info['path']}: {kind} weights of a training run that stopped after epoch "
                           f"{meta.get('epochs_run')} of {meta.get('epochs')} (complete: false): finish it with "
                           f"`phenocli train {kind} ... --resume {info['path']}.ckpt`")
        # positions and plots are the count's: a run without it does not read them (a photo folder
        # may hold a frames.csv of its own kind)
        counts = pipeline.params("count") is not None
        self.positions = read_frame_positions(self.disc.frames_csv) if self.disc.frames_csv and counts else {}
        # plots are laid on the row by the frames' positions: without any, plots.csv is not read
        self.plots = read_plots(self.disc.plots_csv) if self.disc.plots_csv and self.positions else None
        if self.disc.frames_csv and counts:
            unplaced = [f.name for f in self.disc.frames if f.name not in self.positions]
            if unplaced and len(unplaced) == len(self.disc.frames) and self.positions:
                # a typo or another drive's file: the row and plot reports would silently be missing
                raise PhenoError(self.disc.frames_csv, f"names none of the input's {len(unplaced)} frame(s) (it has "
                                 f"{sorted(self.positions)[0]!r}, the input {unplaced[0]!r}): is it another folder's?")
            if unplaced:
                self._warn(f"{self.disc.frames_csv}: no position for {len(unplaced)} frame(s), e.g. {unplaced[0]}: "
                           "they are counted per frame but not on the row")
        for note in self.disc.notes:
            self._warn(note)
        before = self._last_input()
        if before is not None and before != str(self.disc.root.resolve()):
            self._warn(f"{self.out} holds the run of another input folder, {before}: its reports are replaced by "
                       f"this one's (give another --out to keep them)")
        if self.disc.plots_csv and counts and not self.positions:
            self._warn(f"{self.disc.plots_csv}: ignored, because no frame has a position (frames.csv)")
        # the files each stage reads besides the outputs of earlier stages (pipeline.STAGE_INPUTS)
        sha = {kind: info["sha256"] for kind, (_, info) in self.models.items()}
        seen = self._images_seen()
        # the label chooses which of the file's boxes are stalks: part of what the outputs come from
        dets_key = self.det_sha + (f"|label {opts.detections_label}" if opts.detections_label is not None else "")
        self.keys = pipeline.stage_keys({
            "disparity": self.calib.sha256,
            "detect": seen + sha.get("detector", "") + dets_key,
            "segment": seen + sha.get("segmenter", "") + dets_key,
            "width": self.calib.sha256 + dets_key,
            "count": self.calib.sha256,
        })
        self.result = RunResult(frames=len(self.disc.frames))
        for file, problem in opts.source_problems:     # printed already, where they were found
            self.warnings.append(f"{file}: {problem}")

    def _images_seen(self) -> str:
        """What the networks see: 'as-is' (images used as they are, by a rectified calibration or by
        none: the same image either way), else the sha256 of the calibration that rectifies them."""
        return self.calib.sha256 if self.calib.needs_rectification else "as-is"

    def _last_input(self) -> str | None:
        """The input folder OUT's run.json names (None for none, or one that cannot be read)."""
        try:
            return str(json.loads((self.out / "run.json").read_text())["inputs"]["folder"])
        except (OSError, ValueError, KeyError, TypeError):
            return None

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        tqdm.write(f"warning: {text}", file=sys.stderr)

    def _depth_unit_mm(self) -> float:
        """Millimetres per stored unit of the input's depth PNGs (the disparity stage's setting)."""
        params = self.pipeline.params("disparity") or disparity_stage.DEFAULTS
        return float(params.get("depth_png_unit_mm", 1.0))

    def _check_depth_unit(self, tries: int = 5) -> None:
        """Depth PNGs in another unit than the one set are a fatal error, found before any work.

        A depth PNG's unit is not in the file, and a wrong one scales every depth and width by the
        ratio without a sign (0.1 mm units read as mm put a 0.65 m stalk at 6.5 m and make it ten
        times as wide). The first frame whose depth PNG the run reads (one without a disparity file,
        in a pipeline that reads disparity) is checked against its stereo pair
        (:func:`phenocli.disparity_io.depth_unit_errors`); a frame that cannot be read is passed
        over for the next, up to ``tries``, and left to fail on its own later.
        """
        if not self.pipeline.reads_depth:
            return
        unit = self._depth_unit_mm()
        units = tuple(sorted(set(disparity_io.DEPTH_UNITS_MM) | {unit}))
        frames = [f for f in self.disc.frames if f.depth is not None and f.disparity is None][:tries]
        for frame in frames:
            try:
                left, right = load_pair(frame, self.calib)
                raw = disparity_io.read_depth_raw(frame.depth)
            except PhenoError:
                continue
            if raw.shape != left.shape[:2]:
                continue
            gray = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (left, right)]
            errors = disparity_io.depth_unit_errors(*gray, raw, self.calib.fx, self.calib.baseline_m, units)
            better = disparity_io.better_depth_unit(errors, unit)
            if better is not None:
                how = (f"--set disparity.depth_png_unit_mm={better:g}" if self.pipeline.params("disparity") is not None
                       else f"add '- disparity: {{depth_png_unit_mm: {better:g}}}' as the pipeline's first stage "
                            "(frames with a depth PNG are not matched)")
                why = " (a RealSense D405 stores 0.1 mm units)" if better == 0.1 else ""
                raise PhenoError(frame.depth, f"its depths fit the stereo pair at {better:g} mm a stored unit, not at "
                                              f"the {unit:g} mm set: {how}{why}")
            return

    def _check_swapped(self, tries: int = 5) -> None:
        """Left and right images swapped (the folders, or the topics) are a fatal error, found before
        any work: the pair then matches far better with both images mirrored
        (:func:`phenocli.stages.disparity.matched_fractions`), and its widths and depths would be
        nonsense reported as ok. The first frame the disparity stage would match is looked at; one
        that cannot be read is passed over for the next, up to ``tries``."""
        params = self.pipeline.params("disparity")
        if params is None:
            return
        for frame in [f for f in self.disc.frames if f.disparity is None and f.depth is None][:tries]:
            try:
                left, right = load_pair(frame, self.calib)
            except PhenoError:
                continue
            if left.shape != right.shape:
                continue
            problem = swap_problem(left, right, params)
            if problem:
                raise PhenoError(frame.left, f"{problem}: are the left/ and right/ images (or the bag's --left/--right "
                                             "topics) swapped?")
            return

    def _check_image_size(self, tries: int = 5) -> None:
        """A calibration for another camera is a fatal error, found before any work.

        Up to ``tries`` readable left images are looked at: one odd frame (a resized copy, a test
        shot) is recorded and skipped later like any bad frame; only when none of them fits the
        calibration is it for another camera.
        """
        if self.calib.form == FORM_NONE:   # no calibration: frames of any size, as they are
            return
        if self.calib.image_size is None:
            # a calibration that names no size takes the frames': the most common of the first few,
            # not simply the first (a preview or test shot that sorts first would fail every real frame)
            sizes = []
            for frame in self.disc.frames:
                img = cv2.imread(str(frame.left), cv2.IMREAD_UNCHANGED)
                if img is not None:
                    sizes.append((img.shape[1], img.shape[0]))
                if len(sizes) == 2 * tries - 1:
                    break
            if sizes:
                self.calib.fix_image_size(max(dict.fromkeys(sizes), key=sizes.count))
            return
        first = None
        for frame in self.disc.frames:
            img = cv2.imread(str(frame.left), cv2.IMREAD_UNCHANGED)
            if img is None:
                continue
            size = (img.shape[1], img.shape[0])
            if size == tuple(self.calib.image_size):
                return
            first = first or (frame.left, size)
            tries -= 1
            if tries == 0:
                break
        if first is not None:
            w, h = self.calib.image_size
            raise PhenoError(self.calib.files[0], f"is for {w}×{h} images but {first[0]} is {first[1][0]}×{first[1][1]}"
                                                  " (and no other frame looked at fits it)")

    @staticmethod
    def _signature(frame: Frame) -> str:
        """Size and modification time of the frame's input files: replaced data is redone."""
        parts = []
        for p in (frame.left, frame.right, frame.disparity, frame.depth):
            if p is not None:
                try:
                    st = p.stat()
                    parts.append(f"{st.st_size}:{st.st_mtime_ns}")
                except OSError:
                    parts.append("missing")
        return "|".join(parts)

    # ---- where per-frame outputs live, and whether they are complete ------------------------------
    def _disparity_out(self, frame: Frame) -> Path:
        return self.out / "disparity" / f"{frame.name}.npy"

    def _stalks_out(self, frame: Frame) -> Path:
        return self.out / "stalks" / f"{frame.name}.csv"

    def _state_path(self) -> Path:
        return self.out / RUN_STATE

    def _load_state(self) -> dict:
        try:
            return json.loads(self._state_path().read_text())
        except (OSError, json.JSONDecodeError):
            return {}

    def _boxes_out(self, frame: Frame) -> Path:
        return self.out / "detections" / f"{frame.name}.boxes.json"

    def _masks_out(self, frame: Frame) -> Path:
        return self.out / "detections" / f"{frame.name}.json"

    def _target(self, stage: str, frame: Frame) -> Path:
        return {"disparity": self._disparity_out, "detect": self._boxes_out, "segment": self._masks_out,
                "width": self._stalks_out}[stage](frame)

    def _is_done(self, stage: str, frame: Frame) -> bool:
        if stage == "disparity" and (frame.disparity or frame.depth):
            # the input brings its own: nothing to compute, but it is checked once against its frame
            return not self.opts.force and self.state.get(stage, {}).get(frame.name) == self._done_key(stage, frame)
        if stage == "detect" and self.detections is not None:
            return True  # detections come from a file
        if self.opts.force or self.state.get(stage, {}).get(frame.name) != self._done_key(stage, frame):
            return False
        return self._target(stage, frame).exists()

    def _done_key(self, stage: str, frame: Frame) -> str:
        key = f"{self.keys[stage]}/{self._signature(frame)}"
        if frame.depth is not None and frame.disparity is None and stage in ("disparity", "width"):
            key += f"/depth unit {self._depth_unit_mm():g} mm"   # pipeline.FRAME_KEYED
        return key

    def _mark_done(self, stage: str, frame: Frame) -> None:
        self.state.setdefault(stage, {})[frame.name] = self._done_key(stage, frame)

    # ---- per-frame stages ------------------------------------------------------------------------
    def _disparity(self, frame: Frame, pair) -> np.ndarray:
        """The frame's disparity: the input's own, else this run's cached one, else computed now."""
        h, w = pair[0].shape[:2]
        if frame.disparity is not None or frame.depth is not None:
            if frame.disparity is not None:
                d, src = disparity_io.read_disparity(frame.disparity), frame.disparity
            else:
                d, src = disparity_io.read_depth_png(frame.depth, self.calib.fx, self.calib.baseline_m,
                                                     self._depth_unit_mm()), frame.depth
            disparity_io.check_shape(d, (h, w), src)
            if self.pipeline.params("disparity") is not None:
                self._mark_done("disparity", frame)
            return d
        cached = self._disparity_out(frame)
        params = self.pipeline.params("disparity")
        if params is not None and not self._is_done("disparity", frame):
            d = disparity_stage.compute_disparity(pair[0], pair[1], params)
            disparity_io.write_disparity_npy(cached, d)
            self._mark_done("disparity", frame)
            # how it was made, for a later pipeline without the disparity stage that reuses it
            self.state.setdefault("disparity_made_with", {})[frame.name] = {
                "inputs": self._signature(frame), "calibration_sha256": self.calib.sha256, "params": params,
                "phenocli": _version()}
            return d
        if cached.exists():
            if params is None:   # made by an earlier run: only for these images and this calibration
                made = self.state.get("disparity_made_with", {}).get(frame.name)
                if made is None:
                    raise FrameError(cached, "no record of the images and settings this disparity was made from: "
                                             "run the disparity stage again")
                if made["inputs"] != self._signature(frame) or made["calibration_sha256"] != self.calib.sha256:
                    raise FrameError(cached, "stale: made from other images or another calibration than this "
                                             "run's; run the disparity stage again")
                if made.get("phenocli") != _version():
                    raise FrameError(cached, f"stale: made by phenocli {made.get('phenocli') or 'before 0.1.0'}, "
                                             f"this is {_version()}; run the disparity stage again")
                self.reused_disparity.setdefault(json.dumps(made["params"], sort_keys=True), made["params"])
            d = disparity_io.read_disparity(cached)
            disparity_io.check_shape(d, (h, w), cached)
            return d
        raise FrameError(frame.left, "no disparity: the input has no disparity/ or depth/ file for it and the "
                                     "pipeline has no disparity stage")

    def _check_detection_sizes(self) -> None:
        """A COCO file made on images of another size (a 640×480 export for 1280×960 frames) is a
        fatal error, found before any work: its boxes would land on the wrong pixels. Only with a
        calibration that gives the size; else each frame is checked against its own image."""
        if self.calib.image_size is None or not self.det_sizes:
            return
        names = {f.name for f in self.disc.frames}
        given = {n: s for n, s in self.det_sizes.items() if s is not None and n in names}
        wrong = {n: s for n, s in given.items() if tuple(s) != tuple(self.calib.image_size)}
        if given and len(wrong) == len(given):
            name, (w, h) = next(iter(wrong.items()))
            cw, ch = self.calib.image_size
            raise PhenoError(Path(self.opts.detections), f"is for {w}×{h} images ({name}), the frames are {cw}×{ch}: "
                             "its boxes would be on the wrong pixels (scale them, or export at the frames' size)")

    def _check_file_frame(self, frame: Frame, shape: tuple[int, int]) -> None:
        """FrameError when the detections file cannot serve ``frame``, whose image the run sees at
        ``shape`` (h, w) px: a COCO file that does not list it (its tool did not look at it: that is
        not "no stalk", which an image listed without annotations is) or lists it at another size."""
        if self.det_sizes is not None:
            if frame.name not in self.det_sizes:
                raise FrameError(Path(self.opts.detections), "does not list this frame in its images: the tool that "
                                 "made it did not look at it (list it without annotations for a frame with no stalk)")
            size = self.det_sizes[frame.name]
            if size is not None and tuple(size) != (shape[1], shape[0]):
                raise FrameError(Path(self.opts.detections), f"lists this frame at {size[0]}×{size[1]}, the image "
                                 f"the run sees is {shape[1]}×{shape[0]}")

    def _file_dets(self, frame: Frame) -> list[Detection]:
        """The detections file's boxes of ``frame`` (checked by :meth:`_check_file_frame` first)."""
        return copy.deepcopy(self.detections.get(frame.name, [])) if self.detections is not None else []

    def _detect(self, frame: Frame, pair) -> list[Detection]:
        """Boxes from the detections file, or from the detector (cached in OUT/detections/)."""
        if self.detections is not None:
            return self._file_dets(frame)
        if self._is_done("detect", frame):
            return read_frame_detections(self._boxes_out(frame))
        dets = detect_stage.detect_frame(self.models["detector"][0], pair[0], self.pipeline.params("detect"))
        write_frame_detections(self._boxes_out(frame), dets)
        self._mark_done("detect", frame)
        return dets

    def _segment(self, frame: Frame, pair, dets: list[Detection] | None) -> list[Detection]:
        """The detections with the segmenter's masks (cached in OUT/detections/NAME.json)."""
        if self._is_done("segment", frame):
            return read_frame_detections(self._masks_out(frame))
        dets = self._file_dets(frame) if dets is None else dets
        model = self.models.get("segmenter", (None, None))[0]
        dets = segment_stage.segment_frame(model, pair[0], dets, self.pipeline.params("segment"))
        write_frame_detections(self._masks_out(frame), dets)
        self._mark_done("segment", frame)
        return dets

    def _width(self, frame: Frame, pair, disparity: np.ndarray, dets: list[Detection] | None) -> pd.DataFrame:
        dets = self._file_dets(frame) if dets is None else dets
        rows, plane = width_stage.measure_frame(dets, disparity, self.calib, self.pipeline.params("width"))
        table = pd.DataFrame(rows, columns=width_stage.COLUMNS)
        table["frame"] = frame.name
        atomic_write_csv(table, self._stalks_out(frame))
        if self.opts.overlays:
            from .overlays import draw_overlay
            h, w = disparity.shape
            img = draw_overlay(pair[0], dets, [d.mask(h, w) for d in dets], table)
            ok, png = cv2.imencode(".png", img)
            atomic_write_bytes(self.out / "overlays" / f"{frame.name}.png", png.tobytes())
        else:   # one drawn under earlier settings would show other widths than stalks.csv now has
            (self.out / "overlays" / f"{frame.name}.png").unlink(missing_ok=True)
        self._mark_done("width", frame)
        return table

    def _frame(self, frame: Frame) -> None:
        stages = [n for n in PER_FRAME if self.pipeline.params(n) is not None]
        overlay_missing = self.opts.overlays and not (self.out / "overlays" / f"{frame.name}.png").exists()
        if all(self._is_done(n, frame) for n in stages) and not overlay_missing:
            self.result.skipped_done += 1
            return
        stage = stages[0]
        try:
            pair = load_pair(frame, self.calib, left_only=not self.pipeline.reads_depth)
            if self.detections is not None:     # a frame the file cannot serve fails before any matching
                stage = next(n for n in stages if n in ("detect", "segment", "width"))
                self._check_file_frame(frame, pair[0].shape[:2])
                stage = stages[0]
            disparity, dets = None, None
            for stage in stages:
                if stage == "disparity":
                    disparity = self._disparity(frame, pair)
                elif stage == "detect":
                    dets = self._detect(frame, pair)
                elif stage == "segment":
                    dets = self._segment(frame, pair, dets)
                elif stage == "width":
                    if disparity is None:
                        disparity = self._disparity(frame, pair)
                    self._width(frame, pair, disparity, dets)
            self.result.done += 1
        except PhenoError as exc:
            self._fail(frame, stage, exc.path, exc.problem)
        except Exception as exc:  # one bad frame must not end a batch of thousands
            last = traceback.extract_tb(exc.__traceback__)[-1]
            text = without_temp_names(" ".join(str(exc).split()))    # one line: OpenCV's messages span several
            self._fail(frame, stage, frame.left, f"{type(exc).__name__}: {text} (at {Path(last.filename).name}:{last.lineno})")

    def _fail(self, frame: Frame, stage: str, path, problem: str) -> None:
        # the file absolute, as a batch's records give it: the same failure reads the same from any working folder
        self.result.failures.append({"frame": frame.name, "stage": stage, "file": _abs(path), "problem": problem})
        # the failing stage and those after it must run again; earlier outputs stay good
        for s in PER_FRAME[PER_FRAME.index(stage):]:
            self.state.get(s, {}).pop(frame.name, None)
        (self.out / "overlays" / f"{frame.name}.png").unlink(missing_ok=True)   # drawn by an earlier run
        tqdm.write(f"{path}: {problem}" if path else problem, file=sys.stderr)

    # ---- aggregate ---------------------------------------------------------------------------------
    def _aggregate(self) -> None:
        failed = {f["frame"] for f in self.result.failures}
        tables = []
        for frame in self.disc.frames:
            p = self._stalks_out(frame)
            if frame.name not in failed and p.exists():
                t = read_stalks_csv(p)
                if len(t):  # a frame without detections has a header only
                    tables.append(t)
        stalks = typed_stalks(pd.concat(tables, ignore_index=True) if tables
                              else pd.DataFrame(columns=width_stage.COLUMNS))
        atomic_write_csv(stalks, self.out / "stalks.csv")
        self.result.outputs.append(self.out / "stalks.csv")
        self._warn_no_ground(stalks)
        outside = stalks[stalks["status"] == "outside_image"]
        if len(outside):
            self._warn(f"{self.opts.detections or 'detections'}: {len(outside)} box(es) lie wholly outside their "
                       f"frame, e.g. in {outside['frame'].iloc[0]} (status outside_image): made for frames of "
                       "another size?")
        params = self.pipeline.params("count")
        if params is None:
            return
        h, w = image_size(self.calib, self.disc.frames)
        frames = pd.DataFrame({
            "frame": [f.name for f in self.disc.frames if f.name not in failed],
            "image_width": w,
        })
        frames["position_m"] = frames["frame"].map(self.positions).astype(float)
        res = count_stage.count(stalks, frames, self.plots, self.calib.fx, self.calib.cx, self.calib.baseline_m, params)
        if "plots" in res:
            res["traits"] = plot_traits(res["plots"])
        for name in COUNT_REPORTS:
            path = self.out / f"{name}.csv"
            if name in res:
                atomic_write_csv(res[name], path)
                self.result.outputs.append(path)
            else:
                path.unlink(missing_ok=True)  # a report from an earlier run must not pass for this one's

    def _warn_no_ground(self, stalks: pd.DataFrame) -> None:
        """A run where most frames find no ground plane measures no width at the set height, and
        exits 0: say so, with the likely causes, rather than leave it to a look at the status column."""
        if not len(stalks):
            return
        by_frame = stalks.groupby("frame")["status"].agg(lambda st: (st == "no_ground").all())
        n, m = int(by_frame.sum()), len(by_frame)
        if n and n >= 0.5 * m:
            g = self.pipeline.params("width")["ground"]
            self._warn(f"no ground plane in {n} of {m} frame(s) with stalks: their widths are over the whole mask, at "
                       f"no known height. Is the camera pitched more than {g['max_tilt_deg']:g}° from level "
                       f"(width.ground.max_tilt_deg), or is there no soil in the lower {g['bottom_fraction']:.0%} of the "
                       "image (width.ground.bottom_fraction)?")

    def _write_detections(self) -> None:
        """OUT/detections.json: every frame's learned boxes and masks, in COCO, for a person or another stage."""
        failed = {f["frame"] for f in self.result.failures}
        own_sizes = self.calib.form == FORM_NONE   # photos as they are: each its own size
        h, w = (0, 0) if own_sizes else image_size(self.calib, self.disc.frames)
        frames, dets = [], {}
        for frame in self.disc.frames:
            if frame.name in failed:
                continue
            src = self._masks_out(frame) if self.pipeline.params("segment") is not None else self._boxes_out(frame)
            if src.exists():
                dets[frame.name] = read_frame_detections(src)
            if own_sizes:
                h, w = stored_size(frame.left) or image_size(self.calib, [frame])
            frames.append((frame.name, str(frame.left.relative_to(self.disc.root)), w, h))
        write_coco(self.out / "detections.json", frames, dets,
                   {"description": f"phenocli {_version()} {self.pipeline.name}", "images": self._images_seen()})
        self.result.outputs.append(self.out / "detections.json")

    def execute(self) -> RunResult:
        self.out.mkdir(parents=True, exist_ok=True)
        started = utc_now()
        previous = read_previous(self.out / "failures.csv")    # read before anything replaces it
        self.state = self._load_state()
        if not self._state_path().is_file():
            # the folder is marked as a run's before its first output, so a run killed at once is
            # still taken for one by the next
            atomic_write_json(self.state, self._state_path())
        per_frame = any(n in PER_FRAME for n, _ in self.pipeline.stages)
        frames = self.disc.frames
        if per_frame:
            # the state grows by about 1 kB a frame: rewritten after every one of 10 000 frames it
            # would cost tens of GB of writes, so it is saved every few seconds, at the end, and when
            # the run is stopped; a kill in between only redoes the frames of those seconds
            save = Throttled(STATE_SAVE_S, lambda: atomic_write_json(self.state, self._state_path()))
            try:
                for frame in tqdm(frames, desc=f"{self.pipeline.name}", unit="frame", disable=not self.opts.progress):
                    self._frame(frame)
                    save.maybe()
            finally:
                save.now()
        if self.pipeline.params("detect") is not None or self.pipeline.params("segment") is not None:
            self._write_detections()
        if self.pipeline.params("width") is not None:
            self._aggregate()
        # the reports in OUT describe this run only: those of stages it does not have are gone
        if self.pipeline.params("count") is None:
            for name in COUNT_REPORTS:
                (self.out / f"{name}.csv").unlink(missing_ok=True)
        if self.pipeline.params("width") is None:
            (self.out / "stalks.csv").unlink(missing_ok=True)
        names = {f.name for f in frames} if self.pipeline.params("width") is not None else set()
        for png in (self.out / "overlays").glob("*.png"):   # frames gone from the input, or no widths now
            if png.stem not in names:
                png.unlink(missing_ok=True)
        if self.pipeline.params("detect") is None and self.pipeline.params("segment") is None:
            (self.out / "detections.json").unlink(missing_ok=True)
        fail = pd.DataFrame(self.result.failures + self._input_rows(), columns=FAILURE_COLUMNS)
        fail, new = mark_first_seen(fail, previous, started)
        self.result.new_problems, self.result.accept_known = int(new.sum()), self.opts.accept_known
        atomic_write_csv(fail, self.out / "failures.csv")
        if len(fail):
            self.result.outputs.append(self.out / "failures.csv")
        listing = [p for f in frames for p in (f.left, f.right, f.disparity, f.depth) if p is not None]
        # paths as absolute ones: a cron job's working folder is not recorded, and provenance must
        # find the files again (the hashes say whether they are still the same)
        config = self.pipeline.to_dict()
        if Path(config["source"]).is_file():
            config["source"] = str(Path(config["source"]).resolve())
        calibration = self.calib.to_dict()
        calibration["files"] = [str(Path(f).resolve()) for f in calibration["files"]]
        prov = provenance(
            config=config,
            weights={kind: {"path": str(Path(info["path"]).resolve()), "sha256": info["sha256"]}
                     for kind, (_, info) in self.models.items()},
            calibration=calibration,
            inputs={
                "folder": str(self.disc.root.resolve()),
                "frames": len(frames),
                "listing_sha256": sha256_listing(listing, self.disc.root),
                "detections": str(Path(self.opts.detections).resolve()) if self.opts.detections else None,
                "detections_sha256": self.det_sha or None,
                "detections_label": self.opts.detections_label,
                "frames_csv_sha256": sha256_file(self.disc.frames_csv) if self.disc.frames_csv else None,
                "plots_csv_sha256": sha256_file(self.disc.plots_csv) if self.disc.plots_csv else None,
            },
        )
        if self.reused_disparity:
            prov["disparity_reused"] = {"note": "disparity computed by an earlier run into this folder, with these "
                                                "settings", "params": list(self.reused_disparity.values())}
        prov["result"] = {"frames": self.result.frames, "processed": self.result.done,
                          "already_done": self.result.skipped_done, "failed": len(self.result.failures),
                          "skipped_inputs": len(self.disc.skipped), "source_problems": len(self.opts.source_problems),
                          "new_problems": self.result.new_problems, "accept_known": self.opts.accept_known,
                          "warnings": self.warnings}
        self.result.skipped_inputs = len(self.disc.skipped)
        self.result.source_problems = len(self.opts.source_problems)
        from .evaluate import clear_stale_evaluation
        if stale := clear_stale_evaluation(self.out, redone=self.result.done > 0):
            self._warn(stale)
        atomic_write_json(prov, self.out / "run.json")
        self.result.outputs.append(self.out / "run.json")
        return self.result

    def _dry_disparity(self, f: Frame) -> tuple[str, bool]:
        """Where a frame's disparity would come from, as :meth:`_disparity` decides ('' when the
        pipeline reads none), and whether the frame would fail for want of one."""
        if not self.pipeline.reads_depth:
            return "", False
        if f.disparity or f.depth:
            return "disparity from input", False
        if self.pipeline.params("disparity") is not None:
            return ("disparity computed" if not self._is_done("disparity", f) else "disparity of an earlier run"), False
        if self._disparity_out(f).exists():
            return "disparity cached by an earlier run (used if made from these images and calibration)", False
        return "no disparity: will fail (no disparity/ or depth/ file, and no disparity stage)", True

    def dry_run(self) -> DryRun:
        cal = ("no calibration (images as they are)" if self.calib.form == FORM_NONE else
               f"calibration {self.calib.form} ({', '.join(map(str, self.calib.files))})")
        lines = [f"input {self.disc.root}: {len(self.disc.frames)} frame(s), {cal}"]
        failing: list[tuple[str, str, str]] = []    # (frame, file, how the problem will begin)
        self.state = self._load_state()
        per_frame = [n for n, _ in self.pipeline.stages if n in PER_FRAME]
        for f in self.disc.frames:
            finished = {n for n in per_frame if self._is_done(n, f)}
            done = per_frame and len(finished) == len(per_frame)
            src, no_disparity = self._dry_disparity(f)
            dets = "" if self.detections is None else f"{len(self.detections.get(f.name, []))} detection(s)"
            unlisted = self.det_sizes is not None and f.name not in self.det_sizes
            if unlisted:
                dets = "not in the detections file's images: will fail"
            if not done and no_disparity:
                failing.append((f.name, _abs(f.left), "no disparity:"))      # as _disparity's FrameError begins
            elif not done and unlisted:
                failing.append((f.name, _abs(self.opts.detections), "does not list this frame in its images"))
            # after a settings change: which stages' outputs stay (a new width height keeps the masks)
            # (the disparity's and a detections file's own source are said beside)
            kept = [n for n in per_frame if n in finished and n != "disparity"
                    and not (n == "detect" and self.detections is not None)]
            redo = [n for n in per_frame if n not in finished]
            stages = f"{', '.join(redo)} (reusing {', '.join(kept)})" if kept and not done else ""
            what = ", ".join(x for x in (stages, src, dets) if x)
            lines.append(f"  {'skip (done)' if done else 'process'}  {f.name}" + (f"  [{what}]" if what else ""))
        for s in self.disc.skipped:
            lines.append(f"  skip  {s.path}: {s.reason}")
        # as the run's exit code would be: a cron job's dry run tells failing frames from a clean night
        foreseen = failing or self.disc.skipped or self.opts.source_problems
        if foreseen and self.opts.accept_known and not self._foreseen_new(failing):
            lines.append(f"  every failure foreseen is in {self.out / 'failures.csv'} already: accepted (--accept-known)")
            foreseen = False
        return DryRun(lines, EXIT_FAILED_FRAMES if foreseen else 0)

    def _input_rows(self) -> list[dict]:
        """failures.csv's rows for what is lost before any frame runs: skipped inputs, and the
        damage of the source the frames came from."""
        return ([{"frame": s.name, "stage": "input", "file": _abs(s.path), "problem": s.reason}
                 for s in self.disc.skipped] +
                [{"frame": "", "stage": "extract", "file": _abs(f), "problem": p} for f, p in self.opts.source_problems])

    def _foreseen_new(self, failing: list[tuple[str, str, str]]) -> bool:
        """Whether a dry run foresees a failure that OUT/failures.csv does not hold yet: a skipped
        input or the source's damage as the run would record it, or a failing frame (frame and file
        as the run would record them, the problem as it would begin)."""
        previous = read_previous(self.out / "failures.csv")
        for row in self._input_rows():
            problem = row.pop("problem")
            if not listed(previous, problem, **row):
                return True
        return not all(listed(previous, begins, exact=False, frame=name, file=file) for name, file, begins in failing)


@dataclass
class DryRun:
    """What a run would do (``lines``, for a person) and the exit code it foresees: 1 when frames
    would fail or inputs be skipped, as far as can be told without reading the images, else 0."""

    lines: list[str]
    exit_code: int


PER_FRAME = ("disparity", "detect", "segment", "width")  # in order; count works on the whole run
COUNT_REPORTS = ("frames", "row_stalks", "plots", "traits")   # OUT/NAME.csv of the count stage


def run_pipeline(pipeline: Pipeline, opts: RunOptions) -> RunResult | DryRun:
    """Run ``pipeline`` on ``opts.input``; with ``dry_run`` return what would be done instead.

    Fatal problems (no frames, bad calibration, bad detections file) raise PhenoError before any work;
    per-frame problems end up in ``result.failures`` and OUT/failures.csv.
    """
    run = Run(pipeline, opts)
    if opts.dry_run:
        return run.dry_run()
    return run.execute()
