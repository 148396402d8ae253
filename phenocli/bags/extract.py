"""``phenocli extract``: a bag to the folder layout every stage reads.

Writes ``OUT/left/NAME.ext`` + ``OUT/right/NAME.ext`` for each stereo pair matched by header
stamp, ``OUT/disparity/NAME.npy`` where the bag carries a ``stereo_msgs/DisparityImage``,
``OUT/calibration/left.yaml`` + ``right.yaml`` from CameraInfo (or a copy of ``--calib``),
``OUT/frames.csv`` (frame, stamp_ns, position_m, stationary; ``stamps.csv`` without positions),
``OUT/failures.csv`` for frames that could not be decoded, ``OUT/plots.csv`` copied from
``NAME.plots.csv`` or ``plots.csv`` beside the bag, and ``OUT/extract.json`` (provenance).

Frame names are the left image's header stamp, ``SECONDS_NANOSECONDS``, so they sort in time and
stay the same whatever window or sampling a rerun uses; a file already there is rewritten only
where the bag now holds other bytes for it (another topic, a bag written again).
CompressedImage payloads are written as they are (no re-encoding), raw images as PNG, so the
folder holds the bag's pixels exactly.

Two passes over the bag: the small topics first (CameraInfo, positions), then the images,
streamed and paired within a bounded window, so memory does not grow with the bag.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from .. import __version__
from ..atomic import atomic_write_bytes
from ..calibration import write_ros_camera_info
from ..errors import PhenoError
from ..inputs import DISPARITY_EXTS, IMAGE_EXTS  # every extension the stages read as a frame
from ..reports import atomic_write_csv, atomic_write_json, sha256_file
from . import images as img_codec
from . import positions as pos
from . import topics as tp
from .reader import Bag

PAIR_WINDOW_NS = 2_000_000_000      # an image waits this long (record time) for its partner
# What an extraction writes from a bag, beyond the phenocli version (which releases bump): a change
# to it makes a rerun read a bag again (every extraction, camera ones too, once) rather than replay
# an earlier extraction. 2: positions can be read at record times (choose_clock).
EXTRACTION = 2
PEEK_IMAGES = 20                    # images whose stamps choose the clock positions are read on
PEEK_TRIES = 1000                   # ... among this many messages, decodable or not


@dataclass
class ExtractOptions:
    """How to turn a bag into frames. Times are seconds from the bag's first message."""

    left: str | None = None
    right: str | None = None
    calib: Path | None = None
    start_s: float | None = None
    end_s: float | None = None
    every: int = 1
    min_travel_m: float = 0.0
    tolerance_s: float = 0.01           # left/right header stamps this close are one pair
    position: str = "auto"              # auto, navsat, odometry, tf or none
    base_frame: str | None = None       # tf child frame (default base_link, base_footprint, base)
    image_format: str = "png"           # for raw images; compressed ones keep their own format
    stationary_speed_m_s: float = 0.02
    progress: bool = False

    def check(self) -> list[str]:
        errs = []
        if not isinstance(self.every, int) or self.every < 1:
            errs.append("--every must be a whole number >= 1")
        if self.min_travel_m < 0:
            errs.append("--min-travel-m must be >= 0")
        if self.tolerance_s <= 0:
            errs.append("--tolerance must be > 0 seconds")
        if self.start_s is not None and self.start_s < 0:
            errs.append("--start must be >= 0 seconds (from the bag's first message)")
        if self.end_s is not None and self.end_s <= 0:
            errs.append("--end must be > 0 seconds (from the bag's first message)")
        if self.start_s is not None and self.end_s is not None and self.end_s <= self.start_s:
            errs.append("--end must be after --start")
        if self.position not in ("auto", "navsat", "odometry", "tf", "none"):
            errs.append("--position must be auto, navsat, odometry, tf or none")
        if self.image_format not in ("png", "tif"):
            errs.append("--image-format must be png or tif (lossless)")
        return errs


@dataclass
class ExtractResult:
    bag: Path
    out: Path
    left_topic: str
    right_topic: str
    pairs: int = 0                      # stereo pairs matched in the window
    written: int = 0                    # frames written now
    existing: int = 0                   # frames already there (rerun)
    sampled_out: int = 0                # pairs dropped by --every / --min-travel-m
    unmatched_left: int = 0
    unmatched_right: int = 0
    disparities: int = 0
    stationary: int = 0
    position_source: str = "none"
    position_clock: str = "none"        # "header" or "record": the clock positions were read on
    calibration: str = "none"
    failures: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    damage: str | None = None

    @property
    def frames(self) -> int:
        return self.written + self.existing


def frame_name(stamp_ns: int) -> str:
    """'1700000000_050000000' from a stamp in ns: sorts in time, unique per left image."""
    return f"{stamp_ns // 1_000_000_000}_{stamp_ns % 1_000_000_000:09d}"


def header_stamp_ns(msg) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(getattr(s, "nanosec", getattr(s, "nsec", 0)))


