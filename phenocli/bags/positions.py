"""The robot's position along the crop row at each camera image, from a bag's GNSS, odometry or /tf.

A bag gives the robot's path as one of three sources: ``sensor_msgs/NavSatFix`` (latitude/longitude),
``nav_msgs/Odometry`` (x/y in the odom frame) or ``/tf`` transforms (e.g. ``odom -> base_link``). Each is
turned into a :class:`Track` of planar metres; :func:`along_track` reduces a track to distance along the
direction of travel, and :func:`positions_at` reads that distance at the camera stamps, which is what
``frames.csv`` (``frame, position_m``) needs.

All functions are pure: arrays and dataclasses in, arrays and numbers out. Stamps are int64 nanoseconds,
distances metres, speeds metres per second.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..inputs import _local_metres, positions_from_latlon

__all__ = [
    "PositionError",
    "Track",
    "along_track",
    "choose_clock",
    "clock_offset_ns",
    "net_displacement_m",
    "path_length_m",
    "positions_at",
    "stationary",
    "track_from_navsat",
    "track_from_odometry",
    "track_from_tf",
]

SOURCES = ("navsatfix", "odometry", "tf")
CLOCKS = ("header", "record")       # the messages' header stamps, or the times the recorder logged them
MAX_CLOCK_GAP_S = 10.0              # header-vs-record offsets of camera and positions differing by more: two clocks
CHILD_FRAMES = ("base_link", "base_footprint", "base")
PARENT_FRAMES = ("odom", "map", "world")

# Earth radius used by inputs._local_metres; only used here to turn metres into equatorial degrees.
_R_EARTH = 6_378_137.0


class PositionError(ValueError):
    """A bag's positions cannot give a track (no usable samples, or the requested /tf edge is absent)."""


@dataclass
class Track:
    """The robot's planar path from one source.

    ``source`` is ``"navsatfix"``, ``"odometry"`` or ``"tf"``; ``stamps_ns`` int64 nanoseconds, sorted;
    ``xy_m`` an (N, 2) float64 array of positions in metres in a local frame: east/north from the first
    fix for GNSS, the parent frame's x/y (e.g. odom) for odometry and /tf.
    """

    source: str
    stamps_ns: np.ndarray
    xy_m: np.ndarray

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise PositionError(f"unknown track source {self.source!r} (expected one of {', '.join(SOURCES)})")
        self.stamps_ns = np.asarray(self.stamps_ns, dtype=np.int64).reshape(-1)
        self.xy_m = np.asarray(self.xy_m, dtype=np.float64).reshape(-1, 2)
        if len(self.stamps_ns) != len(self.xy_m):
            raise PositionError(f"{len(self.stamps_ns)} stamps but {len(self.xy_m)} positions")
        if np.any(np.diff(self.stamps_ns) < 0):
            raise PositionError("track stamps are not sorted")

    def __len__(self) -> int:
        return len(self.stamps_ns)


def _sorted_track(source: str, stamps_ns: np.ndarray, xy: np.ndarray) -> Track:
    # Stable, so samples sharing a stamp keep the order they were recorded in.
    order = np.argsort(stamps_ns, kind="stable")
    return Track(source, stamps_ns[order], xy[order])


def _stamps(stamps_ns) -> np.ndarray:
    # Stamps come as Python ints from message headers; int64 holds ns until year 2262, float64 would not.
    return np.asarray(stamps_ns, dtype=np.int64).reshape(-1)


