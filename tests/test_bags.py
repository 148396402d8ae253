"""ROS bags as input: every storage format, image encodings, pairing, calibration, positions,
sampling, damaged files and the real bags in ../shared/data/rosbags.

Bags are written here with the rosbags writers (phenocli.bags.writer); everything extracted is
compared with what was written, so the ground truth is known by construction.
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from phenocli.bags.extract import ExtractOptions, extract, frame_name
from phenocli.bags.reader import Bag
from phenocli.bags.writer import StereoFrame, latlon_of, write_stereo_bag
from phenocli.calibration import load_calibration
from phenocli.cli import app
from phenocli.errors import PhenoError

SHARED_BAGS = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "rosbags"
T0 = 1_700_000_000_000_000_000
FX, B = 500.0, 0.12
W, H = 64, 48


def cameras(width=W, height=H) -> tuple[dict, dict]:
    K = [FX, 0, width / 2 - 0.5, 0, FX, height / 2 - 0.5, 0, 0, 1]
    left = {"width": width, "height": height, "K": K, "D": [0.0] * 5, "R": np.eye(3).ravel().tolist(),
            "P": [FX, 0, width / 2 - 0.5, 0, 0, FX, height / 2 - 0.5, 0, 0, 0, 1, 0]}
    right = dict(left, P=[FX, 0, width / 2 - 0.5, -FX * B, 0, FX, height / 2 - 0.5, 0, 0, 0, 1, 0])
    return left, right


def frames(n=4, seed=0, period_ns=500_000_000) -> list[StereoFrame]:
    rng = np.random.default_rng(seed)
    return [StereoFrame(T0 + i * period_ns, rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                        rng.integers(0, 256, (H, W, 3), dtype=np.uint8)) for i in range(n)]


def bag_path(tmp_path: Path, storage: str, name="drive") -> Path:
    return tmp_path / (f"{name}.bag" if storage.startswith("ros1") else name)


def read_png(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


# --------------------------------------------------------------------------------------------
# formats and encodings

@pytest.mark.parametrize("storage", ["ros1", "ros1-bz2", "ros1-lz4", "sqlite3", "mcap"])
def test_every_storage_extracts_pixels_calibration_and_positions_exactly(tmp_path, storage):
    fr = frames(4)
    odo = [(f.stamp_ns, 0.25 * i, 0.0) for i, f in enumerate(fr)]
    p = write_stereo_bag(bag_path(tmp_path, storage), fr, storage=storage, encoding="bgr8", cameras=cameras(),
                         odometry=odo, right_delay_ns=3_000_000)
    res = extract(p, tmp_path / "out", ExtractOptions())
    assert (res.pairs, res.written, res.unmatched_left, res.unmatched_right) == (4, 4, 0, 0)
    for f in fr:
        name = frame_name(f.stamp_ns)
        assert np.array_equal(read_png(tmp_path / "out" / "left" / f"{name}.png"), f.left)
        assert np.array_equal(read_png(tmp_path / "out" / "right" / f"{name}.png"), f.right)
    cal = load_calibration(tmp_path / "out" / "calibration")
    assert cal.fx == FX and abs(cal.baseline_m - B) < 1e-12 and cal.image_size == (W, H)
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    assert np.allclose(table["position_m"], [0.0, 0.25, 0.5, 0.75], atol=1e-3)
    assert res.position_source == "odometry"


@pytest.mark.parametrize("encoding", ["rgb8", "bgra8", "rgba8", "mono8", "mono16", "png", "jpeg",
                                      "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"])
def test_image_encodings_come_out_in_opencv_order(tmp_path, encoding):
    fr = frames(2, seed=3)
    p = write_stereo_bag(tmp_path / "e.bag", fr, storage="ros1", encoding=encoding, cameras=cameras())
    extract(p, tmp_path / "out", ExtractOptions())
    for f in fr:
        name = frame_name(f.stamp_ns)
        got = next((tmp_path / "out" / "left").glob(f"{name}.*"))
        img = cv2.imread(str(got), cv2.IMREAD_UNCHANGED)
        if encoding in ("rgb8", "bgra8", "rgba8", "png"):
            assert np.array_equal(img, f.left)
        elif encoding == "mono8":
            assert np.array_equal(img, cv2.cvtColor(f.left, cv2.COLOR_BGR2GRAY))
        elif encoding == "mono16":
            assert img.dtype == np.uint16
            assert np.array_equal(img, cv2.cvtColor(f.left, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257)
        elif encoding == "jpeg":   # the payload is written as it is: byte for byte the encoder's output
            assert got.suffix == ".jpg"
            assert got.read_bytes() == cv2.imencode(".jpg", f.left)[1].tobytes()
        else:   # Bayer: a flat colour comes back as that colour, so R and B are not swapped
            pass
    if encoding.startswith("bayer_"):
        flat = np.zeros((H, W, 3), np.uint8)
        flat[:] = (30, 120, 220)   # B, G, R
        p2 = write_stereo_bag(tmp_path / "flat.bag", [StereoFrame(T0, flat, flat)], storage="ros1", encoding=encoding)
        extract(p2, tmp_path / "flat", ExtractOptions())
        img = read_png(tmp_path / "flat" / "left" / f"{frame_name(T0)}.png")
        assert np.abs(img[4:-4, 4:-4].astype(int) - flat[4:-4, 4:-4]).max() <= 1


def test_navsat_positions_to_the_millimetre_and_stationary_frames(tmp_path):
    fr = frames(8, period_ns=1_000_000_000)
    dist = [0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.5, 2.0]      # stands still from frame 2 to 5
    heading = np.radians(30.0)
    fixes = []
    for f, d in zip(fr, dist):
        fixes.append((f.stamp_ns, *latlon_of(d * np.cos(heading), d * np.sin(heading), 42.3758, -71.1474)))
    p = write_stereo_bag(tmp_path / "gps", fr, storage="mcap", encoding="bgr8", cameras=cameras(), navsat=fixes)
    res = extract(p, tmp_path / "out", ExtractOptions())
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    assert res.position_source == "navsat"
    assert np.abs(table["position_m"].to_numpy() - dist).max() < 1e-3
    assert table["stationary"].tolist() == [False, False, False, True, True, False, False, False]


def test_pairs_match_by_stamp_and_strays_are_reported(tmp_path):
    fr = frames(3)
    stray = StereoFrame(T0 + 5 * 500_000_000, fr[0].left, fr[0].right)
    p = tmp_path / "p.bag"
    write_stereo_bag(p, fr, storage="ros1", cameras=cameras(), right_delay_ns=4_000_000)
    # a second bag whose right camera misses one frame: write lefts of 4 frames, rights of 3
    from phenocli.bags import writer as wr
    out = wr._Out(tmp_path / "q.bag", "ros1")
    try:
        for f in fr + [stray]:
            out.write("/cam/left/image_raw", wr.image_message(out, f.left, "bgr8", f.stamp_ns, "l"), f.stamp_ns)
            if f is not stray:
                out.write("/cam/right/image_raw", wr.image_message(out, f.right, "bgr8", f.stamp_ns + 2_000_000, "r"),
                          f.stamp_ns + 2_000_000)
    finally:
        out.close()
    res = extract(tmp_path / "q.bag", tmp_path / "out", ExtractOptions(calib=None))
    assert (res.pairs, res.unmatched_left, res.unmatched_right) == (3, 1, 0)
    assert "no usable CameraInfo (left missing; right missing)" in " ".join(res.notes)
    # a tolerance tighter than the 2 ms offset pairs nothing
    res = extract(tmp_path / "q.bag", tmp_path / "out2", ExtractOptions(tolerance_s=0.001))
    assert res.pairs == 0 and res.unmatched_left == 4


def test_topic_choice_prefers_rectified_colour_and_errors_list_topics(tmp_path):
    from phenocli.bags import writer as wr
    f = frames(1)[0]
    out = wr._Out(tmp_path / "t.bag", "ros1")
    try:
        for topic in ("/stereo/left/image_raw", "/stereo/right/image_raw", "/stereo/left/image_rect_color",
                      "/stereo/right/image_rect_color"):
            out.write(topic, wr.image_message(out, f.left if "left" in topic else f.right, "bgr8", f.stamp_ns, "c"),
                      f.stamp_ns)
    finally:
        out.close()
    res = extract(tmp_path / "t.bag", tmp_path / "out", ExtractOptions())
    assert (res.left_topic, res.right_topic) == ("/stereo/left/image_rect_color", "/stereo/right/image_rect_color")
    with pytest.raises(PhenoError, match=r"topic /nope \(--left\) is not in the bag; its topics: .*image_raw"):
        extract(tmp_path / "t.bag", tmp_path / "out", ExtractOptions(left="/nope"))


def test_windows_sampling_and_rerun(tmp_path):
    fr = frames(10, period_ns=1_000_000_000)
    odo = [(f.stamp_ns, 0.1 * i, 0.0) for i, f in enumerate(fr)]
    p = write_stereo_bag(tmp_path / "w.bag", fr, storage="ros1", cameras=cameras(), odometry=odo)
    assert extract(p, tmp_path / "a", ExtractOptions(every=3)).frames == 4            # 0, 3, 6, 9
    assert extract(p, tmp_path / "b", ExtractOptions(start_s=2.0, end_s=5.5)).frames == 4   # 2, 3, 4, 5
    assert extract(p, tmp_path / "c", ExtractOptions(min_travel_m=0.25)).frames == 4   # 0, .3, .6, .9 m
    again = extract(p, tmp_path / "a", ExtractOptions(every=3))
    assert (again.written, again.existing) == (0, 4)
    # a window that starts after the bag ends is named as such, before any folder is made
    with pytest.raises(PhenoError, match=r"--start 100 s is at or after the end of the bag, which spans 9.0 s"):
        extract(p, tmp_path / "late", ExtractOptions(start_s=100.0))
    assert not (tmp_path / "late").exists()


def test_a_corrupt_image_is_recorded_and_skipped(tmp_path):
    from phenocli.bags import writer as wr
    fr = frames(3)
    out = wr._Out(tmp_path / "c.bag", "ros1")
    try:
        for i, f in enumerate(fr):
            for side, img in (("left", f.left), ("right", f.right)):
                msg = wr.image_message(out, img, "jpeg", f.stamp_ns, side)
                if i == 1 and side == "left":
                    msg.data[20:] = 0     # JPEG body wiped: does not decode
                    msg.data = msg.data[:60]
                out.write(f"/cam/{side}/image_raw/compressed", msg, f.stamp_ns)
    finally:
        out.close()
    res = extract(tmp_path / "c.bag", tmp_path / "out", ExtractOptions())
    assert res.written == 2 and len(res.failures) == 1
    bad = pd.read_csv(tmp_path / "out" / "failures.csv")
    assert bad["frame"].astype(str).tolist() == [frame_name(fr[1].stamp_ns)]
    assert "corrupt" in bad["problem"][0]


# --------------------------------------------------------------------------------------------
# damaged files

def _ros1_bag(tmp_path: Path, n=6, storage="ros1") -> tuple[Path, list[StereoFrame]]:
    fr = frames(n)
    return write_stereo_bag(tmp_path / "d.bag", fr, storage=storage, cameras=cameras()), fr


def cut_copy(bag: Path, to: Path) -> Path:
    """``to``: the first 60 % of ``bag``'s bytes, as a recording cut short (a card pulled, power lost)."""
    to.write_bytes(bag.read_bytes()[: int(bag.stat().st_size * 0.6)])
    return to