def begin(bag_path, out, opts: ExtractOptions | None, log: Callable[[str], None] | None, mode: str = "stereo"):
    """(options, OUT as a Path, log, the last extraction's extract.json ({} for none), its payload
    digests where they can be trusted) for an extraction of ``mode`` (``stereo`` or ``camera``),
    after the checks every one starts with: PhenoError for bad options or an OUT holding another
    bag's frames or the other mode's. extract.json is read here only, once."""
    opts = opts or ExtractOptions()
    if errs := opts.check():
        raise PhenoError(None, "; ".join(errs))
    out = Path(out)
    prov = _last_extraction(out)
    _check_owner(out, Path(bag_path), prov)
    had = prov.get("mode", "stereo") if prov else mode
    if had != mode:
        raise PhenoError(out, f"holds a {'camera (--camera)' if had == 'camera' else 'stereo'} extraction, and this "
                              f"is a {'camera' if mode == 'camera' else 'stereo'} one: use another --out")
    digests = prov.get("payload_sha1") if prov else None
    # a raw image's file is the message encoded in the format asked for: another format, another file
    options = prov.get("options") if prov else None
    same_format = isinstance(options, dict) and options.get("image_format", "png") == opts.image_format
    return opts, out, log or (lambda s: None), prov, digests if isinstance(digests, dict) and same_format else {}


def _last_extraction(out: Path) -> dict:
    try:
        prov = json.loads((out / "extract.json").read_text())
    except (OSError, ValueError):
        return {}
    return prov if isinstance(prov, dict) else {}


def payload_digest(m) -> str:
    """sha1 of a message as stored: equal digests mean the same image, so a rerun on a bag that
    changed elsewhere need not decode and re-encode it to know that its file is still right."""
    return hashlib.sha1(m.raw).hexdigest()


def has_file(folder: Path, name: str, exts=IMAGE_EXTS) -> bool:
    """True when ``folder`` holds NAME in one of ``exts``."""
    return any((folder / f"{name}{e}").is_file() for e in exts)


def unique_name(stamp_ns: int, log_ns: int, used: set[str], notes: list[str]) -> str:
    """A frame's name: its header stamp (:func:`frame_name`), or where an earlier image of this run
    had that stamp (an unset or frozen camera clock) the stamp and the (left) image's record time,
    ``STAMP_rRECORD``. The first image of a stamp in the window read keeps the plain name, so with
    repeated stamps a name can stand for another image after the window changes (its file is then
    rewritten, and stages redo it). Added to ``used``; the first repeat adds a note."""
    name = frame_name(stamp_ns)
    if name in used:
        base = name = f"{name}_r{frame_name(log_ns)}"
        k = 1
        while name in used:          # recorded at the same nanosecond too
            name = f"{base}_{k}"
            k += 1
        if not any(n.startswith("header stamps repeat") for n in notes):
            notes.append("header stamps repeat: an image with the stamp of an earlier one is named "
                         "STAMP_rRECORD, with its record time")
    used.add(name)
    return name


def write_if_changed(folder: Path, name: str, data: bytes, ext: str, others=IMAGE_EXTS) -> bool:
    """Write ``folder/NAME.ext`` unless it holds these bytes already (removing NAME's files of other
    extensions); True when written. A bag written again with other pixels under the same stamps,
    or another topic of the same camera clock, replaces what an earlier run wrote."""
    target = folder / f"{name}{ext}"
    for other in others:
        if other != ext and (folder / f"{name}{other}").exists():
            (folder / f"{name}{other}").unlink()
    if target.is_file() and target.stat().st_size == len(data) and target.read_bytes() == data:
        return False
    atomic_write_bytes(target, data)
    return True


def choose_topics(bag: Bag, choose: Callable):
    """``choose(bag.info)``; where it fails on a bag so damaged that no image topic was read, the
    PhenoError says that instead."""
    try:
        return choose(bag.info)
    except PhenoError:
        damage = next((n for n in bag.info.notes if n.startswith("damaged")), None)
        if damage and not any(t.msgtype in (tp.IMAGE, tp.COMPRESSED) for t in bag.info.topics.values()):
            raise PhenoError(bag.path, f"{damage}, before any image message") from None
        raise


def check_start(bag: Bag, opts: ExtractOptions) -> None:
    """PhenoError when ``--start`` lies at or after the end of (what can be read of) the bag."""
    info = bag.info
    if opts.start_s is not None and info.start_ns is not None and info.end_ns is not None \
            and int(opts.start_s * 1e9) >= info.end_ns - info.start_ns:
        damage = next((n for n in info.notes if n.startswith("damaged")), None)
        span = f"{(info.end_ns - info.start_ns) / 1e9:.1f} s"
        raise PhenoError(bag.path, f"--start {opts.start_s:g} s is at or after the end of the bag, which spans {span}"
                                   if damage is None else f"--start {opts.start_s:g} s is at or after the end of "
                                   f"what can be read of the bag ({span}; it is {damage})")


# ---------------------------------------------------------------------------------------------
# pass 1: calibration and positions

def _camera_info_arrays(msg) -> dict:
    def get(*names):
        for n in names:
            if hasattr(msg, n):
                return np.asarray(getattr(msg, n), np.float64)
        raise AttributeError(names[0])
    return {"K": get("k", "K").reshape(3, 3), "D": get("d", "D").ravel(), "R": get("r", "R").reshape(3, 3),
            "P": get("p", "P").reshape(3, 4), "width": int(msg.width), "height": int(msg.height),
            "model": str(msg.distortion_model or "plumb_bob")}