def track_from_navsat(stamps_ns, latitudes, longitudes, statuses=None) -> Track:
    """A ``"navsatfix"`` Track: east/north metres from the first usable fix (in time), sorted by stamp.

    Fixes with a NaN (or infinite) latitude/longitude, or with ``status < 0`` (NavSatStatus.STATUS_NO_FIX
    is -1), are dropped. Raises PositionError if the arrays differ in length or no fix is usable.
    """
    t = _stamps(stamps_ns)
    lat = np.asarray(latitudes, dtype=np.float64).reshape(-1)
    lon = np.asarray(longitudes, dtype=np.float64).reshape(-1)
    if not (len(t) == len(lat) == len(lon)):
        raise PositionError(f"{len(t)} stamps, {len(lat)} latitudes and {len(lon)} longitudes")
    keep = np.isfinite(lat) & np.isfinite(lon)
    if statuses is not None:
        st = np.asarray(statuses).reshape(-1)
        if len(st) != len(t):
            raise PositionError(f"{len(t)} stamps but {len(st)} statuses")
        keep &= st.astype(np.int64) >= 0
    if not keep.any():
        raise PositionError(f"no usable GNSS fix among {len(t)} (all NaN or STATUS_NO_FIX)")
    t, lat, lon = t[keep], lat[keep], lon[keep]
    # Sort before converting: _local_metres measures from the first element, which must be the first fix.
    order = np.argsort(t, kind="stable")
    t, lat, lon = t[order], lat[order], lon[order]
    east, north = _local_metres(lat, lon)
    return Track("navsatfix", t, np.stack([east, north], axis=1))


def track_from_odometry(stamps_ns, xs, ys) -> Track:
    """An ``"odometry"`` Track from ``pose.pose.position`` x/y (metres in the odom frame), sorted by stamp.

    Samples with a non-finite x or y are dropped; raises PositionError if none is left or lengths differ.
    """
    t = _stamps(stamps_ns)
    x = np.asarray(xs, dtype=np.float64).reshape(-1)
    y = np.asarray(ys, dtype=np.float64).reshape(-1)
    if not (len(t) == len(x) == len(y)):
        raise PositionError(f"{len(t)} stamps, {len(x)} x and {len(y)} y values")
    keep = np.isfinite(x) & np.isfinite(y)
    if not keep.any():
        raise PositionError(f"no finite odometry position among {len(t)} messages")
    return _sorted_track("odometry", t[keep], np.stack([x[keep], y[keep]], axis=1))


# ---------------------------------------------------------------------------------------------- /tf