def test_truncated_ros1_bag_keeps_the_frames_before_the_cut(tmp_path):
    p, fr = _ros1_bag(tmp_path)
    cut = cut_copy(p, tmp_path / "cut.bag")
    res = extract(cut, tmp_path / "out", ExtractOptions())
    assert 1 <= res.frames < len(fr)
    assert res.damage and "cut short" in res.damage
    names = sorted(x.stem for x in (tmp_path / "out" / "left").iterdir())
    assert names == [frame_name(f.stamp_ns) for f in fr[: res.frames]]
    result = CliRunner().invoke(app, ["extract", str(cut), "--out", str(tmp_path / "cli"), "-q"])
    assert result.exit_code == 1
    assert "cut.bag: damaged or cut short at byte" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("storage", ["ros1", "ros1-lz4"])
def test_bag_without_index_reads_every_frame(tmp_path, storage):
    p, fr = _ros1_bag(tmp_path, storage=storage)
    data = bytearray(p.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    index_pos = struct.unpack_from("<Q", data, at)[0]
    struct.pack_into("<Q", data, at, 0)                 # what a recorder that lost power leaves
    active = tmp_path / "drive.bag.active"
    active.write_bytes(bytes(data[:index_pos]))
    with Bag(active) as bag:
        assert bag.info.storage == "bag (no index)"
        assert bag.info.topics["/stereo/left/image_rect_color"].count == len(fr)
    res = extract(active, tmp_path / "out", ExtractOptions())
    assert res.frames == len(fr) and res.damage is None
    assert np.array_equal(read_png(tmp_path / "out" / "left" / f"{frame_name(fr[-1].stamp_ns)}.png"), fr[-1].left)


def test_truncated_mcap_keeps_frames_and_truncated_sqlite_fails_cleanly(tmp_path):
    fr = frames(6)
    p = write_stereo_bag(tmp_path / "m", fr, storage="mcap", cameras=cameras())
    mcap = next(p.glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: int(mcap.stat().st_size * 0.7)])
    res = extract(cut, tmp_path / "out", ExtractOptions())
    assert 1 <= res.frames < len(fr) and res.damage
    s = write_stereo_bag(tmp_path / "s", fr, storage="sqlite3", cameras=cameras())
    db = next(s.glob("*.db3"))
    db.write_bytes(db.read_bytes()[:4096])
    result = CliRunner().invoke(app, ["extract", str(s), "--out", str(tmp_path / "o2"), "-q"])
    assert result.exit_code == 2
    assert result.output.count("\n") == 1 and str(s) in result.output


def test_not_a_bag_and_missing_bag_give_one_line(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"not a bag at all\n" * 10)
    for target in (junk, tmp_path / "missing.bag"):
        result = CliRunner().invoke(app, ["topics", str(target)])
        assert result.exit_code == 2 and result.output.count("\n") == 1 and target.name in result.output


# --------------------------------------------------------------------------------------------
# bags as the input of pipeline commands