TF_CHILDREN = ("base_link", "base_footprint", "base")
TF_PARENTS = ("odom", "map", "world")


def _camera_infos(bag: Bag, topics: dict[str, str | None], notes: list[str] | None = None) -> dict[str, object]:
    """{'left': msg, 'right': msg}: the first usable CameraInfo on each topic given (a driver can
    publish zeros until its calibration is loaded), else the first that decodes, so the caller can
    say what is wrong with it. A message that does not decode is skipped, with a note."""
    by_topic = {t: side for side, t in topics.items() if t}
    found: dict[str, object] = {}
    first: dict[str, object] = {}
    bad = 0
    for m in bag.messages(by_topic):
        side = by_topic[m.topic]
        if side in found:
            continue
        try:
            msg = bag.decode(m)
        except PhenoError:
            bad += 1
            continue
        first.setdefault(side, msg)
        if _usable_camera_info(msg) is None:
            found[side] = msg
        if len(found) == len(by_topic):
            break
    if notes is not None:
        if bad:
            notes.append(f"{bad} CameraInfo message(s) could not be decoded and were skipped")
        if bag.damage:
            notes.append(f"CameraInfo: reading stopped, {bag.damage}")
    return {**first, **found}


def _read_tracks(bag: Bag, source: str, topic: str, base_frame: str | None, notes: list[str] | None = None):
    """(the Track of one position topic at its header stamps, the same samples at their record
    times), built from compact arrays as messages are decoded (memory: a few numbers per message,
    not the messages). A message that does not decode is skipped, and its topic added to ``notes``
    (once per message)."""
    stamps, logs, a, b, c = [], [], [], [], []
    tfs = []
    frame = (base_frame or "").lstrip("/")
    # the edges that can make the robot's path: to the given frame or a usual base (odom ->
    # base_footprint -> base_link), and between odom, map and world
    children = (frame,) + TF_CHILDREN if frame else TF_CHILDREN
    for m in bag.messages([topic]):
        try:
            msg = bag.decode(m)
        except PhenoError:
            if notes is not None:
                notes.append(m.topic)
            continue
        if source == "navsat":
            stamps.append(header_stamp_ns(msg))
            logs.append(m.log_ns)
            a.append(msg.latitude)
            b.append(msg.longitude)
            c.append(msg.status.status)
        elif source == "odometry":
            stamps.append(header_stamp_ns(msg))
            logs.append(m.log_ns)
            a.append(msg.pose.pose.position.x)
            b.append(msg.pose.pose.position.y)
        else:
            for t in msg.transforms:
                child, parent = t.child_frame_id.lstrip("/"), t.header.frame_id.lstrip("/")
                if child in children or (child in TF_PARENTS and parent in TF_PARENTS):
                    tr, q = t.transform.translation, t.transform.rotation
                    tfs.append((header_stamp_ns(t), m.log_ns, parent, child, tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w))
    if source == "navsat":
        return tuple(pos.track_from_navsat(np.array(t, np.int64), a, b, c) for t in (stamps, logs))
    if source == "odometry":
        return tuple(pos.track_from_odometry(np.array(t, np.int64), a, b) for t in (stamps, logs))
    return tuple(pos.track_from_tf([(tf[k], *tf[2:]) for tf in tfs], child=base_frame) for k in (0, 1))


def _track(bag: Bag, opts: ExtractOptions, res: ExtractResult):
    """:func:`_read_tracks`'s (Track at header stamps, at record times) and the source, or
    (None, 'none'): the first source the bag has (auto) that gives two usable samples, each read
    only when the ones before it failed."""
    info = bag.info
    topics = tp.position_topics(info)
    order = ["navsat", "odometry", "tf"] if opts.position == "auto" else [opts.position]
    for source in order:
        if not topics[source]:
            continue
        bad: list[str] = []
        try:
            tracks = _read_tracks(bag, source, topics[source], opts.base_frame, bad)
        except pos.PositionError as exc:
            res.notes.append(f"{source}: {exc}")
            continue
        finally:
            if bad:
                res.notes.append(f"{source}: {len(bad)} message(s) on {topics[source]} could not be decoded "
                                 "and were skipped")
            if bag.damage:      # an indexed bag's pass over one topic can meet damage the image pass skips
                res.notes.append(f"{source}: reading {topics[source]} stopped, {bag.damage}: positions after it are missing")
        if len(tracks[0].stamps_ns) >= 2:
            return tracks, source
        res.notes.append(f"{source}: fewer than two usable samples")
    if opts.position != "auto":
        why = [n for n in res.notes if n.startswith(f"{opts.position}: ")]
        raise PhenoError(bag.path, f"--position {opts.position}: the bag has no usable {opts.position} data"
                         + (f" ({why[-1][len(opts.position) + 2:]})" if why else ""))
    return None, "none"


