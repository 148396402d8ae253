"""Positions along the row from bag tracks: GNSS, odometry and /tf, with numbers known by construction."""

import math
from pathlib import Path

import numpy as np
import pytest

from phenocli.bags.positions import (
    PositionError,
    Track,
    along_track,
    choose_clock,
    clock_offset_ns,
    net_displacement_m,
    path_length_m,
    positions_at,
    stationary,
    track_from_navsat,
    track_from_odometry,
    track_from_tf,
)
from phenocli.inputs import positions_from_latlon

R_EARTH = 6_378_137.0
LAT0, LON0 = 42.37, -71.15
NS = 1_000_000_000
T0 = 1_700_000_000 * NS  # a realistic epoch stamp, so int64 handling matters


def to_latlon(east, north, lat0=LAT0, lon0=LON0):
    """Inverse of inputs._local_metres: metres east/north of (lat0, lon0) to degrees."""
    lat = lat0 + np.degrees(np.asarray(north) / R_EARTH)
    lon = lon0 + np.degrees(np.asarray(east) / (R_EARTH * math.cos(math.radians(lat0))))
    return lat, lon


def straight_drive(heading_deg=30.0, speed=0.5, seconds=60.0, rate_hz=5.0, noise_m=0.0, seed=0):
    """Stamps, true distance, lat, lon of a straight drive at ``heading_deg`` counter-clockwise from east."""
    t = np.arange(0.0, seconds + 1e-9, 1.0 / rate_hz)
    s = speed * t
    h = math.radians(heading_deg)
    east, north = s * math.cos(h), s * math.sin(h)
    if noise_m:
        # Uniform in a disk of radius noise_m: no fix is more than noise_m from the truth.
        rng = np.random.default_rng(seed)
        r = noise_m * np.sqrt(rng.uniform(size=len(t)))
        a = rng.uniform(0, 2 * math.pi, size=len(t))
        east, north = east + r * np.cos(a), north + r * np.sin(a)
    lat, lon = to_latlon(east, north)
    return T0 + np.round(t * NS).astype(np.int64), s, lat, lon