def test_a_folder_of_bags_goes_past_a_bad_one(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    for i in range(2):
        write_stereo_bag(drives / f"row{i}.bag", frames(2, seed=i), storage="ros1", cameras=cameras())
    (drives / "broken.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 40)
    dry = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q", "--dry-run"])
    assert dry.exit_code == 1 and f"bag {drives / 'broken.bag'}: skipped" in dry.output, dry.output
    result = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q"])
    assert result.exit_code == 1, result.output
    for i in range(2):
        assert len(list((tmp_path / "out" / f"row{i}" / "disparity").glob("*.npy"))) == 2
    bad = pd.read_csv(tmp_path / "out" / "failures.csv")
    assert bad["source"].tolist() == [str(drives / "broken.bag")]


# --------------------------------------------------------------------------------------------
# the real bags

@pytest.mark.skipif(not SHARED_BAGS.is_dir(), reason="../shared/data/rosbags is absent")
def test_real_turtlesim_bags_open_in_every_compression():
    d = SHARED_BAGS / "rosbag_js"
    counts = {}
    for name in ("example.bag", "example-bz2.bag", "example-lz4.bag"):
        with Bag(d / name) as bag:
            counts[name] = {k: t.count for k, t in bag.info.topics.items()}
            n = sum(1 for _ in bag.messages(["/turtle1/pose"]))
            poses = [bag.decode(m) for m, _ in zip(bag.messages(["/turtle1/pose"]), range(3))]
        assert n == 1344 and poses[0].x > 0
    assert counts["example.bag"] == counts["example-bz2.bag"] == counts["example-lz4.bag"]
    with Bag(d / "example-unsorted-chunks.bag") as bag:
        stamps = [m.log_ns for m in bag.messages()]
        assert len(stamps) == 3 and stamps == sorted(stamps)
    with Bag(d / "no-messages.bag") as bag:
        assert bag.info.topics == {}
    with pytest.raises(PhenoError, match="no left/right image topic pair"):
        extract(d / "no-messages.bag", Path("/nonexistent-out"), ExtractOptions())


@pytest.mark.skipif(not SHARED_BAGS.is_dir(), reason="../shared/data/rosbags is absent")
def test_real_husky_bag_lists_its_topics():
    result = CliRunner().invoke(app, ["topics", str(SHARED_BAGS / "robot_localization" / "test1.bag")])
    assert result.exit_code == 0
    assert "/fix" in result.output and "989" in result.output and "position (GNSS)" in result.output
    assert "3952" in result.output


def test_count_on_a_bag_gives_the_csvs_of_the_folder(tmp_path):
    """The example row as a robot would record it (JPEG CompressedImage, CameraInfo, Odometry):
    `phenocli count` on the bag writes the same tables as on the folder, frame names aside."""
    from phenocli.bags.writer import bag_from_folder
    example = Path(__file__).resolve().parents[1] / "examples" / "sorghum_row"
    scene = tmp_path / "scene"
    shutil.copytree(example, scene, ignore=shutil.ignore_patterns("truth"))
    for side in ("left", "right"):  # two frames keep it quick
        for p in sorted((scene / side).iterdir())[2:]:
            p.unlink()
    drives = tmp_path / "drives"
    drives.mkdir()
    bag = bag_from_folder(scene, drives / "row.bag", storage="ros1-lz4")
    shutil.copy(scene / "plots.csv", drives / "row.plots.csv")
    runner = CliRunner()
    r1 = runner.invoke(app, ["count", str(scene), "--out", str(tmp_path / "folder"), "-q"])
    r2 = runner.invoke(app, ["count", str(bag), "--out", str(tmp_path / "bag"), "-q"])
    assert r1.exit_code == 0 and r2.exit_code == 0, (r1.output, r2.output)
    names = dict(zip(sorted(x.stem for x in (tmp_path / "bag" / "frames" / "left").iterdir()),
                     ["frame_0000", "frame_0001"]))
    for table in ("stalks.csv", "frames.csv", "row_stalks.csv", "plots.csv"):
        a = pd.read_csv(tmp_path / "folder" / table)
        b = pd.read_csv(tmp_path / "bag" / table)
        for col in ("frame", "frames"):
            if col in b.columns:
                b[col] = b[col].astype(str).replace(names, regex=True)
        pd.testing.assert_frame_equal(a, b, check_dtype=False)


def _tf_disparity_bag(path: Path, fr: list[StereoFrame], base: float = 10.0) -> Path:
    """An mcap bag of ``fr`` with /tf positions (0.3 m a frame) and DisparityImages of ``base + i`` px."""
    from phenocli.bags import writer as wr
    out = wr._Out(path, "mcap")
    T = out.ts.types
    try:
        for i, f in enumerate(fr):
            tr = T["geometry_msgs/msg/TransformStamped"](
                header=out.header(f.stamp_ns, "odom"), child_frame_id="base_link",
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.3 * i, z=0.0),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
            out.write("/tf", T["tf2_msgs/msg/TFMessage"](transforms=[tr]), f.stamp_ns)
            for side, img in (("left", f.left), ("right", f.right)):
                out.write(f"/stereo/{side}/image_rect_color", wr.image_message(out, img, "bgr8", f.stamp_ns, side),
                          f.stamp_ns)
            d = np.full((H, W), base + i, np.float32)
            d[0, 0] = np.nan
            dimg = wr.image_message(out, np.zeros((H, W, 3), np.uint8), "bgr8", f.stamp_ns, "left")
            dimg.encoding, dimg.step, dimg.data = "32FC1", W * 4, d.view(np.uint8).ravel().copy()
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            msg = T["stereo_msgs/msg/DisparityImage"](header=out.header(f.stamp_ns, "left"), image=dimg, f=FX, t=B,
                                                      valid_window=roi, min_disparity=1.0, max_disparity=64.0,
                                                      delta_d=0.125)
            out.write("/stereo/disparity", msg, f.stamp_ns)
    finally:
        out.close()
    return path


def test_tf_positions_and_disparity_images_from_a_ros2_bag(tmp_path):
    """/tf (odom -> base_link) gives the positions, a DisparityImage the disparity/ files."""
    fr = frames(3)
    _tf_disparity_bag(tmp_path / "r2", fr)
    res = extract(tmp_path / "r2", tmp_path / "out", ExtractOptions(calib=None))
    assert res.position_source == "tf" and res.disparities == 3
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    assert np.allclose(table["position_m"], [0.0, 0.3, 0.6], atol=1e-6)
    d = np.load(tmp_path / "out" / "disparity" / f"{frame_name(fr[2].stamp_ns)}.npy")
    assert np.isnan(d[0, 0]) and np.all(d.ravel()[1:] == 12.0)


def test_unknown_message_type_is_one_line(tmp_path):
    """A custom type the bag defines decodes; one nobody defines is a one-line error; a topic of
    another type named as a camera is refused naming its type."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("uint8[] blob", "my_msgs/msg/Blob"))
    with Writer(tmp_path / "custom", version=8) as w:
        c = w.add_connection("/left/image_raw", "my_msgs/msg/Blob", typestore=ts)
        w.write(c, T0, ts.serialize_cdr(ts.types["my_msgs/msg/Blob"](blob=np.zeros(4, np.uint8)), "my_msgs/msg/Blob"))
    from phenocli.bags.reader import Message
    with Bag(tmp_path / "custom") as bag:
        m = next(bag.messages())
        assert list(bag.decode(m).blob) == [0, 0, 0, 0]        # from the bag's own definition
        with pytest.raises(PhenoError, match="topic /left/image_raw: unknown message type my_msgs/msg/Nope"):
            bag.decode(Message(m.topic, "my_msgs/msg/Nope", m.log_ns, m.raw))
    with pytest.raises(PhenoError, match="is my_msgs/msg/Blob, not sensor_msgs/Image"):
        extract(tmp_path / "custom", tmp_path / "out", ExtractOptions(left="/left/image_raw", right="/left/image_raw"))


# --------------------------------------------------------------------------------------------
# regressions from the review of the bag reader

def _write(path: Path, storage: str, items) -> Path:
    """items: (topic, kind, payload, stamp_ns) with kind image (BGR array) / camera_info (dict)."""
    from phenocli.bags import writer as wr
    out = wr._Out(path, storage)
    try:
        for topic, kind, payload, stamp, *enc in items:
            if kind == "image":
                msg = wr.image_message(out, payload, enc[0] if enc else "bgr8", stamp, "cam")
            else:
                msg = wr.camera_info_message(out, payload, stamp, "cam")
            out.write(topic, msg, stamp)
    finally:
        out.close()
    return path


def test_disparity_before_or_after_its_pair_is_written(tmp_path):
    from phenocli.bags import writer as wr
    fr = frames(2)
    out = wr._Out(tmp_path / "d2", "mcap")
    T = out.ts.types
    try:
        for i, f in enumerate(fr):
            dimg = wr.image_message(out, np.zeros((H, W, 3), np.uint8), "bgr8", f.stamp_ns, "left")
            d = np.full((H, W), 5.0 + i, np.float32)
            dimg.encoding, dimg.step, dimg.data = "32FC1", W * 4, d.view(np.uint8).ravel().copy()
            roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
            disp = T["stereo_msgs/msg/DisparityImage"](header=out.header(f.stamp_ns, "l"), image=dimg, f=FX, t=B,
                                                       valid_window=roi, min_disparity=1.0, max_disparity=64.0,
                                                       delta_d=0.125)
            if i == 0:                       # disparity first
                out.write("/stereo/disparity", disp, f.stamp_ns)
            for side, img in (("left", f.left), ("right", f.right)):
                out.write(f"/stereo/{side}/image_raw", wr.image_message(out, img, "bgr8", f.stamp_ns, side), f.stamp_ns)
            if i == 1:                       # disparity after the pair
                out.write("/stereo/disparity", disp, f.stamp_ns + 50_000_000)
    finally:
        out.close()
    res = extract(tmp_path / "d2", tmp_path / "out", ExtractOptions())
    assert res.disparities == 2
    for i, f in enumerate(fr):
        assert np.all(np.load(tmp_path / "out" / "disparity" / f"{frame_name(f.stamp_ns)}.npy") == 5.0 + i)


def test_uncalibrated_camera_info_is_a_note_and_a_batch_goes_on(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    fr = frames(2)
    zero = dict(cameras()[0], width=0, height=0)
    items = [("/cam/left/camera_info", "info", zero, T0), ("/cam/right/camera_info", "info", zero, T0)]
    items += [(f"/cam/{s}/image_raw", "image", getattr(f, s), f.stamp_ns) for f in fr for s in ("left", "right")]
    _write(drives / "a_uncalibrated.bag", "ros1", items)
    write_stereo_bag(drives / "b_good.bag", fr, storage="ros1", cameras=cameras())
    res = extract(drives / "a_uncalibrated.bag", tmp_path / "x", ExtractOptions())
    assert res.frames == 2 and "no usable CameraInfo (left image size 0x0" in " ".join(res.notes)
    r = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 1, r.output
    assert len(list((tmp_path / "out" / "b_good" / "disparity").glob("*.npy"))) == 2
    bad = pd.read_csv(tmp_path / "out" / "failures.csv")
    assert bad["source"].tolist() == [str(drives / "a_uncalibrated.bag")] and "--calib" in bad["problem"][0]
    # detecting needs no calibration: the bag's frames are taken as they are
    r = CliRunner().invoke(app, ["detect", str(drives / "a_uncalibrated.bag"), "--out", str(tmp_path / "det"), "-q"])
    assert r.exit_code == 0, r.output
    run = json.loads((tmp_path / "det" / "run.json").read_text())
    assert run["calibration"]["form"] == "none" and run["inputs"]["frames"] == 2


def test_damage_in_a_batch_is_recorded_and_a_clean_rerun_clears_it(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    p, fr = _ros1_bag(tmp_path)
    cut = cut_copy(p, drives / "cut.bag")
    write_stereo_bag(drives / "good.bag", frames(2), storage="ros1", cameras=cameras())
    r = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 1
    bad = pd.read_csv(tmp_path / "out" / "failures.csv")
    assert bad["source"].tolist() == [str(cut)] and "cut short" in bad["problem"][0]
    # the bag's own run folder records it too
    own = pd.read_csv(tmp_path / "out" / "cut" / "failures.csv", keep_default_na=False)
    assert own[["stage", "file"]].values.tolist() == [["extract", str(cut)]] and "cut short" in own["problem"][0]
    cut.unlink()
    r = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 0 and not (tmp_path / "out" / "failures.csv").exists()


def test_one_damaged_bag_is_recorded_in_its_failures_and_run_json(tmp_path):
    p, fr = _ros1_bag(tmp_path)
    cut = cut_copy(p, tmp_path / "cut.bag")
    out = tmp_path / "out"
    r = CliRunner().invoke(app, ["disparity", str(cut), "--out", str(out), "-q"])
    assert r.exit_code == 1, r.output
    bad = pd.read_csv(out / "failures.csv", keep_default_na=False)
    assert bad[["frame", "stage", "file"]].values.tolist() == [["", "extract", str(cut)]]
    assert bad["problem"][0].startswith("damaged or cut short at byte")
    assert bad["problem"][0].endswith("frame(s) extracted were processed")
    assert "0 frame(s) failed, 0 input(s) skipped, 1 damaged source(s)" in r.output
    run = json.loads((out / "run.json").read_text())
    assert (run["result"]["skipped_inputs"], run["result"]["source_problems"]) == (0, 1)
    assert any(w.startswith(f"{cut}: damaged or cut short") for w in run["result"]["warnings"])
    assert len(list((out / "disparity").glob("*.npy"))) >= 1
    # a window after what can be read of it names the damage
    with pytest.raises(PhenoError, match=r"--start 100 s is at or after the end of what can be read of the bag "
                                         r"\([0-9.]+ s; it is damaged or cut short at byte"):
        extract(cut, tmp_path / "late", ExtractOptions(start_s=100.0))


def test_a_folder_of_bags_none_of_which_runs_is_bad_input(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    for name in ("a.bag", "b.bag"):
        _write(drives / name, "ros1", [("/cam/left/camera_info", "info", cameras()[0], T0)])   # no images
    r = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q", "--dry-run"])
    assert r.exit_code == 2 and r.output.count(": skipped: ") == 2, r.output
    r = CliRunner().invoke(app, ["disparity", str(drives), "--out", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 2, r.output
    assert "0 of 2 bag(s) processed" in r.output
    assert len(pd.read_csv(tmp_path / "out" / "failures.csv")) == 2


def test_out_keeps_only_this_runs_frames_and_refuses_another_bag(tmp_path):
    fr = frames(6)
    a = write_stereo_bag(tmp_path / "a.bag", fr, storage="ros1", cameras=cameras())
    b = write_stereo_bag(tmp_path / "b.bag", frames(2, seed=9), storage="ros1", cameras=cameras())
    extract(a, tmp_path / "out", ExtractOptions())
    res = extract(a, tmp_path / "out", ExtractOptions(every=3))
    assert sorted(x.stem for x in (tmp_path / "out" / "left").iterdir()) == [frame_name(fr[0].stamp_ns),
                                                                             frame_name(fr[3].stamp_ns)]
    assert res.frames == 2 and "removed 4 frame(s)" in " ".join(res.notes)
    with pytest.raises(PhenoError, match="holds frames extracted from another bag"):
        extract(b, tmp_path / "out", ExtractOptions())


def test_calib_replaces_the_camera_info_calibration_on_a_rerun(tmp_path):
    p = write_stereo_bag(tmp_path / "a.bag", frames(2), storage="ros1", cameras=cameras())
    extract(p, tmp_path / "out", ExtractOptions())
    own = tmp_path / "calib.yaml"
    own.write_text(f"fx: 800.0\nfy: 800.0\ncx: 31.5\ncy: 23.5\nbaseline_m: 0.2\nimage_width: {W}\nimage_height: {H}\n")
    extract(p, tmp_path / "out", ExtractOptions(calib=own))
    assert sorted(x.name for x in (tmp_path / "out" / "calibration").iterdir()) == ["calib.yaml"]
    cal = load_calibration(tmp_path / "out" / "calibration")
    assert cal.fx == 800.0 and cal.baseline_m == 0.2


def test_frames_past_the_track_get_no_position(tmp_path):
    fr = frames(8, period_ns=1_000_000_000)
    odo = [(f.stamp_ns, 0.25 * i, 0.0) for i, f in enumerate(fr[:5])]     # odometry stops at frame 4
    p = write_stereo_bag(tmp_path / "a.bag", fr, storage="ros1", cameras=cameras(), odometry=odo)
    res = extract(p, tmp_path / "out", ExtractOptions())
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    assert table["frame"].tolist() == [frame_name(f.stamp_ns) for f in fr[:6]]   # one interval's grace
    assert not table["stationary"].any() and "outside the odometry track" in " ".join(res.notes)


@pytest.mark.parametrize("camera_clock", ["never ran", "from power-on", "30 s behind"])
def test_a_camera_clock_of_its_own_gives_positions_at_the_record_times(tmp_path, camera_clock):
    # The recorder stamps images and odometry alike; the camera's headers are 0, seconds since
    # power-on, or a computer's clock 30 s behind the robot's.
    fr = frames(12)
    for i, f in enumerate(fr):
        f.header_ns = {"never ran": 0, "from power-on": 3_000_000_000 + i * 500_000_000,
                       "30 s behind": f.stamp_ns - 30_000_000_000}[camera_clock]
    odo = [(f.stamp_ns, 0.25 * i, 0.0) for i, f in enumerate(fr)]
    p = write_stereo_bag(tmp_path / "a.bag", fr, cameras=cameras(), odometry=odo, right_delay_ns=2_000_000)
    res = extract(p, tmp_path / "out", ExtractOptions())
    assert (res.frames, res.position_clock) == (12, "record")
    assert "positions are read at the bag's record times" in " ".join(res.notes)
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    np.testing.assert_allclose(table["position_m"], 0.25 * np.arange(12), atol=1e-6)
    assert not table["stationary"].any()
    for name, f in zip(table["frame"], fr):          # in the order recorded, each with its own pixels
        assert np.array_equal(read_png(tmp_path / "out" / "left" / f"{name}.png"), f.left)
    assert json.loads((tmp_path / "out" / "extract.json").read_text())["result"]["position_clock"] == "record"
    # --min-travel-m reads the same clock: 0.4 m keeps every other frame
    thin = extract(p, tmp_path / "thin", ExtractOptions(min_travel_m=0.4))
    assert thin.frames == 6
    np.testing.assert_allclose(pd.read_csv(tmp_path / "thin" / "frames.csv")["position_m"], 0.5 * np.arange(6),
                               atol=1e-6)
    # a window late in the bag reads the same clock, so its frames keep their positions
    late = extract(p, tmp_path / "late", ExtractOptions(start_s=3.9))
    assert (late.frames, late.position_clock) == (4, "record")
    np.testing.assert_allclose(pd.read_csv(tmp_path / "late" / "frames.csv")["position_m"], 0.25 * np.arange(8, 12),
                               atol=1e-6)


def test_a_camera_clock_that_never_ran_with_a_track_that_starts_late(tmp_path):
    fr = frames(40, period_ns=100_000_000)
    for f in fr:
        f.header_ns = 0
    odo = [(f.stamp_ns, 0.05 * i, 0.0) for i, f in enumerate(fr) if i >= 30]   # odometry from 3 s in
    p = write_stereo_bag(tmp_path / "a.bag", fr, cameras=cameras(), odometry=odo)
    res = extract(p, tmp_path / "out", ExtractOptions())
    assert res.position_clock == "record"
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    np.testing.assert_allclose(table["position_m"], 0.05 * np.arange(29, 40) - 1.5, atol=1e-6)  # one interval's grace


def test_an_extraction_by_an_earlier_extractor_is_read_again_not_replayed(tmp_path):
    # Made before positions could be read at record times: its frames.csv is empty for this bag.
    fr = frames(6)
    for f in fr:
        f.header_ns = 0
    p = write_stereo_bag(tmp_path / "a.bag", fr, cameras=cameras(),
                         odometry=[(f.stamp_ns, 0.25 * i, 0.0) for i, f in enumerate(fr)])
    extract(p, tmp_path / "out", ExtractOptions())
    record = tmp_path / "out" / "extract.json"
    old = json.loads(record.read_text())
    del old["fingerprint"]["extraction"]
    old["result"]["position_clock"] = "none"
    record.write_text(json.dumps(old))
    pd.DataFrame({"frame": [], "stamp_ns": [], "position_m": [], "stationary": []}).to_csv(
        tmp_path / "out" / "frames.csv", index=False)
    again = extract(p, tmp_path / "out", ExtractOptions())
    assert "unchanged since the last extraction" not in " ".join(again.notes)
    assert again.position_clock == "record" and len(pd.read_csv(tmp_path / "out" / "frames.csv")) == 6
    assert "unchanged since the last extraction" in " ".join(extract(p, tmp_path / "out", ExtractOptions()).notes)


@pytest.mark.parametrize("track_from_frame", [0, 7])
def test_header_stamps_stay_the_clock_through_transport_latency(tmp_path, track_from_frame):
    # Images logged 0.2 s after they were taken: the header says when, and the robot, at 0.5 m/s, was
    # 0.1 m short of where it was at the record time. A track that starts late changes nothing.
    fr = frames(12)
    for f in fr:
        f.header_ns = f.stamp_ns - 200_000_000
    fr[5].header_ns = fr[4].header_ns                     # and a driver that sent one stamp twice
    odo = [(f.stamp_ns, 0.25 * i, 0.0) for i, f in enumerate(fr) if i >= track_from_frame]
    p = write_stereo_bag(tmp_path / "a.bag", fr, cameras=cameras(), odometry=odo)
    res = extract(p, tmp_path / "out", ExtractOptions())
    assert res.position_clock == "header" and "record times" not in " ".join(res.notes)
    table = pd.read_csv(tmp_path / "out" / "frames.csv").set_index("frame")
    for i, f in enumerate(fr):
        if i != 5 and i >= track_from_frame:
            along = 0.25 * (i - track_from_frame) - 0.1        # the path is measured from its first sample
            assert abs(table.loc[frame_name(f.header_ns), "position_m"] - along) < 1e-6


def test_repeated_stamps_do_not_merge_frames(tmp_path):
    fr = frames(3)
    items = [(f"/cam/{s}/image_raw", "image", getattr(f, s), T0) for f in fr for s in ("left", "right")]
    _write(tmp_path / "z.bag", "ros1", items)
    res = extract(tmp_path / "z.bag", tmp_path / "out", ExtractOptions())
    assert (res.pairs, res.written) == (3, 3) and "header stamps repeat" in " ".join(res.notes)
    assert len(list((tmp_path / "out" / "left").iterdir())) == 3


def test_compressed_rgb_payload_comes_out_bgr(tmp_path):
    from phenocli.bags import writer as wr
    f = frames(1)[0]
    out = wr._Out(tmp_path / "c.bag", "ros1")
    try:
        for side in ("left", "right"):
            msg = wr.image_message(out, getattr(f, side)[..., ::-1].copy(), "png", f.stamp_ns, side)
            msg.format = "rgb8; png compressed rgb8"
            out.write(f"/cam/{side}/image_raw/compressed", msg, f.stamp_ns)
    finally:
        out.close()
    extract(tmp_path / "c.bag", tmp_path / "out", ExtractOptions())
    assert np.array_equal(read_png(tmp_path / "out" / "left" / f"{frame_name(f.stamp_ns)}.png"), f.left)


def test_dry_run_on_a_bag_writes_nothing_and_tolerance_reaches_pipelines(tmp_path):
    p = write_stereo_bag(tmp_path / "a.bag", frames(2), storage="ros1", cameras=cameras(), right_delay_ns=15_000_000)
    r = CliRunner().invoke(app, ["disparity", str(p), "--out", str(tmp_path / "dry"), "--dry-run"])
    assert r.exit_code == 0 and "would extract" in r.output and not (tmp_path / "dry").exists()
    r = CliRunner().invoke(app, ["disparity", str(p), "--out", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 2 and "no stereo pairs extracted" in r.output
    r = CliRunner().invoke(app, ["disparity", str(p), "--out", str(tmp_path / "o2"), "-q", "--tolerance", "0.02"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "o2" / "disparity").glob("*.npy"))) == 2


def test_damage_before_any_image_is_named(tmp_path):
    p, _ = _ros1_bag(tmp_path)
    cut = tmp_path / "early.bag"
    cut.write_bytes(p.read_bytes()[:400])
    with pytest.raises(PhenoError, match="damaged or cut short at byte .*before any image message"):
        extract(cut, tmp_path / "out", ExtractOptions())


def test_images_of_rectified_topics_are_not_rectified_again(tmp_path):
    # CameraInfo gives the raw camera (distortion, a rectifying rotation); image_rect topics are
    # rectified already: the calibration written is the rectified camera, with P's focal length and baseline
    th = 0.02
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    K = np.array([[470.0, 0, 31.5], [0, 470.0, 23.5], [0, 0, 1]])
    P_l = np.array([[480.0, 0, 32.0, 0], [0, 480.0, 24.0, 0], [0, 0, 1, 0]])
    P_r = P_l.copy()
    P_r[0, 3] = -480.0 * 0.1
    info = lambda P: {"width": W, "height": H, "K": K, "D": [-0.2, 0.05, 0, 0, 0], "R": R, "P": P}
    img = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    items = [("/cam/left/camera_info", "info", info(P_l), T0), ("/cam/right/camera_info", "info", info(P_r), T0),
             ("/cam/left/image_rect_color", "image", img, T0), ("/cam/right/image_rect_color", "image", img, T0)]
    res = extract(_write(tmp_path / "rect", "mcap", items), tmp_path / "out", ExtractOptions())
    assert any("rectified topics" in n for n in res.notes)
    cal = load_calibration(tmp_path / "out" / "calibration")
    assert not cal.needs_rectification
    assert cal.fx == pytest.approx(480.0) and cal.baseline_m == pytest.approx(0.1)
    left, _ = cal.rectify(img, img)
    assert np.array_equal(left, img)


# --------------------------------------------------------------------------------------------
# what field recordings do: bad side-channel messages, tf chains, transports, split files

class _RawOut:
    """A bag writer that can also write a message's bytes as given (a message cut short)."""

    def __init__(self, path: Path, storage: str):
        from phenocli.bags import writer as wr
        self.wr, self.out = wr, wr._Out(path, storage)
        self.T = self.out.ts.types

    def write_raw(self, topic, msgtype, data, stamp):
        if topic not in self.out.conns:
            self.out.conns[topic] = self.out.w.add_connection(topic, msgtype, typestore=self.out.ts)
        self.out.w.write(self.out.conns[topic], int(stamp), data)

    def pair(self, i, stamp, prefix="/stereo/{}/image_rect_color"):
        img = np.full((H, W, 3), 20 * i, np.uint8)
        img[:, i::7] = 200
        for side in ("left", "right"):
            self.out.write(prefix.format(side), self.wr.image_message(self.out, img, "bgr8", stamp, side), stamp)

    def infos(self, stamp):
        cl, cr = cameras()
        for side, c in (("left", cl), ("right", cr)):
            self.out.write(f"/stereo/{side}/camera_info", self.wr.camera_info_message(self.out, c, stamp, side), stamp)


def test_a_corrupt_odometry_message_is_skipped_with_a_note(tmp_path):
    b = _RawOut(tmp_path / "drive.bag", "ros1")
    b.infos(T0)
    for i in range(6):
        t = T0 + i * 100_000_000
        m = b.wr.odometry_message(b.out, t, 0.1 * i, 0.0)
        if i == 3:   # cut short on the wire
            b.write_raw("/odom", m.__msgtype__, b.out.ts.serialize_ros1(m, m.__msgtype__)[:20], t)
        else:
            b.out.write("/odom", m, t)
        b.pair(i, t)
    b.out.close()
    res = extract(tmp_path / "drive.bag", tmp_path / "out", ExtractOptions())
    assert res.frames == 6 and res.position_source == "odometry"
    assert any("1 message(s) on /odom could not be decoded" in n for n in res.notes)
    table = pd.read_csv(tmp_path / "out" / "frames.csv")
    assert np.allclose(table["position_m"], [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], atol=1e-6)   # through the gap


def test_base_frame_reached_through_base_footprint(tmp_path):
    b = _RawOut(tmp_path / "tf", "mcap")
    T = b.T

    def edge(t, parent, child, x):
        return T["geometry_msgs/msg/TransformStamped"](
            header=b.out.header(t, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0),
                                                       rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
    b.infos(T0)
    for i in range(5):
        t = T0 + i * 100_000_000
        b.out.write("/tf", T["tf2_msgs/msg/TFMessage"](
            transforms=[edge(t, "odom", "base_footprint", 0.1 * i), edge(t, "base_footprint", "base_link", 0.5)]), t)
        b.pair(i, t)
    b.out.close()
    for frame in (None, "base_link"):      # base_link is the default: naming it changes nothing
        out = tmp_path / f"out_{frame}"
        res = extract(tmp_path / "tf", out, ExtractOptions(position="tf", base_frame=frame))
        assert res.frames == 5
        assert np.allclose(pd.read_csv(out / "frames.csv")["position_m"], [0.0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)
    with pytest.raises(PhenoError, match="no usable tf data \\(.*"):      # and says why when it cannot
        extract(tmp_path / "tf", tmp_path / "out_x", ExtractOptions(position="tf", base_frame="gripper"))


def test_transport_subtopics_of_rectified_images_are_rectified():
    from phenocli.bags.extract import _is_rectified_topic
    assert _is_rectified_topic("/stereo/left/image_rect_color/compressed")
    assert _is_rectified_topic("/stereo/left/image_rect/zstd")
    assert not _is_rectified_topic("/stereo/left/image_raw/compressed")
    assert not _is_rectified_topic("/stereo/left/compressed")


def test_topics_abbreviated_l_and_r_pair_with_each_other(tmp_path):
    from phenocli.bags.topics import _partner
    assert _partner("/cam_l/image_raw") == "/cam_r/image_raw" and _partner("/stereo/l/image") == "/stereo/r/image"
    assert _partner("/camera/image_l") == "/camera/image_l"      # a last part is a name, not a side
    items = [(f"/cam_{s[0]}/image_raw", "image", np.full((H, W, 3), 40 * i, np.uint8), T0 + i * 10**8)
             for i in range(3) for s in ("left", "right")]
    res = extract(_write(tmp_path / "lr2", "mcap", items), tmp_path / "out", ExtractOptions(position="none",
                                                                                           calib=None))
    assert (res.left_topic, res.right_topic) == ("/cam_l/image_raw", "/cam_r/image_raw") and res.frames == 3


def test_advertised_topics_with_no_message_are_not_chosen(tmp_path):
    b = _RawOut(tmp_path / "empty", "mcap")
    for side in ("left", "right"):     # advertised by the driver, never published on
        t = f"/stereo/{side}/image_rect_color"
        b.out.conns[t] = b.out.w.add_connection(t, "sensor_msgs/msg/Image", typestore=b.out.ts)
    b.infos(T0)
    for i in range(4):
        b.pair(i, T0 + i * 100_000_000, prefix="/stereo/{}/image_raw")
    b.out.close()
    res = extract(tmp_path / "empty", tmp_path / "out", ExtractOptions(position="none"))
    assert res.left_topic == "/stereo/left/image_raw" and res.frames == 4


def test_a_split_recording_cut_short_in_its_last_file_keeps_the_files_before(tmp_path):
    import yaml
    parts = []
    for k in range(2):
        d = tmp_path / f"part{k}"
        write_stereo_bag(d, frames(4, seed=k, period_ns=100_000_000)[:4] if k == 0 else
                         [StereoFrame(f.stamp_ns + 400_000_000, f.left, f.right)
                          for f in frames(4, seed=k, period_ns=100_000_000)], storage="mcap", cameras=cameras())
        parts.append(d)
    bag = tmp_path / "split"
    bag.mkdir()
    meta = yaml.safe_load((parts[0] / "metadata.yaml").read_text())
    names = ["split_0.mcap", "split_1.mcap"]
    for d, n in zip(parts, names):
        shutil.copy(d / f"{d.name}.mcap", bag / n)
    info = meta["rosbag2_bagfile_information"]
    info["relative_file_paths"] = names
    info["files"] = [dict(info["files"][0], path=n) for n in names]
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    assert extract(bag, tmp_path / "whole", ExtractOptions(position="none")).frames == 8
    last = bag / names[1]
    data = last.read_bytes()
    last.write_bytes(data[: len(data) * 2 // 3])      # the recorder lost power
    res = extract(bag, tmp_path / "out", ExtractOptions(position="none"))
    assert 4 <= res.frames < 8 and "split_1.mcap" in res.damage
    for f in frames(4, seed=0, period_ns=100_000_000):    # the first file's frames, to the pixel
        assert np.array_equal(read_png(tmp_path / "out" / "left" / f"{frame_name(f.stamp_ns)}.png"), f.left)


def test_a_float_compressed_depth_is_refused_not_rounded():
    import struct
    from types import SimpleNamespace

    from phenocli.bags.extract import image_bytes
    from phenocli.bags.images import ImageDecodeError
    inv = np.full((4, 4), 1000, np.uint16)
    payload = struct.pack("<iff", 0, 100.0, -10.0) + cv2.imencode(".png", inv)[1].tobytes()
    msg = SimpleNamespace(format="32FC1; compressedDepth png", data=np.frombuffer(payload, np.uint8))
    with pytest.raises(ImageDecodeError, match="float depth image"):
        image_bytes(msg, "sensor_msgs/msg/CompressedImage", "png")


def test_camera_info_of_zeros_before_the_calibration_loads_is_passed_over(tmp_path):
    cl, cr = cameras()
    zeros = dict(cl, K=[0.0] * 9, P=[0.0] * 12)
    img = np.random.default_rng(3).integers(0, 255, (H, W, 3), dtype=np.uint8)
    items = [("/stereo/left/camera_info", "info", zeros, T0), ("/stereo/right/camera_info", "info", zeros, T0),
             ("/stereo/left/camera_info", "info", cl, T0 + 10**8), ("/stereo/right/camera_info", "info", cr, T0 + 10**8)]
    items += [(f"/stereo/{s}/image_rect_color", "image", img, T0 + 2 * 10**8) for s in ("left", "right")]
    res = extract(_write(tmp_path / "late", "mcap", items), tmp_path / "out", ExtractOptions(position="none"))
    assert res.frames == 1 and res.calibration == "CameraInfo"
    cal = load_calibration(tmp_path / "out" / "calibration")
    assert cal.fx == pytest.approx(FX) and cal.baseline_m == pytest.approx(B)


def test_camera_info_without_a_baseline_is_no_stereo_calibration(tmp_path):
    cl, _ = cameras()
    img = np.random.default_rng(4).integers(0, 255, (H, W, 3), dtype=np.uint8)
    items = [("/stereo/left/camera_info", "info", cl, T0), ("/stereo/right/camera_info", "info", cl, T0)]
    items += [(f"/stereo/{s}/image_rect_color", "image", img, T0) for s in ("left", "right")]
    res = extract(_write(tmp_path / "mono", "mcap", items), tmp_path / "out", ExtractOptions(position="none"))
    assert res.frames == 1 and res.calibration != "CameraInfo"
    assert "no usable CameraInfo (right P has no baseline" in " ".join(res.notes)


def test_a_rerun_on_an_unchanged_bag_does_not_read_it_again(tmp_path, monkeypatch):
    from phenocli.bags import extract as ex
    fr = frames(4)
    odo = [(f.stamp_ns, 0.1 * i, 0.0) for i, f in enumerate(fr)]
    p = write_stereo_bag(tmp_path / "a.bag", fr, storage="ros1", cameras=cameras(), odometry=odo)
    first = extract(p, tmp_path / "out", ExtractOptions())
    opened = []
    real = ex.Bag

    class Counting(real):
        def __init__(self, *a, **k):
            opened.append(1)
            super().__init__(*a, **k)
    monkeypatch.setattr(ex, "Bag", Counting)
    again = extract(p, tmp_path / "out", ExtractOptions(progress=True))
    assert opened == [] and (again.frames, again.written, again.existing) == (4, 0, 4)
    assert (again.position_source, again.calibration, again.left_topic) == \
        (first.position_source, first.calibration, first.left_topic)
    assert any("not read again" in n for n in again.notes)
    # anything it read that changed, or a frame gone, and the bag is read again
    (tmp_path / "out" / "left" / f"{frame_name(fr[1].stamp_ns)}.png").unlink()
    assert extract(p, tmp_path / "out", ExtractOptions()).written == 1 and len(opened) == 1
    assert extract(p, tmp_path / "out", ExtractOptions(every=2)).frames == 2 and len(opened) == 2
    p.unlink()
    write_stereo_bag(p, frames(3, seed=4), storage="ros1", cameras=cameras())      # the drive recorded again
    assert extract(p, tmp_path / "out", ExtractOptions(every=2)).frames == 2 and len(opened) == 3
    (tmp_path / "plots.csv").write_text("plot_id,start_m,end_m\nP1,0,1\n")           # plots added beside it
    extract(p, tmp_path / "out", ExtractOptions(every=2))
    assert len(opened) == 4 and (tmp_path / "out" / "plots.csv").is_file()


def test_damage_met_only_by_the_positions_pass_is_reported(tmp_path, monkeypatch):
    """An indexed bag is read one topic at a time; damage in a stretch only the odometry pass reads
    (simulated: that pass stops half-way and sets the damage) is a note, not lost."""
    fr = frames(6)
    odo = [(f.stamp_ns, 0.1 * i, 0.0) for i, f in enumerate(fr)]
    p = write_stereo_bag(tmp_path / "m", fr, storage="mcap", cameras=cameras(), odometry=odo)
    real = Bag.messages

    def messages(self, topics=None, start_ns=None, end_ns=None):
        odometry_pass = topics is not None and list(topics) == ["/odom"]
        for k, m in enumerate(real(self, topics, start_ns, end_ns)):
            if odometry_pass and k == 3:
                self.damage = "damaged storage (simulated)"
                return
            yield m

    monkeypatch.setattr(Bag, "messages", messages)
    res = extract(p, tmp_path / "out", ExtractOptions(position="odometry"))
    assert res.frames == len(fr) and res.damage is None
    assert "odometry: reading /odom stopped, damaged storage (simulated): positions after it are missing" in res.notes


def test_a_bag_is_not_extracted_into_a_folder_a_run_did_not_make(tmp_path):
    p = write_stereo_bag(tmp_path / "a.bag", frames(2), storage="ros1", cameras=cameras())
    other = tmp_path / "day2"
    other.mkdir()
    (other / "frames.csv").write_text("frame,position_m\nx,0\n")
    r = CliRunner().invoke(app, ["disparity", str(p), "--out", str(other), "-q"])
    assert r.exit_code == 2 and f"{other / 'frames.csv'}: not written by a phenocli run" in r.output
    assert sorted(x.name for x in other.iterdir()) == ["frames.csv"]          # nothing extracted into it


# regressions from the review of stems on bags (shared with stereo extraction)

def test_other_topics_or_a_rewritten_bag_under_the_same_stamps_replace_the_frames(tmp_path):
    fr, other = frames(3, seed=1), frames(3, seed=2)          # same stamps, other pixels
    bag = tmp_path / "d.bag"
    write_stereo_bag(bag, fr, cameras=cameras())
    out = tmp_path / "out"
    assert extract(bag, out, ExtractOptions()).written == 3
    write_stereo_bag(tmp_path / "again.bag", other, cameras=cameras()).replace(bag)   # the same bag written again
    res = extract(bag, out, ExtractOptions())
    assert (res.written, res.existing) == (3, 0)
    for f in other:
        assert np.array_equal(read_png(out / "left" / f"{frame_name(f.stamp_ns)}.png"), f.left)
        assert np.array_equal(read_png(out / "right" / f"{frame_name(f.stamp_ns)}.png"), f.right)
    bag.touch()                                                # read again, nothing to rewrite
    res = extract(bag, out, ExtractOptions())
    assert (res.written, res.existing) == (0, 3)


def test_a_ros2_bag_folder_named_like_a_ros1_bag_opens(tmp_path):
    fr = frames(2)
    p = write_stereo_bag(tmp_path / "night.bag", fr, storage="mcap", cameras=cameras())
    assert p.is_dir()
    with Bag(p) as b:
        assert b.info.kind == "ros2" and b.info.topics["/stereo/left/image_rect_color"].count == 2
    assert extract(p, tmp_path / "out", ExtractOptions()).frames == 2


def test_negative_start_and_end_are_refused():
    assert any("--start must be >= 0" in e for e in ExtractOptions(start_s=-1.0).check())
    assert any("--end must be > 0" in e for e in ExtractOptions(end_s=0.0).check())


def test_a_bag_written_again_replaces_its_disparity_with_its_images(tmp_path):
    fr = frames(3, seed=1)
    _tf_disparity_bag(tmp_path / "r2", fr, base=10.0)
    out = tmp_path / "out"
    extract(tmp_path / "r2", out, ExtractOptions(calib=None))
    shutil.rmtree(tmp_path / "r2")
    _tf_disparity_bag(tmp_path / "r2", frames(3, seed=2), base=20.0)     # same stamps, new pixels and disparity
    res = extract(tmp_path / "r2", out, ExtractOptions(calib=None))
    assert (res.written, res.disparities) == (3, 3)
    for i, f in enumerate(fr):
        d = np.load(out / "disparity" / f"{frame_name(f.stamp_ns)}.npy")
        assert np.all(d.ravel()[1:] == 20.0 + i)


def test_a_rerun_decodes_only_the_messages_that_changed(tmp_path, monkeypatch):
    from phenocli.bags import extract as ex
    fr = frames(4, seed=1)
    bag = tmp_path / "d.bag"
    write_stereo_bag(bag, fr, cameras=cameras())
    out = tmp_path / "out"
    extract(bag, out, ExtractOptions())
    changed = fr[:2] + [StereoFrame(fr[2].stamp_ns, fr[2].right, fr[2].left)] + fr[3:]   # one pair differs
    write_stereo_bag(tmp_path / "again.bag", changed, cameras=cameras()).replace(bag)
    encoded = []
    real = ex.image_bytes
    monkeypatch.setattr(ex, "image_bytes", lambda *a, **k: encoded.append(1) or real(*a, **k))
    res = extract(bag, out, ExtractOptions())
    assert (res.written, res.existing, len(encoded)) == (1, 3, 2)        # the changed pair's two images only
    name = frame_name(fr[2].stamp_ns)
    assert np.array_equal(read_png(out / "left" / f"{name}.png"), fr[2].right)


def test_stereo_and_camera_extractions_do_not_share_an_out(tmp_path):
    bag = write_stereo_bag(tmp_path / "d.bag", frames(2), cameras=cameras())
    out = tmp_path / "out"
    extract(bag, out, ExtractOptions())
    r = CliRunner().invoke(app, ["extract", str(bag), "--out", str(out), "--camera", "-q"])
    assert r.exit_code == 2 and "holds a stereo extraction" in r.output and r.output.count("\n") == 1, r.output
    r = CliRunner().invoke(app, ["extract", str(bag), "--out", str(tmp_path / "cam"), "--camera", "-q"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["extract", str(bag), "--out", str(tmp_path / "cam"), "-q"])
    assert r.exit_code == 2 and "holds a camera (--camera) extraction" in r.output, r.output


def _extracted(tmp_path: Path, n: int) -> tuple[Path, Path]:
    """(bag, OUT) of an n-frame stereo bag extracted once."""
    bag = write_stereo_bag(tmp_path / "d.bag", frames(n), cameras=cameras())
    extract(bag, tmp_path / "out", ExtractOptions())
    return bag, tmp_path / "out"


def test_a_leftover_temporary_file_does_not_stop_reuse(tmp_path):
    bag, out = _extracted(tmp_path, 2)
    (out / "left" / ".x.png.abc.tmp").write_bytes(b"half")        # a killed run's
    assert any("not read again" in n for n in extract(bag, out, ExtractOptions()).notes)


def test_dry_run_on_a_folder_of_bags_checks_the_out(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    write_stereo_bag(drives / "a.bag", frames(1), cameras=cameras())
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "failures.csv").write_text("frame,problem\nx,y\n")
    r = CliRunner().invoke(app, ["count", str(drives), "--out", str(tmp_path / "o"), "--dry-run"])
    assert r.exit_code == 2 and "is not the failures.csv of a batch" in r.output, r.output
    (tmp_path / "f").write_text("a file")
    r = CliRunner().invoke(app, ["count", str(drives), "--out", str(tmp_path / "f"), "--dry-run"])
    assert r.exit_code == 2 and "--out exists and is not a folder" in r.output, r.output


def test_frame_folders_beside_bags_are_named_as_not_run(tmp_path):
    drives = tmp_path / "drives"
    (drives / "row_7" / "left").mkdir(parents=True)
    (drives / "row_7" / "right").mkdir()
    write_stereo_bag(drives / "a.bag", frames(1), cameras=cameras())
    r = CliRunner().invoke(app, ["count", str(drives), "--out", str(tmp_path / "o"), "--dry-run"])
    assert r.exit_code == 0, r.output
    assert "1 frame folder(s) beside the bags" in r.output and "(e.g. row_7)" in r.output
    assert f"bag {drives / 'a.bag'}" in r.output


def test_one_bag_into_a_batch_out_is_refused_in_a_dry_run_too(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    write_stereo_bag(drives / "a.bag", frames(1), cameras=cameras())
    write_stereo_bag(drives / "b.bag", frames(1, seed=1), cameras=cameras())
    out = tmp_path / "o"
    assert CliRunner().invoke(app, ["disparity", str(drives), "--out", str(out), "-q"]).exit_code == 0
    for dry in ([], ["--dry-run"]):
        r = CliRunner().invoke(app, ["disparity", str(drives / "a.bag"), "--out", str(out), "-q", *dry])
        assert r.exit_code == 2 and "holds a batch's runs" in r.output, r.output
    assert not (out / "frames").exists()


def test_a_stray_frame_of_any_readable_extension_is_removed_with_the_unselected(tmp_path):
    bag, out = _extracted(tmp_path, 4)
    for side in ("left", "right"):
        shutil.copy(next((out / side).glob("*.png")), out / side / "1600000000_000000000.jpeg")
    (out / "left" / "notes.txt").write_text("kept")
    res = extract(bag, out, ExtractOptions(every=2))
    assert res.frames == 2 and sorted(p.stem for p in (out / "left").glob("*.*") if p.suffix != ".txt") == \
        sorted(p.stem for p in (out / "right").iterdir()) and len(list((out / "right").iterdir())) == 2
    assert (out / "left" / "notes.txt").read_text() == "kept"


def test_a_hand_edited_extract_json_is_not_trusted_rather_than_a_crash(tmp_path):
    bag, out = _extracted(tmp_path, 2)
    prov = json.loads((out / "extract.json").read_text())
    prov["options"] = None
    (out / "extract.json").write_text(json.dumps(prov))
    res = extract(bag, out, ExtractOptions())
    assert res.frames == 2 and not any("not read again" in n for n in res.notes)


def test_a_dry_run_on_bags_exits_as_the_run_would_for_what_opening_them_tells(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    write_stereo_bag(drives / "good.bag", frames(2), storage="ros1", cameras=cameras())
    full = write_stereo_bag(tmp_path / "full.bag", frames(6, seed=1), storage="ros1", cameras=cameras())
    cut_copy(full, drives / "cut.bag")
    bare = write_stereo_bag(tmp_path / "bare.bag", frames(2), storage="ros1")       # no CameraInfo

    def both(*args):
        dry = CliRunner().invoke(app, [*map(str, args), "-q", "--dry-run"])
        real = CliRunner().invoke(app, [*map(str, args), "-q"])
        return dry, real

    # a damaged bag runs up to the damage, and the run says so with exit 1
    dry, real = both("disparity", drives / "cut.bag", "--out", tmp_path / "o1")
    assert dry.exit_code == real.exit_code == 1, (dry.output, real.output)
    assert "up to the damage: damaged or cut short" in dry.output
    # no CameraInfo and no --calib: a pipeline that reads depth cannot run it; detect can
    dry, real = both("disparity", bare, "--out", tmp_path / "o2")
    assert dry.exit_code == real.exit_code == 2, (dry.output, real.output)
    assert "no CameraInfo topic for both cameras: pass --calib" in dry.output
    assert CliRunner().invoke(app, ["detect", str(bare), "--out", str(tmp_path / "o3"), "--dry-run"]).exit_code == 0
    # options that no bag can satisfy
    dry, real = both("disparity", drives / "good.bag", "--out", tmp_path / "o4", "--start", "10", "--end", "5")
    assert dry.exit_code == real.exit_code == 2 and "--end must be after --start" in dry.output
    dry, real = both("disparity", drives / "good.bag", "--out", tmp_path / "o5", "--start", "100")
    assert dry.exit_code == real.exit_code == 2 and "at or after the end of the bag" in dry.output
    # a folder of bags, one of whose OUT folders holds someone else's report
    (tmp_path / "o6" / "good").mkdir(parents=True)
    (tmp_path / "o6" / "good" / "stalks.csv").write_text("a,b\n")
    dry, real = both("disparity", drives, "--out", tmp_path / "o6")
    assert dry.exit_code == real.exit_code == 1, (dry.output, real.output)
    assert f"bag {drives / 'good.bag'}: skipped" in dry.output


def test_a_bag_with_its_stereo_topics_swapped_stops_at_its_first_frame(tmp_path):
    import yaml
    from phenocli.synth import write_scene
    scene = tmp_path / "scene"
    write_scene(scene, frames=4, seed=3, width=320, height=240)
    cams = []
    for side in ("left", "right"):
        c = yaml.safe_load((scene / "calibration" / f"{side}.yaml").read_text())
        cams.append({"width": c["image_width"], "height": c["image_height"], "K": c["camera_matrix"]["data"],
                     "D": c["distortion_coefficients"]["data"], "R": c["rectification_matrix"]["data"],
                     "P": c["projection_matrix"]["data"]})
    names = sorted(p.name for p in (scene / "left").iterdir())
    # the driver's topics the wrong way round: the right camera's images published as the left's
    pairs = [StereoFrame(T0 + i * 500_000_000, cv2.imread(str(scene / "right" / n)), cv2.imread(str(scene / "left" / n)))
             for i, n in enumerate(names)]
    bag = write_stereo_bag(tmp_path / "row.bag", pairs, storage="ros1", cameras=tuple(cams))
    r = CliRunner().invoke(app, ["disparity", str(bag), "--out", str(tmp_path / "out"), "-q"])
    assert r.exit_code == 2, r.output
    assert f"{bag}: the stereo pair matches far better with left and right swapped" in r.output
    assert "in the first frame extracted: are the --left and --right topics swapped? (its extraction was stopped there)" in r.output
    assert len(list((tmp_path / "out" / "frames" / "left").iterdir())) == 1      # not the other three
    # named the right way round, the same bag runs
    r = CliRunner().invoke(app, ["disparity", str(bag), "--out", str(tmp_path / "out"), "-q",
                                 "--left", "/stereo/right/image_rect_color", "--right", "/stereo/left/image_rect_color"])
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "out" / "disparity").glob("*.npy"))) == 4
    # detect matches no stereo: it does not check, and runs on the images as named
    r = CliRunner().invoke(app, ["detect", str(bag), "--out", str(tmp_path / "det"), "-q"])
    assert r.exit_code == 0, r.output


def test_a_folder_of_bags_one_without_positions_is_recorded_and_its_dry_run_says_so(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    fr = frames(2)
    write_stereo_bag(drives / "a.bag", fr, storage="ros1", cameras=cameras(),
                     odometry=[(f.stamp_ns, 0.1 * i, 0.0) for i, f in enumerate(fr)])
    write_stereo_bag(drives / "b.bag", frames(2, seed=1), storage="ros1", cameras=cameras())   # no odometry
    dry = CliRunner().invoke(app, ["count", str(drives), "--out", str(tmp_path / "o"), "-q", "--dry-run"])
    assert dry.exit_code == 1 and "(no position topic: no traits)" in dry.output, dry.output
    assert dry.output.count("(no position topic") == 1
    # detect counts nothing: no traits are expected of either
    assert CliRunner().invoke(app, ["detect", str(drives), "--out", str(tmp_path / "d"), "--dry-run"]).exit_code == 0