def _image_times(bag: Bag, topic: str, lo: int | None, hi: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(header stamps, record times), int64 ns, of the first PEEK_IMAGES images of ``topic`` in the
    window that decode, of at most PEEK_TRIES: enough to tell a camera clock that never ran or runs
    apart from one on the robot's time."""
    header, record = [], []
    for k, m in enumerate(bag.messages([topic], lo, hi)):
        if k >= PEEK_TRIES:
            break
        try:
            msg = bag.decode(m)
        except PhenoError:
            continue
        header.append(header_stamp_ns(msg))
        record.append(m.log_ns)
        if len(header) >= PEEK_IMAGES:
            break
    return np.array(header, np.int64), np.array(record, np.int64)


def _usable_camera_info(msg) -> str | None:
    """Why a CameraInfo cannot be used as a calibration (None when it can): uncalibrated cameras
    publish zeros."""
    try:
        a = _camera_info_arrays(msg)
    except (AttributeError, ValueError) as exc:
        return f"malformed ({exc})"
    if a["width"] <= 0 or a["height"] <= 0:
        return f"image size {a['width']}x{a['height']}"
    if not (np.all(np.isfinite(a["K"])) and np.all(np.isfinite(a["P"]))) or a["K"][0, 0] <= 0 or a["P"][0, 0] <= 0:
        return "no focal length (an uncalibrated camera)"
    return None


def _is_rectified_topic(topic: str) -> bool:
    """image_rect, image_rect_color, image_rect_mono …: the driver has rectified these already;
    image_transport's subtopics (``image_rect_color/compressed``) are the image they are under."""
    parts = tp.image_parts(topic)
    return bool(parts) and "rect" in parts[-1].lower()


def _write_calibration(bag: Bag, infos: dict, opts: ExtractOptions, out: Path, res: ExtractResult) -> None:
    """OUT/calibration/ from --calib or CameraInfo, replaced as a whole so no file of another source
    stays beside it (the loader would prefer a stale left/right pair)."""
    import shutil
    import tempfile
    cal = out / "calibration"
    tmp = Path(tempfile.mkdtemp(prefix=".calibration-", dir=out))
    try:
        if opts.calib is not None:
            src = Path(opts.calib)
            if not src.exists():
                raise PhenoError(src, "calibration does not exist")
            for f in ([src] if src.is_file() else sorted(p for p in src.iterdir() if p.is_file())):
                shutil.copyfile(f, tmp / f.name)
            res.calibration = f"--calib {src}"
        else:
            problems = {side: ("missing" if side not in infos else _usable_camera_info(infos[side]))
                        for side in ("left", "right")}
            bad = {k: v for k, v in problems.items() if v}
            if not bad and float(_camera_info_arrays(infos["right"])["P"][0, 3]) == 0.0:
                # each camera calibrated alone: no baseline, so no depth (ROS puts -fx·B in the right P)
                bad = {"right": "P has no baseline (P[0,3] = 0: the cameras were not calibrated as a stereo pair)"}
            if bad:
                why = "; ".join(f"{k} {v}" for k, v in bad.items())
                res.notes.append(f"no usable CameraInfo ({why}): pass --calib to measure in millimetres")
                return
            # CameraInfo describes the raw camera; images of the *_rect topics are already rectified,
            # and rectifying them again with K, D and R would warp every pixel: write the rectified
            # camera (K from P, no distortion, no rotation) for them
            rectified = _is_rectified_topic(res.left_topic) and _is_rectified_topic(res.right_topic)
            if rectified:
                res.notes.append("images from rectified topics: calibration written as the rectified camera "
                                 "(K from P, no distortion, R = I)")
            for side in ("left", "right"):
                a = _camera_info_arrays(infos[side])
                d = a["D"] if a["D"].size in (0, 4, 5, 8, 12, 14) else a["D"][:5]
                k, r, model = a["K"], a["R"], a["model"]
                if rectified:
                    k, d, r, model = np.asarray(a["P"], float)[:, :3], np.zeros(5), np.eye(3), "plumb_bob"
                try:
                    write_ros_camera_info(tmp / f"{side}.yaml", name=side, width=a["width"], height=a["height"],
                                          K=k, D=d, R=r, P=a["P"], distortion_model=model)
                except ValueError as exc:
                    raise PhenoError(bag.path, f"CameraInfo of the {side} camera: {exc}") from None
            res.calibration = "CameraInfo"
        old = out / ".calibration-old"
        if old.exists():
            shutil.rmtree(old)
        if cal.exists():
            cal.rename(old)
        tmp.rename(cal)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# pass 2: images

def image_bytes(msg, msgtype: str, image_format: str, colour: bool = False) -> tuple[bytes, str]:
    """(file bytes, extension) for one image message; compressed payloads pass through untouched.
    ``colour``: a grey or single-channel image is an ImageDecodeError (for colour-only methods)."""
    if msgtype == tp.COMPRESSED:
        arr = img_codec.compressed_to_array(msg)        # proves the payload decodes
        if colour and not img_codec.is_colour(arr):
            raise img_codec.ImageDecodeError(f"'{msg.format}' holds a grey image, and colour is needed")
        fmt = str(msg.format).lower()
        swapped = "compressed" in fmt and fmt.split("compressed", 1)[1].strip().startswith("rgb")
        if arr.dtype == np.float32:   # compressedDepth 32FC1: metres, which a PNG would round to 8 bits
            raise img_codec.ImageDecodeError(f"'{msg.format}' holds a float depth image, not a camera image")
        if "compresseddepth" in fmt or arr.dtype != np.uint8 or swapped:   # re-encode what was reordered
            ok, buf = cv2.imencode(".png", arr)
            if not ok:
                raise img_codec.ImageDecodeError(f"cannot encode a {arr.dtype} {arr.shape} image as png")
            return buf.tobytes(), ".png"
        data = bytes(np.asarray(msg.data, np.uint8))
        return data, ".png" if data[:4] == b"\x89PNG" else ".jpg"
    arr = img_codec.image_to_array(msg)
    if arr.dtype == np.float32:
        raise img_codec.ImageDecodeError(f"{msg.encoding} is a float image, not a camera image")
    if colour and not img_codec.is_colour(arr):
        raise img_codec.ImageDecodeError(f"{msg.encoding} is a grey image, and colour is needed")
    ok, buf = cv2.imencode("." + image_format, arr)
    if not ok:
        raise img_codec.ImageDecodeError(f"cannot encode a {arr.dtype} {arr.shape} image as {image_format}")
    return buf.tobytes(), "." + image_format


def _check_owner(out: Path, bag_path: Path, last: dict) -> None:
    """Refuse an OUT whose last extraction (``last``, its extract.json) was of another bag: mixing
    two drives would corrupt the counts."""
    try:
        before = last["bag"]["path"]
    except (KeyError, TypeError):
        return
    if before != str(Path(bag_path).resolve()):
        raise PhenoError(out, f"holds frames extracted from another bag ({before}); use another --out")


def frame_files(folder: Path, exts=IMAGE_EXTS) -> list[Path]:
    """The frame files of an extraction's folder: those of ``exts`` (what the stages would read as a
    frame, any of them: a stray NAME.jpeg counts), not hidden (a killed run's temporary files), and
    nothing else a user keeps beside them (a labelling tool's classes.txt)."""
    if not folder.is_dir():
        return []
    return [f for f in folder.iterdir() if f.is_file() and f.suffix.lower() in exts and not f.name.startswith(".")]


def remove_unselected(out: Path, keep: set[str], folders=(("left", IMAGE_EXTS), ("right", IMAGE_EXTS),
                                                           ("disparity", DISPARITY_EXTS))) -> int:
    """Delete the frame files a previous run wrote that this run's window and sampling do not
    select; returns how many frames of the first folder went."""
    n = 0
    for k, (sub, exts) in enumerate(folders):
        for f in frame_files(out / sub, exts):
            if f.stem not in keep:
                f.unlink()
                n += k == 0
    return n


def write_failures(out: Path, failures: list[tuple[str, str]]) -> None:
    """OUT/failures.csv (frame, problem) of an extraction; none left from an earlier run when nothing failed."""
    if failures:
        atomic_write_csv(pd.DataFrame(failures, columns=["frame", "problem"]), out / "failures.csv")
    elif (out / "failures.csv").exists():
        os.remove(out / "failures.csv")


def start_writing(out: Path, last: dict) -> None:
    """Before an extraction writes its first file into ``out``: the last one's record (``last``)
    loses what vouches for the files (its result, digests and fingerprint), so a run killed
    half-way leaves nothing that a rerun would trust; the bag and the mode stay for the ownership
    checks."""
    if last:
        atomic_write_json({k: v for k, v in last.items() if k not in ("result", "payload_sha1", "fingerprint")},
                          out / "extract.json")


def undecodable(log_ns: int, exc: Exception) -> tuple[str, str]:
    """The failures.csv row of a message that cannot be deserialised: it has no frame name (its
    header is what could not be read), so the record time goes in the problem."""
    return "", f"message recorded at {frame_name(log_ns)}: {exc}"


def extract(bag_path: Path | str, out: Path | str, opts: ExtractOptions | None = None,
            log: Callable[[str], None] | None = None,
            check_pair: Callable[[Path, Path, Path], None] | None = None) -> ExtractResult:
    """Extract one bag into ``out``; return what was written and what was not.

    ``check_pair(left file, right file, OUT/calibration)`` is called on the first pair written,
    when the bag brings no disparity of its own: a PhenoError it raises (a swapped pair) stops the
    extraction there, named after the bag.

    PhenoError (one line, naming the bag) for a bag that cannot be opened, topics that are not
    there, an OUT holding another bag's frames, or bad options. A frame that cannot be decoded is
    recorded in failures.csv and skipped; damage part-way through the bag ends extraction there
    with everything before it kept (:attr:`ExtractResult.damage`). OUT ends up holding exactly the
    frames this run selects.
    """
    t_start = time.time()
    opts, out, log, last, before = begin(bag_path, out, opts, log)
    again = _unchanged(out, Path(bag_path), opts, last)
    if again is not None:
        log(f"extract: {again.frames} frame(s) in {out}")     # its notes say why the bag was not read
        return again
    start_writing(out, last)
    with Bag(bag_path) as bag:
        info = bag.info
        left_t, right_t = choose_topics(bag, lambda i: tp.choose_stereo(i, opts.left, opts.right))
        res = ExtractResult(Path(bag_path), out, left_t, right_t)
        check_start(bag, opts)
        res.notes += [n for n in info.notes if not n.startswith("damaged")]   # damage is reported once, below
        infos = _camera_infos(bag, {"left": tp.camera_info_for(info, left_t),
                                    "right": tp.camera_info_for(info, right_t)}, res.notes)
        tracks, res.position_source = _track(bag, opts, res) if opts.position != "none" else (None, "none")
        if opts.min_travel_m > 0 and tracks is None:
            res.notes.append("--min-travel-m ignored: the bag has no positions")
        out.mkdir(parents=True, exist_ok=True)
        _write_calibration(bag, infos, opts, out, res)

        t0 = info.start_ns or 0
        lo = None if opts.start_s is None else t0 + int(opts.start_s * 1e9)
        hi = None if opts.end_s is None else t0 + int(opts.end_s * 1e9)
        track = None
        if tracks is not None:
            res.position_clock, why = pos.choose_clock(*tracks, *_image_times(bag, left_t, lo, hi))
            track = tracks[pos.CLOCKS.index(res.position_clock)]
            if why:
                res.notes.append(why)
        disp_t = tp.first_of(info, tp.DISPARITY)
        tol = int(opts.tolerance_s * 1e9)
        pending = {left_t: {}, right_t: {}}              # stamp -> [(log_ns, (msgtype, decoded))], at most PAIR_WINDOW_NS old
        pending_disp: dict[int, tuple[int, object]] = {}  # stamp -> (log_ns, decoded DisparityImage)
        recent: dict[int, tuple[int, str]] = {}          # stamp of frames kept -> (log_ns, name), for late disparity
        kept: list[tuple[str, int, int]] = []            # (frame, stamp, time on the position clock) of frames in the output
        used_names: set[str] = set()
        last_kept_pos = None
        pair_index = 0
        (out / "left").mkdir(exist_ok=True)
        (out / "right").mkdir(exist_ok=True)

        bar = None
        if opts.progress:
            from tqdm import tqdm
            bar = tqdm(total=info.size_bytes, unit="B", unit_scale=True, desc=f"extract {Path(bag_path).name}",
                       dynamic_ncols=True)

        digests: dict[str, str] = {}                     # "left/NAME" -> payload digest of what is there now
        to_check = check_pair if not disp_t and (out / "calibration").is_dir() else None

        def write_disparity(name: str, ditem) -> None:
            dmsg, dig = ditem
            rel = f"disparity/{name}"
            if before.get(rel) != dig or not (out / f"{rel}.npy").is_file():
                try:
                    d, _f, _t = img_codec.disparity_to_array(dmsg)
                except img_codec.ImageDecodeError as exc:
                    res.failures.append((name, f"{disp_t}: {exc}"))
                    return
                write_if_changed(out / "disparity", name, _npy_bytes(d), ".npy", DISPARITY_EXTS)
            digests[rel] = dig
            res.disparities += 1

        def nearest(table: dict, stamp: int):
            best = min(table, key=lambda s: abs(s - stamp), default=None)
            return best if best is not None and abs(best - stamp) <= tol else None

        def flush_old(now_ns: int) -> None:
            for topic, side in pending.items():
                for st in [s for s, q in side.items() if q[0][0] < now_ns - PAIR_WINDOW_NS]:
                    n_old = len(side.pop(st))
                    if topic == left_t:
                        res.unmatched_left += n_old
                    else:
                        res.unmatched_right += n_old
            for table in (pending_disp, recent):
                for st in [s for s, (lg, _) in table.items() if lg < now_ns - PAIR_WINDOW_NS]:
                    del table[st]

        def handle_pair(stamp: int, lmsg, rmsg, log_ns: int, left_log_ns: int) -> None:
            nonlocal pair_index, last_kept_pos, to_check
            pair_index += 1
            res.pairs += 1
            name = unique_name(stamp, left_log_ns, used_names, res.notes)
            at = left_log_ns if res.position_clock == "record" else stamp
            if (pair_index - 1) % opts.every:
                res.sampled_out += 1
                return
            if opts.min_travel_m > 0 and track is not None:
                p = float(pos.positions_at(track, np.array([at]))[0])
                if np.isfinite(p):
                    if last_kept_pos is not None and abs(p - last_kept_pos) < opts.min_travel_m:
                        res.sampled_out += 1
                        return
                    last_kept_pos = p
            same = all(before.get(f"{side}/{name}") == item[2] and has_file(out / side, name)
                       for side, item in (("left", lmsg), ("right", rmsg)))
            if same:          # the messages of the files there: nothing to decode
                res.existing += 1
            else:
                try:
                    lbytes, lext = image_bytes(lmsg[1], lmsg[0], opts.image_format)
                except img_codec.ImageDecodeError as exc:
                    res.failures.append((name, f"{left_t}: {exc}"))
                    return
                try:
                    rbytes, rext = image_bytes(rmsg[1], rmsg[0], opts.image_format)
                except img_codec.ImageDecodeError as exc:
                    res.failures.append((name, f"{right_t}: {exc}"))
                    return
                # right first: a frame counts as there once its left image exists
                changed = write_if_changed(out / "right", name, rbytes, rext)
                if write_if_changed(out / "left", name, lbytes, lext) or changed:
                    res.written += 1
                else:
                    res.existing += 1
            digests[f"left/{name}"], digests[f"right/{name}"] = lmsg[2], rmsg[2]
            kept.append((name, stamp, at))
            if to_check is not None:
                check, to_check = to_check, None
                files = [next((out / side).glob(f"{name}.*"), None) for side in ("left", "right")]
                if None not in files:
                    try:
                        check(files[0], files[1], out / "calibration")
                    except PhenoError as exc:
                        if bar is not None:
                            bar.close()
                        raise PhenoError(Path(bag_path), exc.problem) from None
            if disp_t:
                d = nearest(pending_disp, stamp)
                if d is not None:
                    write_disparity(name, pending_disp.pop(d)[1])
                else:
                    recent[stamp] = (log_ns, name)

        image_topics = [left_t, right_t] + ([disp_t] if disp_t else [])
        n_msgs = 0
        for m in bag.messages(image_topics, lo, hi):
            n_msgs += 1
            if bar is not None:
                bar.n = min(bag.bytes_done, info.size_bytes)
                bar.set_postfix_str(f"{n_msgs} messages, {res.pairs} pairs", refresh=False)
                bar.update(0)
            try:
                decoded = bag.decode(m)      # once: its header pairs it, its pixels are written
            except PhenoError as exc:
                res.failures.append(undecodable(m.log_ns, exc))
                continue
            stamp = header_stamp_ns(decoded)
            if m.topic == disp_t:
                f = nearest(recent, stamp)
                if f is not None:
                    write_disparity(recent.pop(f)[1], (decoded, payload_digest(m)))
                else:
                    pending_disp[stamp] = (m.log_ns, (decoded, payload_digest(m)))
                continue
            item = (m.msgtype, decoded, payload_digest(m))
            other = pending[right_t if m.topic == left_t else left_t]
            match = nearest(other, stamp)
            if match is not None:
                queue = other[match]
                o_log, om = queue.pop(0)          # images sharing a stamp pair up in arrival order
                if not queue:
                    del other[match]
                if m.topic == left_t:
                    handle_pair(stamp, item, om, m.log_ns, m.log_ns)
                else:
                    handle_pair(match, om, item, m.log_ns, o_log)
            else:
                pending[m.topic].setdefault(stamp, []).append((m.log_ns, item))
            flush_old(m.log_ns)
        res.unmatched_left += sum(len(q) for q in pending[left_t].values())
        res.unmatched_right += sum(len(q) for q in pending[right_t].values())
        if bar is not None:
            bar.n = info.size_bytes
            bar.close()
        res.damage = bag.damage or next((n for n in info.notes if n.startswith("damaged")), None)
        if res.damage:      # the same damage met by an earlier pass is reported once, as the damage
            res.notes = [n for n in res.notes if res.damage not in n]

    removed = remove_unselected(out, {name for name, *_ in kept})
    if removed:
        res.notes.append(f"removed {removed} frame(s) an earlier run wrote that this window and sampling leave out")
    _write_tables(out, res, kept, track)
    plots = plots_beside(Path(bag_path))
    if plots is not None:
        atomic_write_bytes(out / "plots.csv", plots.read_bytes())
        res.notes.append(f"plots from {plots}")
    atomic_write_json(provenance(res, opts, bag_path, info, time.time() - t_start, "stereo", digests),
                      out / "extract.json")
    log(f"extract: {res.frames} frame(s) in {out} ({res.written} new or changed, {res.existing} already there) from "
        f"{res.pairs} pair(s); unmatched left {res.unmatched_left}, right {res.unmatched_right}; "
        f"positions: {res.position_source}" + (" at record times" if res.position_clock == "record" else "")
        + f"; calibration: {res.calibration}")
    return res


def plots_beside(bag: Path) -> Path | None:
    """The plots table that goes with a bag: ``NAME.plots.csv`` beside it, else ``plots.csv`` in its folder."""
    from .batch import run_name
    for p in (bag.parent / f"{run_name(bag)}.plots.csv", bag.parent / "plots.csv"):
        if p.is_file():
            return p
    return None


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array.astype(np.float32))
    return buf.getvalue()


