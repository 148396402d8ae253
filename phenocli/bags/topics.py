"""What each topic of a bag is to phenocli: which ones make the stereo pair, which is the camera
``phenocli stems`` takes.

Pure functions over topic lists; :func:`summary_rows` is what ``phenocli topics`` prints.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import replace

from ..errors import PhenoError
from .reader import BagInfo, Topic

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NAVSAT = "sensor_msgs/msg/NavSatFix"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
TF_OLD = "tf/msg/tfMessage"            # ROS 1 bags from before tf2
DISPARITY = "stereo_msgs/msg/DisparityImage"

ROLES = {IMAGE: "image", COMPRESSED: "image", CAMERA_INFO: "calibration", NAVSAT: "position (GNSS)",
         ODOMETRY: "position (odometry)", TF: "position (tf)", TF_OLD: "position (tf)", DISPARITY: "disparity"}

# Rectified colour first: that is what the stereo stages want; raw and mono come after.
_PREFERENCE = ("image_rect_color", "image_rect", "image_color", "image_raw", "image_mono", "image")


def role(msgtype: str) -> str:
    """What phenocli uses a topic of this type for, or '' when it does not use it."""
    return ROLES.get(msgtype, "")


def _side(topic: str) -> str | None:
    parts = [p for p in re.split(r"[/_]", topic.lower()) if p]
    if "left" in parts or "l" in parts[:-1]:
        return "left"
    if "right" in parts or "r" in parts[:-1]:
        return "right"
    return None


def _rank(topic: str, msgtype: str) -> tuple[int, int]:
    leaf = [p for p in topic.lower().split("/") if p]
    names = [p for p in leaf if p.startswith("image")] + [leaf[-1] if leaf else ""]
    best = min((_PREFERENCE.index(n) for n in names if n in _PREFERENCE), default=len(_PREFERENCE))
    return best, 0 if msgtype == IMAGE else 1


def _partner(topic: str) -> str:
    """The topic name with its left/right word swapped: how a right camera's topic mirrors the left's
    (``/cam_l/image_raw`` has ``/cam_r/image_raw``: a lone l or r between separators is a side too,
    as :func:`_side` reads it)."""
    swap = {"left": "right", "right": "left", "Left": "Right", "Right": "Left", "LEFT": "RIGHT", "RIGHT": "LEFT"}
    twin = re.sub(r"left|right|Left|Right|LEFT|RIGHT", lambda m: swap[m.group(0)], topic)
    if twin != topic:
        return twin
    one = {"l": "r", "r": "l", "L": "R", "R": "L"}
    parts = re.split(r"([/_])", topic)
    last = max((i for i, p in enumerate(parts) if p and p not in "/_"), default=-1)
    return "".join(one[p] if p in one and i != last else p for i, p in enumerate(parts))


def _require(info: BagInfo, topic: str, what: str) -> Topic:
    if topic not in info.topics:
        have = ", ".join(t for t in info.topics) or "none"
        raise PhenoError(info.path, f"topic {topic} ({what}) is not in the bag; its topics: {have}")
    t = info.topics[topic]
    if t.msgtype not in (IMAGE, COMPRESSED):
        raise PhenoError(info.path, f"topic {topic} is {t.msgtype}, not sensor_msgs/Image or CompressedImage")
    return t


def choose_stereo(info: BagInfo, left: str | None = None, right: str | None = None) -> tuple[str, str]:
    """(left topic, right topic): the ones asked for, else a left/right pair found by name.

    Found pairs mirror each other (``/stereo/left/image_rect_color`` with
    ``/stereo/right/image_rect_color``); among several, rectified colour beats raw. PhenoError
    naming the bag when a topic asked for is missing or no pair can be found.
    """
    if left:
        _require(info, left, "--left")
    if right:
        _require(info, right, "--right")
    if left and right:
        return left, right
    images = {n: t for n, t in info.topics.items() if t.msgtype in (IMAGE, COMPRESSED)}
    # ROS 2 bags list topics that were advertised and never published on: no pair of those
    live = {n for n, t in images.items() if t.count != 0}
    candidates = []
    for name, t in images.items():
        if _side(name) != "left" or (left and name != left):
            continue
        twin = right or _partner(name)
        if twin in images and twin != name and (left or right or (name in live and twin in live)):
            candidates.append((_rank(name, t.msgtype), name, twin))
    if not candidates:
        listed = ", ".join(f"{n} ({t.msgtype.split('/')[-1]})" for n, t in images.items()) or "no image topics"
        raise PhenoError(info.path, f"no left/right image topic pair found (has {listed}); "
                                    f"name them with --left TOPIC --right TOPIC")
    _, l_name, r_name = min(candidates)
    return l_name, r_name


# image_transport's subtopics: ``image_raw/compressed`` is the image it is under
TRANSPORTS = ("compressed", "compresseddepth", "theora", "zstd", "ffmpeg", "h264", "h265", "qoi")

# Topics of one camera that are not its colour picture: depth and infrared streams of RGB-D cameras
_NOT_A_PICTURE = {"depth", "aligned_depth_to_color", "infra", "infra1", "infra2", "ir", "disparity", "confidence"}


def choose_camera(info: BagInfo, topic: str | None = None,
                  colour: Callable[[str], bool | None] | None = None) -> str:
    """The image topic of one colour camera: the one asked for, else a stereo pair's left camera,
    else the one colour camera.

    Depth and infrared streams (``/camera/depth/image_rect_raw``, ``/camera/infra1/...``) are left
    out, and with ``colour`` (topic -> whether its first image is in colour, None when that cannot
    be told) so are the topics whose images are grey: a grey navigation stereo pair does not hide a
    colour camera beside it. The topics of one camera (:func:`camera_of`: raw, rectified and
    compressed copies) are one camera, and its best is taken as for stereo (rectified colour before
    raw, raw before compressed). PhenoError naming the bag when the topic asked for is not an image
    topic, when there is no (colour) camera, or when there are several cameras (name one with
    ``--topic``).
    """
    if topic:
        _require(info, topic, "--topic")
        return topic
    images = {n: t for n, t in info.topics.items() if t.msgtype in (IMAGE, COMPRESSED) and t.count != 0}
    pictures = {n: t for n, t in images.items() if not _NOT_A_PICTURE & {p.lower() for p in n.split("/") if p}}
    grey = sorted(n for n in pictures if colour is not None and colour(n) is False)
    pictures = {n: t for n, t in pictures.items() if n not in grey}
    if not pictures and grey:
        raise PhenoError(info.path, f"no colour camera: its camera images are grey ({', '.join(grey)}), "
                                    "and colour is needed")
    if not pictures:
        listed = ", ".join(images) or "no image topics with messages"
        raise PhenoError(info.path, f"no camera image topic found (has {listed}); name one with --topic TOPIC")
    try:         # a pair among the colour topics (a grey image_rect pair beside image_color is not one)
        return choose_stereo(replace(info, topics={n: info.topics[n] for n in pictures}))[0]
    except PhenoError:
        pass

    # one camera's topics (raw, rectified, compressed copies) share its namespace; its best one stands for it
    cameras: dict[str, str] = {}
    for name in sorted(pictures, key=lambda n: (_rank(n, pictures[n].msgtype), n)):
        cameras.setdefault(camera_of(name), name)
    if len(cameras) > 1:
        raise PhenoError(info.path, f"several cameras ({', '.join(cameras.values())}): name one with --topic TOPIC")
    return next(iter(cameras.values()))


def image_parts(topic: str) -> list[str]:
    """A topic's parts without image_transport's subtopics (``image_rect_color/compressed`` is the
    image it is under)."""
    parts = [p for p in topic.split("/") if p]
    while len(parts) > 1 and parts[-1].lower() in TRANSPORTS:
        parts.pop()
    return parts


def camera_of(topic: str) -> str:
    """The camera a topic belongs to: its namespace without the image_transport suffix and the
    image leaf (``/top/color/image_raw/compressed`` and ``/top/color/image_rect_color`` are ``/top/color``)."""
    parts = image_parts(topic)
    if parts and parts[-1].lower().startswith("image"):
        parts = parts[:-1]
    return "/" + "/".join(parts)


def camera_info_for(info: BagInfo, image_topic: str) -> str | None:
    """The CameraInfo topic beside an image topic (same namespace), or None."""
    ns = image_topic.rsplit("/", 1)[0]
    infos = [n for n, t in info.topics.items() if t.msgtype == CAMERA_INFO]
    for n in infos:
        if n.rsplit("/", 1)[0] == ns:
            return n
    for n in infos:   # e.g. /left/image_rect/compressed beside /left/camera_info
        if image_topic.startswith(n.rsplit("/", 1)[0] + "/"):
            return n
    return None


def first_of(info: BagInfo, msgtype: str) -> str | None:
    """The first topic of ``msgtype`` that holds messages (or may: count unknown), by name."""
    names = [n for n, t in info.topics.items() if t.msgtype == msgtype and t.count != 0]
    return names[0] if names else None


def position_topics(info: BagInfo) -> dict[str, str | None]:
    """{'navsat', 'odometry', 'tf'}: the topic each position source would be read from, or None
    (tf: ``/tf`` when it holds messages, else the first TF topic)."""
    tf = info.topics.get("/tf")
    return {"navsat": first_of(info, NAVSAT), "odometry": first_of(info, ODOMETRY),
            "tf": "/tf" if tf and tf.count != 0 else (first_of(info, TF) or first_of(info, TF_OLD))}


def summary_rows(info: BagInfo, stereo: tuple[str, str] | None, camera: str | None = None) -> list[dict]:
    """One dict per topic: topic, type, messages, rate_hz, use (what phenocli does with it; ``camera``:
    the topic phenocli stems takes, marked beside or on the stereo pair)."""
    span_s = ((info.end_ns - info.start_ns) / 1e9) if info.start_ns is not None and info.end_ns else 0.0
    rows = []
    for name, t in info.topics.items():
        use = role(t.msgtype)
        if stereo and name in stereo:
            use = f"stereo {'left' if name == stereo[0] else 'right'}" + ("; camera (stems)" if name == camera else "")
        elif name == camera:
            use = "camera (stems)"
        rows.append({"topic": name, "type": t.msgtype, "messages": t.count,
                     "rate_hz": (t.count / span_s) if t.count and span_s > 0 else None, "use": use or "-"})
    return rows
