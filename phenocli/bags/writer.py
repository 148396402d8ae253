"""Write stereo bags: for tests, benchmarks, and to turn a folder of frames into the bag a robot would record.

:func:`write_stereo_bag` writes left/right images (raw ``sensor_msgs/Image`` in a chosen encoding,
or ``CompressedImage``), one CameraInfo per camera, and the robot's motion as Odometry and/or
NavSatFix, in ROS 1 (uncompressed, bz2, lz4), ROS 2 sqlite3 or ROS 2 mcap storage.
:func:`bag_from_folder` does it for a phenocli input folder (e.g. a ``phenocli synth`` scene).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

STORAGES = ("ros1", "ros1-bz2", "ros1-lz4", "sqlite3", "mcap")
ENCODINGS = ("bgr8", "rgb8", "bgra8", "rgba8", "mono8", "mono16", "bayer_rggb8", "bayer_bggr8",
             "bayer_gbrg8", "bayer_grbg8", "jpeg", "png")
R_EARTH = 6_378_137.0


@dataclass
class StereoFrame:
    """One stereo pair to write: header stamp (ns) and the images (BGR uint8, grey, or encoded bytes).

    ``header_ns``, where given, is the images' header stamp instead and ``stamp_ns`` only their record
    time: a camera whose own clock never ran, or counts from power-on."""

    stamp_ns: int
    left: np.ndarray | bytes
    right: np.ndarray | bytes
    header_ns: int | None = None


def _mosaic(bgr: np.ndarray, pattern: str) -> np.ndarray:
    """The raw sensor image a Bayer camera of ``pattern`` (ROS name, top-left 2x2 row by row) would give."""
    idx = {"r": 2, "g": 1, "b": 0}
    out = np.zeros(bgr.shape[:2], bgr.dtype)
    for k, ch in enumerate(pattern):
        y, x = divmod(k, 2)
        out[y::2, x::2] = bgr[y::2, x::2, idx[ch]]
    return out


def _image_fields(img: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """(row-major bytes, step) of ``img`` (BGR or grey) in ``encoding``."""
    if encoding == "rgb8":
        a = img[..., ::-1]
    elif encoding == "bgra8":
        a = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    elif encoding == "rgba8":
        a = cv2.cvtColor(img, cv2.COLOR_BGR2RGBA)
    elif encoding == "mono8":
        a = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif encoding == "mono16":
        a = (img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)).astype("<u2")
        if img.dtype == np.uint8:
            a = a * 257
    elif encoding.startswith("bayer_"):
        a = _mosaic(img, encoding[6:10])
    else:
        a = img
    a = np.ascontiguousarray(a)
    return a.view(np.uint8).reshape(-1), a.shape[1] * (a.itemsize * (a.shape[2] if a.ndim == 3 else 1))


class _Out:
    """One open bag writer with the typestore and header convention of its ROS version."""

    def __init__(self, path: Path, storage: str):
        from rosbags.typesys import Stores, get_typestore
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        self.ros1 = storage.startswith("ros1")
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            from rosbags.rosbag1 import Writer
            self.w = Writer(path)
            if storage == "ros1-bz2":
                self.w.set_compression(Writer.CompressionFormat.BZ2)
            elif storage == "ros1-lz4":
                self.w.set_compression(Writer.CompressionFormat.LZ4)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(path, version=9, storage_plugin=plugin)
        self.w.open()
        self.conns: dict[str, object] = {}
        self.seq = 0

    def header(self, stamp_ns: int, frame_id: str):
        T = self.ts.types
        t = T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
        self.seq += 1
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=self.seq, stamp=t, frame_id=frame_id)
        return T["std_msgs/msg/Header"](stamp=t, frame_id=frame_id)

    def write(self, topic: str, msg, log_ns: int) -> None:
        msgtype = msg.__msgtype__
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.w.write(self.conns[topic], int(log_ns), data)

    def close(self) -> None:
        self.w.close()


def image_message(out: _Out, img, encoding: str, stamp_ns: int, frame_id: str):
    T = out.ts.types
    hdr = out.header(stamp_ns, frame_id)
    if encoding in ("jpeg", "png"):
        data = img if isinstance(img, (bytes, bytearray)) else cv2.imencode(".jpg" if encoding == "jpeg" else ".png", img)[1].tobytes()
        return T["sensor_msgs/msg/CompressedImage"](header=hdr, format=encoding, data=np.frombuffer(data, np.uint8).copy())
    if isinstance(img, (bytes, bytearray)):
        img = cv2.imdecode(np.frombuffer(img, np.uint8), cv2.IMREAD_COLOR)
    data, step = _image_fields(img, encoding)
    return T["sensor_msgs/msg/Image"](header=hdr, height=img.shape[0], width=img.shape[1], encoding=encoding,
                                      is_bigendian=0, step=step, data=data.copy())


def camera_info_message(out: _Out, cam: dict, stamp_ns: int, frame_id: str):
    """``cam``: width, height, K (3x3), D, R (3x3), P (3x4), distortion_model."""
    T = out.ts.types
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    f = dict(header=out.header(stamp_ns, frame_id), height=int(cam["height"]), width=int(cam["width"]),
             distortion_model=cam.get("distortion_model", "plumb_bob"), binning_x=0, binning_y=0, roi=roi)
    arrays = {"d": np.asarray(cam["D"], np.float64).ravel(), "k": np.asarray(cam["K"], np.float64).ravel(),
              "r": np.asarray(cam["R"], np.float64).ravel(), "p": np.asarray(cam["P"], np.float64).ravel()}
    f |= {(k.upper() if out.ros1 else k): v for k, v in arrays.items()}
    return T["sensor_msgs/msg/CameraInfo"](**f)


def odometry_message(out: _Out, stamp_ns: int, x: float, y: float, frame: str = "odom", child: str = "base_link"):
    T = out.ts.types
    P, Q = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    pose = T["geometry_msgs/msg/PoseWithCovariance"](pose=T["geometry_msgs/msg/Pose"](position=P(x=x, y=y, z=0.0),
                                                     orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)),
                                                     covariance=np.zeros(36))
    V = T["geometry_msgs/msg/Vector3"]
    tw = T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](linear=V(x=0.0, y=0.0, z=0.0),
                                                    angular=V(x=0.0, y=0.0, z=0.0)), covariance=np.zeros(36))
    return T["nav_msgs/msg/Odometry"](header=out.header(stamp_ns, frame), child_frame_id=child, pose=pose, twist=tw)


def navsat_message(out: _Out, stamp_ns: int, lat: float, lon: float, status: int = 0):
    T = out.ts.types
    st = T["sensor_msgs/msg/NavSatStatus"](status=status, service=1)
    return T["sensor_msgs/msg/NavSatFix"](header=out.header(stamp_ns, "gps"), status=st, latitude=lat, longitude=lon,
                                          altitude=10.0, position_covariance=np.zeros(9), position_covariance_type=0)


def latlon_of(east_m: float, north_m: float, lat0: float, lon0: float) -> tuple[float, float]:
    """Inverse of the equirectangular east/north (m) phenocli uses for GNSS, about (lat0, lon0)."""
    lat = lat0 + math.degrees(north_m / R_EARTH)
    lon = lon0 + math.degrees(east_m / (R_EARTH * math.cos(math.radians(lat0))))
    return lat, lon


def write_stereo_bag(path: Path | str, frames: Iterable[StereoFrame], *, storage: str = "ros1",
                     encoding: str = "bgr8", left_topic: str = "/stereo/left/image_rect_color",
                     right_topic: str = "/stereo/right/image_rect_color", cameras: tuple[dict, dict] | None = None,
                     odometry: Iterable[tuple[int, float, float]] = (), navsat: Iterable[tuple[int, float, float]] = (),
                     right_delay_ns: int = 0) -> Path:
    """Write a stereo bag; return its path. ``odometry``: (stamp ns, x m, y m); ``navsat``: (stamp ns, lat, lon).

    Record times equal header stamps (the right image ``right_delay_ns`` later, as a
    software-triggered pair would be). ``frames`` must come in stamp order and may be a generator:
    only one pair is held at a time.
    """
    path = Path(path)
    out = _Out(path, storage)
    # motion messages are few: sort them; frames are streamed in the order given (by stamp), so a
    # bag of any size is written with one pair in memory at a time
    motion = sorted([(s, "O", (x, y)) for s, x, y in odometry] + [(s, "N", (la, lo)) for s, la, lo in navsat],
                    key=lambda e: e[0])
    k = 0

    def motion_until(t: int) -> None:
        nonlocal k
        while k < len(motion) and motion[k][0] <= t:
            s, kind, item = motion[k]
            if kind == "O":
                out.write("/odom", odometry_message(out, s, *item), s)
            else:
                out.write("/fix", navsat_message(out, s, *item), s)
            k += 1

    try:
        wrote_info = False
        for f in frames:
            motion_until(f.stamp_ns)
            if cameras is not None and not wrote_info:
                base = left_topic.rsplit("/", 1)[0], right_topic.rsplit("/", 1)[0]
                out.write(base[0] + "/camera_info", camera_info_message(out, cameras[0], f.stamp_ns, "left"), f.stamp_ns)
                out.write(base[1] + "/camera_info", camera_info_message(out, cameras[1], f.stamp_ns, "right"), f.stamp_ns)
                wrote_info = True
            header = f.stamp_ns if f.header_ns is None else f.header_ns
            out.write(left_topic, image_message(out, f.left, encoding, header, "left"), f.stamp_ns)
            t_right = f.stamp_ns + right_delay_ns
            out.write(right_topic, image_message(out, f.right, encoding, header + right_delay_ns, "right"), t_right)
        motion_until(1 << 63)
    finally:
        out.close()
    return path


def write_camera_bag(path: Path | str, topics: dict[str, tuple[str, list[tuple[int, np.ndarray | bytes]]]], *,
                     storage: str = "ros1") -> Path:
    """A bag of image topics, e.g. one colour camera with a depth stream beside it; return its path.

    ``topics``: {topic: (encoding, [(header stamp ns, image: BGR or grey array, or encoded bytes)])}.
    Record times equal header stamps; messages are written in time order over all topics.
    """
    path = Path(path)
    out = _Out(path, storage)
    items = sorted(((stamp, topic, enc, img) for topic, (enc, imgs) in topics.items() for stamp, img in imgs),
                   key=lambda item: item[0])     # stable: equal stamps keep their order
    try:
        for stamp, topic, enc, img in items:
            out.write(topic, image_message(out, img, enc, stamp, topic.strip("/").split("/")[0]), stamp)
    finally:
        out.close()
    return path


def bag_from_folder(folder: Path | str, path: Path | str, *, storage: str = "ros1", encoding: str = "jpeg",
                    start_ns: int = 1_700_000_000_000_000_000, frame_period_s: float = 0.5,
                    gnss: bool = False) -> Path:
    """A bag of a phenocli input folder: its pairs, its ROS camera_info calibration, and its
    frames.csv positions as Odometry along x (or GNSS fixes heading east with ``gnss``).

    Frames get stamps ``start_ns + i * frame_period_s``; with ``encoding='jpeg'`` JPEG files are
    stored byte for byte. Returns the bag's path.
    """
    import yaml

    from ..inputs import discover, read_frame_positions
    folder = Path(folder)
    disc = discover(folder)
    period = int(frame_period_s * 1e9)
    frames = []
    for i, fr in enumerate(disc.frames):
        def load(p: Path):
            if encoding == "jpeg" and p.suffix.lower() in (".jpg", ".jpeg"):
                return p.read_bytes()
            if encoding == "png" and p.suffix.lower() == ".png":
                return p.read_bytes()
            return cv2.imread(str(p), cv2.IMREAD_COLOR)
        frames.append(StereoFrame(start_ns + i * period, load(fr.left), load(fr.right)))
    cams = None
    cal = folder / "calibration"
    if (cal / "left.yaml").is_file() and (cal / "right.yaml").is_file():
        def cam(p: Path) -> dict:
            d = yaml.safe_load(p.read_text())
            return {"width": d["image_width"], "height": d["image_height"], "K": d["camera_matrix"]["data"],
                    "D": d["distortion_coefficients"]["data"], "R": d["rectification_matrix"]["data"],
                    "P": d["projection_matrix"]["data"], "distortion_model": d.get("distortion_model", "plumb_bob")}
        cams = (cam(cal / "left.yaml"), cam(cal / "right.yaml"))
    odo, fixes = [], []
    if disc.frames_csv is not None:
        positions = read_frame_positions(disc.frames_csv)
        for f, fr in zip(frames, disc.frames):
            if fr.name in positions:
                x = float(positions[fr.name])
                if gnss:
                    fixes.append((f.stamp_ns, *latlon_of(x, 0.0, 42.3758, -71.1474)))
                else:
                    odo.append((f.stamp_ns, x, 0.0))
    return write_stereo_bag(path, frames, storage=storage, encoding=encoding, cameras=cams, odometry=odo, navsat=fixes)