def _write_tables(out: Path, res: ExtractResult, kept: list[tuple[str, int, int]], track) -> None:
    """frames.csv (with positions read on ``track``'s clock, the third item of each ``kept``) or, with
    no track, stamps.csv; and failures.csv."""
    kept = sorted(set(kept), key=lambda x: (x[2], x[1]))
    table = pd.DataFrame({"frame": [k[0] for k in kept], "stamp_ns": np.array([k[1] for k in kept], np.int64)})
    for stale in ("frames.csv", "stamps.csv"):
        if (out / stale).exists():
            os.remove(out / stale)
    if track is not None and len(kept):
        stamps = np.array([k[2] for k in kept], np.int64)
        p = pos.positions_at(track, stamps)
        # beyond the track's ends by more than one sample interval the robot may have moved on:
        # no position rather than a held one
        ts, along = track.stamps_ns, pos.along_track(track)
        step = int(np.median(np.diff(ts)))
        # within one sample interval of the ends, go on at the end's speed (holding the end value
        # would make a moving robot look stopped); further out there is no position
        for edge, nxt, sel in ((-1, -2, (stamps > ts[-1]) & (stamps <= ts[-1] + step)),
                               (0, 1, (stamps < ts[0]) & (stamps >= ts[0] - step))):
            dt = (ts[edge] - ts[nxt]) / 1e9
            v = (along[edge] - along[nxt]) / dt if dt else 0.0
            p[sel] = along[edge] + v * (stamps[sel] - ts[edge]) / 1e9
        p[(stamps < ts[0] - step) | (stamps > ts[-1] + step)] = np.nan
        table["position_m"] = np.round(p, 6)
        still = pos.stationary(p, stamps)
        table["stationary"] = still
        res.stationary = int(still.sum())
        missing = int(np.isnan(p).sum())
        if missing:
            res.notes.append(f"{missing} frame(s) outside the {track.source} track: left out of frames.csv")
            table = table[np.isfinite(p)]
        atomic_write_csv(table, out / "frames.csv")
    else:
        atomic_write_csv(table, out / "stamps.csv")
    write_failures(out, res.failures)