def tf(stamp_s, parent, child, x=0.0, y=0.0, z=0.0, yaw=0.0):
    return (T0 + int(round(stamp_s * NS)), parent, child, x, y, z, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


# ------------------------------------------------------------------------------------------ GNSS

def test_noisy_gnss_drive_gives_distance_along_row_to_3cm():
    stamps, s, lat, lon = straight_drive(noise_m=0.02)
    track = track_from_navsat(stamps, lat, lon)
    assert track.source == "navsatfix" and track.stamps_ns.dtype == np.int64
    along = along_track(track)
    assert along[0] == 0.0 and along[-1] > 29.9
    # The zero is the first fix, itself off by up to 2 cm: compare up to that constant.
    err = along - s
    err -= err.mean()
    assert np.abs(err).max() < 0.03
    # Sideways jitter does not lengthen the path once decimated to 1 m steps; the straight line is 30 m.
    assert path_length_m(track) == pytest.approx(30.0, abs=0.05)
    assert net_displacement_m(track) == pytest.approx(30.0, abs=0.04)
    # Raw segment sums are inflated by the jitter: the reason for the decimation.
    assert path_length_m(track, min_step_m=0) > 30.1


def test_along_track_is_positions_from_latlon_on_the_same_fixes():
    stamps, _, lat, lon = straight_drive(heading_deg=-110.0, noise_m=0.5, seconds=30)
    along = along_track(track_from_navsat(stamps, lat, lon))
    np.testing.assert_allclose(along, positions_from_latlon(lat, lon), atol=1e-9)


def test_positions_at_image_stamps_between_fixes_to_the_millimetre():
    stamps, _, lat, lon = straight_drive(rate_hz=1.0, seconds=40)
    track = track_from_navsat(stamps, lat, lon)
    image_s = np.arange(0.37, 40.0, 0.61)  # never on a fix
    got = positions_at(track, T0 + np.round(image_s * NS).astype(np.int64))
    np.testing.assert_allclose(got, 0.5 * image_s, atol=1e-3)


def test_navsat_drops_no_fix_and_nan_and_sorts_by_stamp():
    stamps, s, lat, lon = straight_drive(rate_hz=1.0, seconds=10)
    status = (np.arange(len(stamps)) % 3).astype(np.int8)  # STATUS_FIX, _SBAS_FIX, _GBAS_FIX all count
    lat, lon, status = lat.copy(), lon.copy(), status.copy()
    lat[3] = np.nan
    status[5] = -1  # STATUS_NO_FIX
    lon[5] += 1.0   # and a wild value, which must not reach the track
    order = np.random.default_rng(1).permutation(len(stamps))
    track = track_from_navsat(stamps[order], lat[order], lon[order], status[order])
    keep = np.ones(len(stamps), bool)
    keep[[3, 5]] = False
    np.testing.assert_array_equal(track.stamps_ns, stamps[keep])
    np.testing.assert_allclose(along_track(track), s[keep], atol=1e-6)
    with pytest.raises(PositionError, match="no usable GNSS fix"):
        track_from_navsat(stamps[:2], lat[:2], lon[:2], [-1, -1])


# -------------------------------------------------------------------------------------- odometry

def test_odometry_path_length_and_displacement_known_by_construction():
    # 10 m east, then 5 m north, at 0.5 m/s sampled at 10 Hz.
    t = np.arange(0, 301) * 0.1
    x = np.minimum(0.5 * t, 10.0)
    y = np.clip(0.5 * t - 10.0, 0.0, None)
    track = track_from_odometry(T0 + np.round(t * NS).astype(np.int64), x, y)
    assert track.source == "odometry"
    assert path_length_m(track, min_step_m=0) == pytest.approx(15.0, abs=1e-9)
    # 1 m decimation may cut the corner by a few cm at most.
    assert path_length_m(track) == pytest.approx(15.0, abs=0.05)
    assert net_displacement_m(track) == pytest.approx(math.hypot(10, 5), abs=1e-9)


def test_along_track_grows_with_time_whatever_the_heading():
    t = np.arange(0, 50) * 0.2
    track = track_from_odometry(T0 + np.round(t * NS).astype(np.int64), 3.0 - 0.4 * t, 7.0 + 0.0 * t)  # westward
    along = along_track(track)
    assert along[0] == 0.0
    np.testing.assert_allclose(along, 0.4 * t, atol=1e-9)


def test_standing_robot_adds_no_path_length():
    # A robot waiting 60 s with 3 cm jitter: raw sums grow with the wait, decimated ones do not.
    rng = np.random.default_rng(3)
    t = np.arange(600) * 0.1
    track = track_from_odometry(T0 + np.round(t * NS).astype(np.int64),
                                rng.uniform(-0.03, 0.03, 600), rng.uniform(-0.03, 0.03, 600))
    assert path_length_m(track) < 0.1
    assert path_length_m(track, min_step_m=0) > 5.0


# -------------------------------------------------------------------------------------------- /tf

def drive_tf(slash=""):
    out = [tf(k * 0.1, f"{slash}odom", f"{slash}base_link", x=0.05 * k) for k in range(100)]
    out += [tf(k * 1.0, f"{slash}map", f"{slash}odom") for k in range(10)]
    return out


def test_tf_direct_edge_with_default_frames():
    track = track_from_tf(drive_tf(), None, None)
    assert track.source == "tf" and len(track) == 100
    np.testing.assert_allclose(track.xy_m[:, 0], 0.05 * np.arange(100), atol=1e-12)
    np.testing.assert_allclose(along_track(track), 0.05 * np.arange(100), atol=1e-9)


def test_tf_leading_slash_frame_ids_ros1():
    track = track_from_tf(drive_tf(slash="/"), None, None)
    assert len(track) == 100
    same = track_from_tf(drive_tf(slash="/"), "/odom", "base_link")
    np.testing.assert_array_equal(same.xy_m, track.xy_m)


def test_tf_missing_edge_lists_available_edges():
    with pytest.raises(PositionError) as err:
        track_from_tf(drive_tf(), "odom", "camera_link")
    msg = str(err.value)
    assert "odom->camera_link" in msg and "map->odom (10)" in msg and "odom->base_link (100)" in msg
    with pytest.raises(PositionError, match="pass child="):
        track_from_tf([tf(0, "odom", "arm")], None, None)
    with pytest.raises(PositionError, match="no /tf transforms"):
        track_from_tf([], None, None)


def test_tf_two_link_chain_map_odom_base_link():
    # map->odom: odom origin at (10, 0) in map, turned 90 degrees; then 2 m further east in map from t=5 s.
    chain = [tf(k * 0.1, "odom", "base_link", x=0.05 * k) for k in range(100)]
    chain += [tf(0.0, "map", "odom", x=10.0, yaw=math.pi / 2), tf(5.0, "map", "odom", x=12.0, yaw=math.pi / 2)]
    track = track_from_tf(chain, "map", "base_link")
    k = np.arange(100)
    np.testing.assert_allclose(track.xy_m[:, 0], np.where(k * 0.1 >= 5.0 - 1e-9, 12.0, 10.0), atol=1e-9)
    np.testing.assert_allclose(track.xy_m[:, 1], 0.05 * k, atol=1e-9)


def test_tf_chain_through_a_static_link_uses_the_moving_one_for_time():
    chain = [tf(k * 0.1, "odom", "base_footprint", x=0.05 * k) for k in range(50)]
    chain.append(tf(0.0, "base_footprint", "base_link", x=0.2))  # static offset, published once
    track = track_from_tf(chain, None, None)
    assert len(track) == 50  # base_link chosen, reached from odom through base_footprint
    np.testing.assert_allclose(track.xy_m[:, 0], 0.05 * np.arange(50) + 0.2, atol=1e-12)
    only_footprint = track_from_tf(chain[:-1], None, None)
    np.testing.assert_allclose(only_footprint.xy_m[:, 0], 0.05 * np.arange(50), atol=1e-12)


# ---------------------------------------------------------------------------- interpolation, stops

def gapped_track():
    # 1 Hz samples at 0..10 s and 20..30 s, 0.5 m/s, along x.
    t = np.concatenate([np.arange(0, 11), np.arange(20, 31)]).astype(float)
    return track_from_odometry(T0 + np.round(t * NS).astype(np.int64), 0.5 * t, 0.0 * t)


def test_positions_at_nan_outside_span_and_in_long_gaps():
    track = gapped_track()
    q_s = np.array([-2.5, -1.0, 0.0, 4.25, 10.0, 10.5, 15.0, 19.5, 20.0, 29.5, 31.5, 33.0])
    got = positions_at(track, T0 + np.round(q_s * NS).astype(np.int64), max_gap_s=2.0)
    want = np.array([np.nan, 0.0, 0.0, 2.125, 5.0, np.nan, np.nan, np.nan, 10.0, 14.75, 15.0, np.nan])
    np.testing.assert_allclose(got, want, atol=1e-9)  # NaN where want is NaN
    # A wider allowance bridges the 10 s gap linearly.
    got = positions_at(track, [T0 + 15 * NS], max_gap_s=10.0)
    np.testing.assert_allclose(got, [7.5], atol=1e-9)


def test_positions_at_single_sample_track_holds_it():
    track = track_from_odometry([T0], [1.0], [2.0])
    got = positions_at(track, [T0 - NS, T0, T0 + 3 * NS])
    np.testing.assert_array_equal(np.isnan(got), [False, False, True])
    assert got[0] == 0.0 and got[1] == 0.0


def test_stationary_flags_a_five_second_stop():
    # 0.5 m/s for 10 s, standing 10..15 s, then on again; frames every 0.5 s, handed over shuffled.
    t = np.arange(0, 25.01, 0.5)
    pos = np.where(t < 10, 0.5 * t, np.where(t <= 15, 5.0, 5.0 + 0.5 * (t - 15)))
    order = np.random.default_rng(2).permutation(len(t))
    flags = stationary(pos[order], T0 + np.round(t[order] * NS).astype(np.int64))
    # Only frames with both neighbours inside the stop; the stop's first and last frames see half speed.
    np.testing.assert_array_equal(flags, ((t > 10) & (t < 15))[order])


def test_stationary_nan_and_single_frames_are_not_stationary():
    assert stationary([1.0], [T0]).tolist() == [False]
    assert stationary([], []).tolist() == []
    flags = stationary([1.0, np.nan, 1.0, 1.0], T0 + NS * np.arange(4))
    assert flags.tolist() == [True, False, True, True]
    assert stationary([np.nan, 2.0], [T0, T0 + NS]).tolist() == [False, False]


def test_track_rejects_unsorted_or_mismatched_arrays():
    with pytest.raises(PositionError, match="not sorted"):
        Track("odometry", [2, 1], [[0, 0], [1, 1]])
    with pytest.raises(PositionError, match="stamps"):
        track_from_odometry([1, 2], [0.0], [0.0])


# ----------------------------------------------------------------------------- a real Husky drive

HUSKY_BAG = Path(__file__).resolve().parents[2] / "shared" / "data" / "rosbags" / "robot_localization" / "test1.bag"


def _sub_track(track, start_ns, end_ns):
    m = (track.stamps_ns >= start_ns) & (track.stamps_ns <= end_ns)
    return Track(track.source, track.stamps_ns[m], track.xy_m[m])


@pytest.mark.skipif(not HUSKY_BAG.is_file(), reason=f"no {HUSKY_BAG}")
def test_husky_gnss_and_wheel_odometry_agree_on_distance():
    from rosbags.rosbag1 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    fix, odom = [], []
    with Reader(HUSKY_BAG) as reader:
        conns = [c for c in reader.connections if c.topic in ("/fix", "/husky_velocity_controller/odom")]
        for conn, _, raw in reader.messages(connections=conns):
            msg = ts.deserialize_ros1(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * NS + msg.header.stamp.nanosec
            if conn.topic == "/fix":
                fix.append((stamp, msg.latitude, msg.longitude, msg.status.status))
            else:
                odom.append((stamp, msg.pose.pose.position.x, msg.pose.pose.position.y))
    assert len(fix) > 900 and len(odom) > 3900
    gnss = track_from_navsat([f[0] for f in fix], [f[1] for f in fix], [f[2] for f in fix], [f[3] for f in fix])
    wheel = track_from_odometry([o[0] for o in odom], [o[1] for o in odom], [o[2] for o in odom])

    path_g, path_o = path_length_m(gnss), path_length_m(wheel)
    net_g, net_o = net_displacement_m(gnss), net_displacement_m(wheel)
    print(f"\nHusky test1.bag: {len(gnss)} fixes, {len(wheel)} odometry poses over "
          f"{(gnss.stamps_ns[-1] - gnss.stamps_ns[0]) / NS:.1f} s")
    print(f"  path length  GNSS {path_g:.2f} m  odometry {path_o:.2f} m  "
          f"diff {path_g - path_o:+.2f} m ({100 * (path_g - path_o) / path_o:+.2f} %)")
    print(f"  raw path     GNSS {path_length_m(gnss, 0):.2f} m  odometry {path_length_m(wheel, 0):.2f} m")
    print(f"  net displacement  GNSS {net_g:.2f} m  odometry {net_o:.2f} m  diff {net_g - net_o:+.2f} m "
          f"({100 * abs(net_g - net_o) / path_o:.2f} % of the distance driven)")

    # Skid-steer wheel odometry over-counts distance by a few percent when the wheels slip, and what
    # jitter is left in standard GNSS after 1 m decimation adds about 1 %: measured +1.3 %, allow 3 %.
    assert path_g == pytest.approx(path_o, rel=0.03)

    # The drive is a ~360 m loop ending near its start, so net displacement is small for both; their
    # difference is the odometry's dead-reckoned end-point drift (heading error integrated over the loop),
    # measured 17.4 m or 4.9 % of the distance driven; dead reckoning is not trusted past 10 %.
    assert net_g < 0.1 * path_g and net_o < 0.1 * path_o
    assert abs(net_g - net_o) < 0.1 * path_o

    # Drift cancels over short stretches: straight-line distance in each 30 s window (about 25 m).
    start = max(gnss.stamps_ns[0], wheel.stamps_ns[0])
    edges = np.arange(start, min(gnss.stamps_ns[-1], wheel.stamps_ns[-1]), 30 * NS)
    chords = np.array([[net_displacement_m(_sub_track(tr, a, b)) for tr in (gnss, wheel)]
                       for a, b in zip(edges[:-1], edges[1:])])
    ratio = np.median(chords[:, 0] / chords[:, 1])
    print(f"  30 s windows: {len(chords)}, chord sums GNSS {chords[:, 0].sum():.2f} m odometry "
          f"{chords[:, 1].sum():.2f} m, median GNSS/odometry {ratio:.4f}")
    # Measured 0.988: within the same few-percent slip allowance.
    assert ratio == pytest.approx(1.0, abs=0.03)


# ------------------------------------------------------------------------------- the position clock

def _odometry_at(stamps_ns):
    return track_from_odometry(stamps_ns, 0.1 * np.arange(len(stamps_ns)), np.zeros(len(stamps_ns)))


def test_clock_offset_is_the_median_header_stamp_less_the_median_record_time():
    rec = T0 + np.arange(5) * NS
    assert clock_offset_ns(rec - 50_000_000, rec) == -50_000_000
    assert clock_offset_ns((rec - 50_000_000)[::-1], rec) == -50_000_000       # order does not matter
    assert clock_offset_ns([], []) == 0
    with pytest.raises(PositionError):
        clock_offset_ns([1, 2], [1])


@pytest.mark.parametrize("late_track_s", [0, 3.5, 30])
@pytest.mark.parametrize("image_delay_s, track_delay_s", [(0.08, 0.005), (0.05, 3.0), (2.5, 0.0)])
def test_the_header_clock_stays_through_delays_a_late_track_and_a_repeated_stamp(late_track_s, image_delay_s,
                                                                                 track_delay_s):
    # Images and positions logged late, seconds late for a slow node or a radio link; the track may
    # start well after the camera, and a driver may send one stamp twice.
    t = T0 + int(late_track_s * NS) + np.arange(10) * NS
    images = T0 + np.arange(20) * 100_000_000
    images[5] = images[4]
    clock, why = choose_clock(_odometry_at(t), _odometry_at(t + int(track_delay_s * NS)), images,
                              images + int(image_delay_s * NS))
    assert (clock, why) == ("header", None)


@pytest.mark.parametrize("header, says", [("zero", "do not advance"), ("frozen", "do not advance"),
                                          ("since power-on", "are 1700000000.0 s apart"),
                                          ("30 s behind", "are 30.0 s apart"), ("GPS time", "are 18.0 s apart")])
def test_a_camera_clock_of_its_own_gives_way_to_the_record_clock(header, says):
    t = T0 + np.arange(10) * NS
    rec = T0 + 60 * NS + np.arange(8) * 100_000_000           # outside the track: the rule does not look at spans
    hdr = {"zero": np.zeros(8, np.int64), "frozen": np.full(8, t[4]), "since power-on": rec - T0,
           "30 s behind": rec - 30 * NS, "GPS time": rec + 18 * NS}[header]
    clock, why = choose_clock(_odometry_at(t), _odometry_at(t), hdr, rec)
    assert clock == "record" and says in why and why.endswith("positions are read at the bag's record times instead")


def test_positions_with_a_frozen_header_stamp_give_way_to_the_record_clock():
    t = T0 + np.arange(10) * NS
    clock, why = choose_clock(_odometry_at(np.zeros(10, np.int64)), _odometry_at(t), t[2:8], t[2:8])
    assert clock == "record" and why.startswith("the position messages' header stamps do not advance")


def test_without_a_usable_record_track_or_images_the_header_clock_stays():
    t = T0 + np.arange(10) * NS
    zeros = np.zeros(5, np.int64)
    assert choose_clock(_odometry_at(t), None, zeros, t[:5]) == ("header", None)
    assert choose_clock(_odometry_at(t), _odometry_at(np.full(10, T0)), zeros, t[:5]) == ("header", None)
    assert choose_clock(_odometry_at(t), _odometry_at(t), zeros[:0], zeros[:0]) == ("header", None)
    # clocks 9.5 s apart are within the limit: a stream that late cannot be told from another clock
    assert choose_clock(_odometry_at(t), _odometry_at(t), t[:5] + 9_500_000_000, t[:5]) == ("header", None)