def _frame(name: str) -> str:
    # ROS 1 allowed (and tf1 produced) "/odom"; tf2 and ROS 2 use "odom". Both name the same frame.
    return str(name).strip().lstrip("/")


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors ``v`` (N, 3) rotated by unit quaternions ``q`` (N, 4) as x, y, z, w."""
    u, w = q[:, :3], q[:, 3:4]
    uv = np.cross(u, v)
    return v + 2.0 * w * uv + 2.0 * np.cross(u, uv)


def _describe_edges(edges: dict[tuple[str, str], list]) -> str:
    if not edges:
        return "none"
    return ", ".join(f"{p}->{c} ({len(s)})" for (p, c), s in sorted(edges.items()))


def _edge_arrays(samples: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps int64, translations (N, 3), unit quaternions (N, 4)) of one edge, sorted by stamp."""
    stamps = np.array([s[0] for s in samples], dtype=np.int64)
    trans = np.array([s[1:4] for s in samples], dtype=np.float64).reshape(-1, 3)
    quat = np.array([s[4:8] for s in samples], dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(quat, axis=1, keepdims=True)
    # An all-zero quaternion (an unset field) is taken as no rotation rather than poisoning the chain.
    quat = np.where(norm > 0, quat / np.where(norm > 0, norm, 1.0), np.array([0.0, 0.0, 0.0, 1.0]))
    order = np.argsort(stamps, kind="stable")
    return stamps[order], trans[order], quat[order]


def _latest_at(stamps: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the latest sample at or before each query; the first sample for queries before all."""
    return np.clip(np.searchsorted(stamps, query, side="right") - 1, 0, len(stamps) - 1)


def _chain(edges, parent: str, child: str) -> tuple[str, str, str] | None:
    """(parent, middle, child) of a two-link chain parent->middle->child, if the edges hold one."""
    for (p, mid) in sorted(edges):
        if p == parent and (mid, child) in edges:
            return parent, mid, child
    return None


def track_from_tf(transforms: Iterable[tuple], parent: str | None = None, child: str | None = None) -> Track:
    """A ``"tf"`` Track: the child frame's origin x/y in metres in the parent frame, sorted by stamp.

    ``transforms`` yields ``(stamp_ns, parent_frame, child_frame, tx, ty, tz, qx, qy, qz, qw)``, one per
    TransformStamped of /tf (and /tf_static, if wanted). Leading '/' on frame ids is ignored. ``child``
    defaults to the first present of base_link, base_footprint, base; ``parent`` to the first of odom, map,
    world that reaches the child.

    The direct edge parent->child is used when present. Otherwise a two-link chain parent->middle->child
    (e.g. map->odom->base_link) is composed: at each stamp of the link with more samples, the latest sample
    of the other link at or before it (its first sample before that). Raises PositionError naming the
    available parent->child edges when neither exists.
    """
    edges: dict[tuple[str, str], list] = {}
    for tr in transforms:
        stamp, p, c, *rest = tr
        if len(rest) != 7:
            raise PositionError(f"a transform needs 10 fields (stamp, parent, child, tx, ty, tz, qx, qy, qz, qw), got {len(tr)}")
        edges.setdefault((_frame(p), _frame(c)), []).append((int(stamp), *map(float, rest)))
    if not edges:
        raise PositionError("no /tf transforms")
    available = _describe_edges(edges)

    if child is None:
        children = {c for (_, c) in edges}
        child = next((name for name in CHILD_FRAMES if name in children), None)
        if child is None:
            raise PositionError(f"no robot frame ({', '.join(CHILD_FRAMES)}) in /tf; pass child=. "
                                f"Available edges: {available}")
    child = _frame(child)
    if parent is None:
        reaches = [name for name in PARENT_FRAMES if (name, child) in edges or _chain(edges, name, child)]
        if not reaches:
            raise PositionError(f"no edge from {', '.join(PARENT_FRAMES)} to {child} in /tf; pass parent=. "
                                f"Available edges: {available}")
        parent = reaches[0]
    parent = _frame(parent)

    if (parent, child) in edges:
        stamps, trans, _ = _edge_arrays(edges[(parent, child)])
        return Track("tf", stamps, trans[:, :2])
    link = _chain(edges, parent, child)
    if link is None:
        raise PositionError(f"no transform {parent}->{child} in /tf, directly or through one frame. "
                            f"Available edges: {available}")
    _, mid, _ = link
    t_up, tr_up, q_up = _edge_arrays(edges[(parent, mid)])
    t_lo, tr_lo, _ = _edge_arrays(edges[(mid, child)])
    # The busier link sets the time base: base_link moves at odometry rate under a slow map->odom
    # correction, but a static base_footprint->base_link sits under a moving odom->base_footprint.
    if len(t_lo) >= len(t_up):
        stamps = t_lo
        i = _latest_at(t_up, stamps)
        tr_up, q_up = tr_up[i], q_up[i]
    else:
        stamps = t_up
        tr_lo = tr_lo[_latest_at(t_lo, stamps)]
    xyz = tr_up + _rotate(q_up, tr_lo)
    return Track("tf", stamps, xyz[:, :2])


# ------------------------------------------------------------------------------------ along the row

def along_track(track: Track) -> np.ndarray:
    """Distance along the direction of travel in metres at each sample of ``track``.

    The direction is the track's principal axis, oriented so positions grow from the first to the last
    sample, and the first sample is at 0; sideways jitter does not add to it. Exactly what
    :func:`phenocli.inputs.positions_from_latlon` gives for frames.csv latitudes/longitudes.
    """
    xy = track.xy_m
    if len(xy) == 0:
        return np.zeros(0)
    # positions_from_latlon takes degrees and runs them through the equirectangular step, which at the
    # equator (cos 0 = 1) maps degrees back to the very metres they came from. Feeding it metres as
    # equatorial degrees therefore projects planar metres unchanged (to ~1e-12 m), so bag tracks and
    # frames.csv latitudes share one projection.
    lat = np.degrees(xy[:, 1] / _R_EARTH)
    lon = np.degrees(xy[:, 0] / _R_EARTH)
    return np.asarray(positions_from_latlon(lat, lon), dtype=np.float64)


def path_length_m(track: Track, min_step_m: float = 1.0) -> float:
    """Length of the path in metres: the sum of its segment lengths after dropping samples closer than
    ``min_step_m`` to the last one kept (the last sample always ends the path).

    Decimating by distance moved, not by time, means a robot standing still adds nothing however long it
    waits, while a moving one keeps a sample every ``min_step_m``. Why 1 m: the Husky bag's standard GNSS
    (fixes quantised to 0.0001 arc-minute, about 0.18 m, plus decimetre noise) measures 395.6 m raw, 391 m
    at 0.2 m, 374 m at 0.5 m and 363 m at 1 m for a drive its odometry puts at 359 m; odometry itself moves
    by under 0.1 % between 0 and 1 m. A step of d cuts the corner of a turn of radius R by only about
    d^2 / (24 R^2) of its length (0.2 % for 1 m on a 5 m radius), and a straight row not at all.
    Pass ``min_step_m=0`` for the raw sum.
    """
    xy = track.xy_m
    if len(xy) < 2:
        return 0.0
    if min_step_m <= 0:
        kept = xy
    else:
        idx = [0]
        last = xy[0]
        # A sequential scan: whether a sample is kept depends on the previous one kept, not on its neighbour.
        for i in range(1, len(xy)):
            if math.hypot(xy[i, 0] - last[0], xy[i, 1] - last[1]) >= min_step_m:
                idx.append(i)
                last = xy[i]
        if idx[-1] != len(xy) - 1:
            idx.append(len(xy) - 1)
        kept = xy[idx]
    return float(np.hypot(*np.diff(kept, axis=0).T).sum())


def net_displacement_m(track: Track) -> float:
    """Straight-line distance in metres from the first to the last sample (0 for fewer than two)."""
    if len(track) < 2:
        return 0.0
    return float(np.hypot(*(track.xy_m[-1] - track.xy_m[0])))


def positions_at(track: Track, query_ns, max_gap_s: float = 2.0) -> np.ndarray:
    """Along-track position in metres (as :func:`along_track`) at each query stamp (int64 ns).

    Linear in time between the two samples around the query. NaN where the track cannot say: inside a gap
    between consecutive samples longer than ``max_gap_s`` (a query on a sample itself still gets it), or
    more than ``max_gap_s`` before the first / after the last sample; within ``max_gap_s`` outside the
    span the end value is held, as a camera often starts a moment before the first fix.
    """
    q = _stamps(query_ns)
    out = np.full(len(q), np.nan)
    if len(track) == 0 or len(q) == 0:
        return out
    t = track.stamps_ns
    along = along_track(track)
    gap_ns = max_gap_s * 1e9
    # Seconds from the first sample: float64 keeps sub-microsecond resolution over days, and keeps
    # int64 differences from being squared or divided as integers.
    ts = (t - t[0]) / 1e9
    qs = (q - t[0]) / 1e9
    out = np.interp(qs, ts, along)

    before = q < t[0]
    after = q > t[-1]
    out[before & ((t[0] - q) > gap_ns)] = np.nan
    out[after & ((q - t[-1]) > gap_ns)] = np.nan

    inside = ~(before | after)
    lo = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 1)
    hi = np.clip(lo + 1, 0, len(t) - 1)
    on_sample = t[lo] == q
    in_long_gap = inside & ~on_sample & ((t[hi] - t[lo]) > gap_ns)
    out[in_long_gap] = np.nan
    return out


def stationary(positions_m, stamps_ns, min_speed_m_s: float = 0.02) -> np.ndarray:
    """True for each frame taken while the robot stood still, in the order given.

    Speed at a frame is the change in position over the change in time between its neighbours in time
    (the frame before and after it; the one neighbour at either end), among frames with a finite
    position; it is stationary when that speed is below ``min_speed_m_s``. A central difference makes a
    frame at the very moment the robot stops or starts count as moving (half speed). A frame with a NaN
    position, a lone frame, or one whose neighbours share its stamp is never stationary.
    """
    pos = np.asarray(positions_m, dtype=np.float64).reshape(-1)
    t = _stamps(stamps_ns)
    if len(pos) != len(t):
        raise PositionError(f"{len(pos)} positions but {len(t)} stamps")
    result = np.zeros(len(pos), dtype=bool)
    valid = np.flatnonzero(np.isfinite(pos))
    if len(valid) < 2:
        return result
    valid = valid[np.argsort(t[valid], kind="stable")]
    p, s = pos[valid], t[valid]
    k = np.arange(len(valid))
    prev = np.maximum(k - 1, 0)
    nxt = np.minimum(k + 1, len(valid) - 1)
    dt = (s[nxt] - s[prev]) / 1e9
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.abs(p[nxt] - p[prev]) / dt
    result[valid] = (dt > 0) & (speed < min_speed_m_s)
    return result


def clock_offset_ns(header_ns, record_ns) -> int:
    """Median header stamp minus median record time, int ns, of the same messages (in any order):
    how far a publisher's clock and its latency put its stamps from the recorder's clock (0 for none)."""
    h, r = _stamps(header_ns), _stamps(record_ns)
    if len(h) != len(r):
        raise PositionError(f"{len(h)} header stamps but {len(r)} record times")
    return _median_ns(h) - _median_ns(r) if len(h) else 0


def _median_ns(t: np.ndarray) -> int:
    # in int64: float64 (np.median) rounds epoch nanoseconds to a quarter of a microsecond
    t = np.sort(t)
    lo, hi = int(t[(len(t) - 1) // 2]), int(t[len(t) // 2])
    return lo + (hi - lo) // 2


def choose_clock(header_track: Track | None, record_track: Track | None, header_ns, record_ns,
                 max_gap_s: float = MAX_CLOCK_GAP_S) -> tuple[str, str | None]:
    """(``"header"`` or ``"record"``, why): the clock to read the camera's positions on, with its track.

    ``header_track`` is the robot's path at its messages' header stamps and ``record_track`` the
    same samples at the times the bag recorder logged them; ``header_ns`` and ``record_ns`` are some
    camera images' header stamps and record times (int64 ns, the same images). Header stamps say
    when an image was taken, so they are the clock unless they are plainly not on the clock of the
    positions:

    * the position messages' header stamps do not advance (one value), or the images' do not (a
      camera clock that never ran: every stamp 0, or one frozen value);
    * the images' and the positions' :func:`clock_offset_ns` differ by more than ``max_gap_s``: a
      camera clock counting from power-on, GPS time against UTC (18 s), a computer far out of time
      sync. A stream that reaches the recorder late moves its offset by its delay too, seconds at
      worst, which is why the limit is well above that: a smaller clock difference stays unseen.

    None of these looks at where the track starts. ``"record"`` needs a record track with two
    distinct times. ``why`` is None for ``"header"``, else a sentence saying what was wrong.
    """
    header_ns, record_ns = _stamps(header_ns), _stamps(record_ns)
    if record_track is None or len(np.unique(record_track.stamps_ns)) < 2 or not len(header_ns):
        return "header", None
    instead = "positions are read at the bag's record times instead"
    if header_track is None or len(np.unique(header_track.stamps_ns)) < 2:
        return "record", f"the position messages' header stamps do not advance: {instead}"
    distinct = len(np.unique(header_ns))
    if len(header_ns) >= 2 and distinct == 1:
        return "record", (f"the camera's header stamps do not advance (one value, {int(header_ns[0])}, "
                          f"among {len(header_ns)} images): {instead}")
    gap_s = (clock_offset_ns(header_ns, record_ns)
             - clock_offset_ns(header_track.stamps_ns, record_track.stamps_ns)) / 1e9
    if abs(gap_s) > max_gap_s:
        return "record", (f"the camera's and the position messages' header stamps are {abs(gap_s):.1f} s apart "
                          f"against the recorder's clock, more than {max_gap_s:g} s (two clocks): {instead}")
    return "header", None