def fingerprint(bag_path: Path, opts: ExtractOptions) -> dict:
    """What an extraction read, cheaply: the bag's files (name, bytes, mtime), the --calib files and
    the plots table beside the bag (their sha256), the phenocli version and :data:`EXTRACTION`.
    Equal fingerprints and options mean a rerun would write what is there already."""
    p = Path(bag_path)
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    calib = Path(opts.calib) if opts.calib is not None else None
    calib_files = ([calib] if calib.is_file() else sorted(f for f in calib.iterdir() if f.is_file())) \
        if calib is not None and calib.exists() else []
    plots = plots_beside(p)
    return {"phenocli_version": __version__, "extraction": EXTRACTION,
            "bag_files": [[str(f.relative_to(p)) if p.is_dir() else f.name, f.stat().st_size, f.stat().st_mtime_ns]
                          for f in files],
            "calib_sha256": {str(f): sha256_file(f) for f in calib_files},
            "plots": [str(plots), sha256_file(plots)] if plots is not None else None}


def options_record(opts: ExtractOptions) -> dict:
    """The options as extract.json records them; :func:`_unchanged` compares all but ``progress``."""
    return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(opts).items()}


def what_it_selects(options: dict) -> dict:
    return {k: v for k, v in options.items() if k != "progress"}


def same_source(last: dict, bag_path: Path, opts: ExtractOptions) -> bool:
    """Whether the last extraction (``last``, its extract.json) read what this one would: the same
    bag files, --calib files, plots table and phenocli (:func:`fingerprint`) and options."""
    return (last.get("fingerprint") == fingerprint(bag_path, opts)
            and what_it_selects(last["options"]) == what_it_selects(options_record(opts)))


def _unchanged(out: Path, bag_path: Path, opts: ExtractOptions, last: dict) -> ExtractResult | None:
    """The last extraction's result (``last``: its extract.json) when OUT holds it whole and
    nothing it read has changed (the bag, the options, --calib, the plots table, phenocli); None
    when the bag must be read again.

    A cron job reruns on the same drive every night: re-reading gigabytes to write nothing new is
    the slow part of such a rerun."""
    try:
        before = last["result"]
        same = (same_source(last, bag_path, opts)
                and all((out / "calibration" / n).is_file() and sha256_file(out / "calibration" / n) == h
                        for n, h in last["calibration_sha256"].items()))
        if not same:
            return None
        table = out / ("frames.csv" if (out / "frames.csv").is_file() else "stamps.csv")
        names = pd.read_csv(table, dtype={"frame": str}, keep_default_na=False)["frame"] if table.is_file() else []
        present = {f.stem for f in frame_files(out / "left")} & {f.stem for f in frame_files(out / "right")}
        disparities = len(frame_files(out / "disparity", DISPARITY_EXTS))
        # every frame still there (a deleted one is written again), frames.csv naming only those
        if len(present) != before["frames"] or not set(names) <= present or disparities != before["disparities"]:
            return None
        return replayed(before, bag_path, out)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):   # a damaged or hand-edited record
        return None


def replayed(before: dict, bag_path: Path, out: Path) -> ExtractResult:
    """The result extract.json recorded, as a rerun that read nothing: every frame already there,
    the notes about the bag kept and those about what that run did (removals) left out."""
    res = ExtractResult(**{k: v for k, v in before.items() if k in ExtractResult.__dataclass_fields__})
    res.bag, res.out = Path(bag_path), out
    res.failures = [tuple(f) for f in res.failures]
    res.existing, res.written = res.existing + res.written, 0
    res.notes = [n for n in res.notes if not n.startswith("removed ")] + \
        ["unchanged since the last extraction: the bag was not read again"]
    return res


def provenance(res: ExtractResult, opts: ExtractOptions, bag_path, info, seconds: float, mode: str,
                payloads: dict[str, str]) -> dict:
    p = Path(bag_path)
    st = p.stat()
    cal = sorted((res.out / "calibration").glob("*")) if (res.out / "calibration").is_dir() else []
    d = asdict(res)
    d["bag"], d["out"] = str(res.bag), str(res.out)
    return {
        "phenocli_version": __version__,
        "bag": {"path": str(p.resolve()), "bytes": info.size_bytes, "mtime": st.st_mtime, "storage": info.storage,
                "kind": info.kind, "topics": {k: {"type": t.msgtype, "messages": t.count} for k, t in info.topics.items()}},
        "options": options_record(opts),
        "calibration_sha256": {f.name: sha256_file(f) for f in cal},
        "result": d | {"frames": res.frames},
        "seconds": round(seconds, 2),
        "fingerprint": fingerprint(p, opts),
        "mode": mode,
        "payload_sha1": payloads,        # "left/NAME" -> sha1 of the message its file holds
    }

