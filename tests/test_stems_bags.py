"""`phenocli stems` on ROS bags: the camera topic chosen, the images extracted as the bag holds them,
masks equal to those of the same images given as a folder, reruns, sampling, folders of bags and bad
bags. The bags are written here (phenocli.bags.writer), so what they hold is known by construction."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from phenocli.bags.camera import extract_camera
from phenocli.bags.extract import ExtractOptions, frame_name
from phenocli.bags.reader import Bag
from phenocli.bags.topics import choose_camera
from phenocli.bags.writer import write_camera_bag
from phenocli.cli import app
from phenocli.errors import PhenoError

from test_stems_stage import read_mask, scene

T0 = 1_700_000_000_000_000_000
STEP = 200_000_000
COLOUR = "/camera/color/image_raw"
DEPTH = "/camera/depth/image_rect_raw"


def realsense_bag(path: Path, n: int = 3, storage: str = "ros1", encoding: str = "rgb8") -> Path:
    """A bag as an RGB-D camera records it: colour images of :func:`scene` and a 16-bit depth stream."""
    colour = [(T0 + i * STEP, scene(i)[0]) for i in range(n)]
    depth = [(T0 + i * STEP + 1000, np.full(scene(0)[0].shape[:2], 600 + i, np.uint16)) for i in range(n)]
    return write_camera_bag(path, {COLOUR: (encoding, colour), DEPTH: ("mono16", depth)}, storage=storage)


def run(*args):
    return CliRunner().invoke(app, ["stems", *map(str, args), "-q"])


@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_stems_on_a_bag_gives_the_masks_of_its_images_as_a_folder(tmp_path, storage):
    bag = realsense_bag(tmp_path / ("rs.bag" if storage == "ros1" else "rs"), storage=storage)
    truth = tmp_path / "truth"
    truth.mkdir()
    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        img, t = scene(i)
        cv2.imwrite(str(truth / f"{frame_name(T0 + i * STEP)}.png"), t.astype(np.uint8) * 255)
        cv2.imwrite(str(folder / f"{frame_name(T0 + i * STEP)}.png"), img)
    out = tmp_path / "out"
    r = run(bag, "--out", out, "--method", "dem", "--truth", truth)
    assert r.exit_code == 0, r.output
    names = [frame_name(T0 + i * STEP) for i in range(3)]
    # the colour camera, not the depth stream beside it; the pixels as written (rgb8 turned to BGR)
    assert sorted(p.stem for p in (out / "frames" / "images").iterdir()) == names
    for i, name in enumerate(names):
        assert np.array_equal(cv2.imread(str(out / "frames" / "images" / f"{name}.png")), scene(i)[0])
    stamps = pd.read_csv(out / "frames" / "stamps.csv", dtype={"frame": str})
    assert stamps["frame"].tolist() == names and stamps["stamp_ns"].tolist() == [T0 + i * STEP for i in range(3)]
    info = json.loads((out / "run.json").read_text())
    assert info["source"]["topic"] == COLOUR and info["source"]["bag"] == str(bag.resolve())
    # the same masks and metrics as the images given as a folder
    ref = tmp_path / "ref"
    assert run(folder, "--out", ref, "--method", "dem", "--truth", truth).exit_code == 0
    for name in names:
        assert np.array_equal(read_mask(out / "masks" / f"{name}.png"), read_mask(ref / "masks" / f"{name}.png"))
    got, want = pd.read_csv(out / "metrics.csv"), pd.read_csv(ref / "metrics.csv")
    assert got[["tp", "fp", "fn"]].equals(want[["tp", "fp", "fn"]])
    assert got.iloc[-1]["f1"] > 0.8
    # a rerun neither reads the bag again nor redoes a mask
    r = run(bag, "--out", out, "--method", "dem", "--truth", truth)
    assert r.exit_code == 0 and "3 reused" in r.output and r.output.count("the bag was not read again") == 1, r.output


def test_every_and_window_select_images_and_a_rerun_follows_them(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=5)
    out = tmp_path / "out"
    r = run(bag, "--out", out, "--method", "dem", "--every", "2")
    assert r.exit_code == 0, r.output
    names = [frame_name(T0 + i * STEP) for i in (0, 2, 4)]
    assert sorted(p.stem for p in (out / "masks").glob("*.png")) == names
    # a later window: the images and masks it leaves out are gone
    r = run(bag, "--out", out, "--method", "dem", "--start", "0.5")
    assert r.exit_code == 0, r.output
    names = [frame_name(T0 + i * STEP) for i in (3, 4)]
    assert sorted(p.stem for p in (out / "frames" / "images").iterdir()) == names
    assert sorted(p.stem for p in (out / "masks").glob("*.png")) == names
    r = run(bag, "--out", out, "--method", "dem", "--start", "9")
    assert r.exit_code == 2 and "at or after the end of the bag" in r.output


def test_the_camera_is_chosen_from_the_topics(tmp_path):
    img = scene(0)[0]
    stereo = write_camera_bag(tmp_path / "stereo.bag", {"/stereo/left/image_rect_color": ("bgr8", [(T0, img)]),
                                                         "/stereo/right/image_rect_color": ("bgr8", [(T0, img)])})
    both = write_camera_bag(tmp_path / "both.bag", {"/cam/image_raw": ("bgr8", [(T0, img)]),
                                                     "/cam/image_raw/compressed": ("jpeg", [(T0, img)])})
    two = write_camera_bag(tmp_path / "two.bag", {"/cam1/image_raw": ("bgr8", [(T0, img)]),
                                                   "/cam2/image_raw": ("bgr8", [(T0, img)])})
    depth = write_camera_bag(tmp_path / "depth.bag", {DEPTH: ("mono16", [(T0, np.zeros((8, 8), np.uint16))])})
    with Bag(stereo) as b:
        assert choose_camera(b.info) == "/stereo/left/image_rect_color"      # a stereo rig: its left camera
    with Bag(both) as b:
        assert choose_camera(b.info) == "/cam/image_raw"                      # raw and compressed of one camera
    with Bag(two) as b:
        with pytest.raises(PhenoError, match="several cameras"):
            choose_camera(b.info)
        assert choose_camera(b.info, "/cam2/image_raw") == "/cam2/image_raw"
        with pytest.raises(PhenoError, match="topic /cam3 .* is not in the bag"):
            choose_camera(b.info, "/cam3")
    with Bag(depth) as b:
        with pytest.raises(PhenoError, match="no camera image topic found"):
            choose_camera(b.info)
    # two cameras of which one gives a compressed copy or a rectified topic are still two cameras
    for topics in ({"/front/color/image_raw": "bgr8", "/top/color/image_raw/compressed": "jpeg"},
                   {"/front/color/image_rect_color": "bgr8", "/top/color/image_raw": "bgr8"},
                   {"/front/image_raw": "bgr8", "/top/rgb/image_raw": "bgr8"}):
        many = write_camera_bag(tmp_path / f"many{len(list(tmp_path.iterdir()))}.bag",
                                {t: (e, [(T0, img)]) for t, e in topics.items()})
        with Bag(many) as b:
            with pytest.raises(PhenoError, match="several cameras"):
                choose_camera(b.info)
    one = write_camera_bag(tmp_path / "one.bag", {"/top/color/image_raw": ("bgr8", [(T0, img)]),
                                                   "/top/color/image_rect_color": ("bgr8", [(T0, img)]),
                                                   "/top/color/image_raw/compressed": ("jpeg", [(T0, img)])})
    with Bag(one) as b:
        assert choose_camera(b.info) == "/top/color/image_rect_color"
    r = run(two, "--out", tmp_path / "o", "--method", "dem")
    assert r.exit_code == 2 and "--topic" in r.output and r.output.count("\n") == 1, r.output
    r = run(two, "--out", tmp_path / "o", "--method", "dem", "--topic", "/cam2/image_raw")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "o" / "run.json").read_text())["source"]["topic"] == "/cam2/image_raw"


def test_grey_images_are_refused_and_recorded(tmp_path):
    grey = [(T0 + i * STEP, cv2.cvtColor(scene(i)[0], cv2.COLOR_BGR2GRAY)) for i in range(2)]
    bag = write_camera_bag(tmp_path / "grey.bag", {"/cam/image_mono": ("mono8", grey)})
    r = run(bag, "--out", tmp_path / "o", "--method", "dem")
    assert r.exit_code == 2 and r.output.count("\n") == 1, r.output
    assert "no colour camera: its camera images are grey (/cam/image_mono)" in r.output
    r = run(bag, "--out", tmp_path / "o", "--method", "dem", "--topic", "/cam/image_mono")
    last = r.output.strip().splitlines()[-1]
    assert r.exit_code == 2 and "no colour images extracted from /cam/image_mono: mono8 is a grey image" in last, r.output
    # one grey image among colour ones: recorded in the run's failures.csv, the others are run
    mixed = [(T0, scene(0)[0]), (T0 + STEP, grey[1][1]), (T0 + 2 * STEP, scene(2)[0])]
    bag = write_camera_bag(tmp_path / "mixed.bag", {"/cam/image_raw": ("jpeg", mixed)})
    r = run(bag, "--out", tmp_path / "m", "--method", "dem")
    assert r.exit_code == 1, r.output
    bad = pd.read_csv(tmp_path / "m" / "failures.csv", dtype={"frame": str})
    assert bad["frame"].tolist() == [frame_name(T0 + STEP)] and "grey" in bad["problem"][0]
    assert len(list((tmp_path / "m" / "masks").glob("*.png"))) == 2


def test_a_folder_of_bags_runs_each_and_records_the_bad_one(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    realsense_bag(drives / "row1.bag", n=2)
    realsense_bag(drives / "row2.bag", n=3)
    (drives / "broken.bag").write_bytes(b"not a bag at all")
    out = tmp_path / "out"
    r = run(drives, "--out", out, "--method", "dem")
    assert r.exit_code == 1, r.output
    assert len(list((out / "row1" / "masks").glob("*.png"))) == 2
    assert len(list((out / "row2" / "masks").glob("*.png"))) == 3
    failed = pd.read_csv(out / "failures.csv")
    assert failed["source"].tolist() == [str(drives / "broken.bag")] and failed["stage"].tolist() == ["extract"]
    assert "2 of 3 bag(s) processed" in r.output
    r = run(drives / "row1.bag", "--out", out, "--method", "dem")        # one bag into the batch's OUT
    assert r.exit_code == 2 and "holds a batch's runs" in r.output, r.output
    assert (out / "row1" / "masks").is_dir() and not (out / "masks").exists()
    (drives / "row1.bag").unlink()
    (drives / "row2.bag").unlink()
    r = run(drives, "--out", tmp_path / "none", "--method", "dem")
    assert r.exit_code == 2 and "0 of 1 bag(s) processed" in r.output


def test_an_out_stems_does_not_own_is_refused_before_the_bag_is_extracted(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=1)
    out = tmp_path / "dataset"
    (out / "masks").mkdir(parents=True)
    (out / "masks" / "mine.png").write_bytes(b"a user's own mask")
    r = run(bag, "--out", out, "--method", "dem")
    assert r.exit_code == 2 and "stems_state.json" in r.output, r.output
    assert not (out / "frames").exists() and (out / "masks" / "mine.png").read_bytes() == b"a user's own mask"


def test_extract_camera_keeps_compressed_payloads_as_they_are(tmp_path):
    jpgs = [(T0 + i * STEP, cv2.imencode(".jpg", scene(i)[0])[1].tobytes()) for i in range(2)]
    bag = write_camera_bag(tmp_path / "c.bag", {"/cam/image_raw/compressed": ("jpeg", jpgs)})
    res = extract_camera(bag, tmp_path / "x")
    assert res.frames == 2 and res.left_topic == "/cam/image_raw/compressed"
    for stamp, data in jpgs:
        assert (tmp_path / "x" / "images" / f"{frame_name(stamp)}.jpg").read_bytes() == data


def test_a_bag_cut_short_is_run_up_to_the_cut_and_the_damage_recorded(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=6)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(bag.read_bytes()[: int(bag.stat().st_size * 0.6)])
    out = tmp_path / "out"
    r = run(cut, "--out", out, "--method", "dem")
    assert r.exit_code == 1 and "cut short" in r.output, r.output
    masks = sorted(p.stem for p in (out / "masks").glob("*.png"))
    assert 1 <= len(masks) < 6 and masks == [frame_name(T0 + i * STEP) for i in range(len(masks))]
    bad = pd.read_csv(out / "failures.csv", keep_default_na=False)
    assert bad["frame"].tolist() == [""] and "cut short" in bad["problem"][0]


IUHM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "stereo" / "iuhm_plant" / "down"


@pytest.mark.skipif(not IUHM.is_dir(), reason="../shared/data/stereo/iuhm_plant is absent")
def test_real_photos_recorded_in_a_bag_give_the_masks_of_the_photos(tmp_path):
    """Real photographs (IUHM, an indoor plant), stored in a bag as raw rgb8 and as their PNG bytes:
    both give the masks the photos give as a folder."""
    photos = sorted(IUHM.glob("*.png"))[:2]
    raw = [(T0 + i * STEP, cv2.imread(str(p))) for i, p in enumerate(photos)]
    png = [(T0 + i * STEP, p.read_bytes()) for i, p in enumerate(photos)]
    ref = tmp_path / "ref"
    assert run(IUHM, "--out", ref, "--method", "dem").exit_code == 0
    for name, topic, enc, images in (("raw", "/cam/image_raw", "rgb8", raw),
                                     ("png", "/cam/image_raw/compressed", "png", png)):
        bag = write_camera_bag(tmp_path / f"{name}.bag", {topic: (enc, images)})
        out = tmp_path / name
        r = run(bag, "--out", out, "--method", "dem")
        assert r.exit_code == 0, r.output
        for i, p in enumerate(photos):
            got = read_mask(out / "masks" / f"{frame_name(T0 + i * STEP)}.png")
            assert np.array_equal(got, read_mask(ref / "masks" / f"{p.stem}.png")) and got.any()


# regressions from the review of stems on bags

def test_another_topic_under_the_same_stamps_replaces_the_images_and_masks(tmp_path):
    front = [(T0 + i * STEP, scene(i)[0]) for i in range(3)]
    back = [(T0 + i * STEP, np.ascontiguousarray(scene(i)[0][:, ::-1])) for i in range(3)]   # the stems elsewhere
    bag = write_camera_bag(tmp_path / "two.bag", {"/front/color/image_raw": ("bgr8", front),
                                                   "/back/color/image_raw": ("bgr8", back)})
    out = tmp_path / "out"
    assert run(bag, "--out", out, "--method", "dem", "--topic", "/front/color/image_raw").exit_code == 0
    r = run(bag, "--out", out, "--method", "dem", "--topic", "/back/color/image_raw")
    assert r.exit_code == 0 and "0 reused" in r.output, r.output
    ref = tmp_path / "ref"
    (tmp_path / "backs").mkdir()
    for stamp, img in back:
        cv2.imwrite(str(tmp_path / "backs" / f"{frame_name(stamp)}.png"), img)
        assert np.array_equal(cv2.imread(str(out / "frames" / "images" / f"{frame_name(stamp)}.png")), img)
    assert run(tmp_path / "backs", "--out", ref, "--method", "dem").exit_code == 0
    for stamp, _ in back:
        name = f"{frame_name(stamp)}.png"
        assert np.array_equal(read_mask(out / "masks" / name), read_mask(ref / "masks" / name))


def test_a_grey_stereo_pair_does_not_hide_the_colour_camera(tmp_path):
    grey = [(T0, cv2.cvtColor(scene(0)[0], cv2.COLOR_BGR2GRAY))]
    bag = write_camera_bag(tmp_path / "robot.bag", {"/stereo/left/image_raw": ("mono8", grey),
                                                     "/stereo/right/image_raw": ("mono8", grey),
                                                     COLOUR: ("rgb8", [(T0, scene(0)[0])])})
    r = run(bag, "--out", tmp_path / "o", "--method", "dem")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "o" / "run.json").read_text())["source"]["topic"] == COLOUR
    r = CliRunner().invoke(app, ["topics", str(bag)])
    assert r.exit_code == 0 and f"phenocli stems would take the camera {COLOUR}" in r.output, r.output


def test_repeated_stamps_give_each_image_its_own_file_whatever_the_window(tmp_path):
    # a camera whose clock was never set: every header stamp is 0; record times tell them apart
    imgs = [scene(i)[0] for i in range(4)]
    out = tmp_path / "out"
    bag = tmp_path / "clock.bag"
    from phenocli.bags.writer import _Out, image_message
    w = _Out(bag, "ros1")
    for i, img in enumerate(imgs):
        w.write("/cam/image_color", image_message(w, img, "bgr8", 0, "cam"), T0 + i * STEP)
    w.close()
    for start, want in ((None, imgs), (0.3, imgs[2:]), (None, imgs)):
        r = run(*[bag, "--out", out, "--method", "dem"] + (["--start", start] if start is not None else []))
        assert r.exit_code == 0, r.output
        files = sorted((out / "frames" / "images").iterdir())
        got = [cv2.imread(str(f)) for f in files]
        # each image of the window once, whichever name it had in the run before
        assert len(got) == len(want) and all(any(np.array_equal(g, w) for g in got) for w in want)
        for f, img in zip(files, got):      # and its mask is its own
            ref = tmp_path / f"ref_{f.stem}"
            (ref / "images").mkdir(parents=True)
            cv2.imwrite(str(ref / "images" / "x.png"), img)
            assert run(ref / "images", "--out", ref / "out", "--method", "dem").exit_code == 0
            assert np.array_equal(read_mask(out / "masks" / f"{f.stem}.png"), read_mask(ref / "out" / "masks" / "x.png"))
            shutil.rmtree(ref)


def test_a_folder_of_bags_with_a_stray_image_runs_the_bags(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    realsense_bag(drives / "row1.bag", n=2)
    cv2.imwrite(str(drives / "preview.png"), scene(0)[0])
    r = run(drives, "--out", tmp_path / "out", "--method", "dem")
    assert r.exit_code == 0 and "1 image(s) are not run" in r.output, r.output
    assert len(list((tmp_path / "out" / "row1" / "masks").glob("*.png"))) == 2


def test_bad_settings_are_found_before_any_bag_is_read(tmp_path):
    drives = tmp_path / "drives"
    drives.mkdir()
    realsense_bag(drives / "row1.bag", n=2)
    realsense_bag(drives / "row2.bag", n=2)
    for extra, text in ((["--truth", tmp_path / "nope"], "truth folder does not exist"),
                        (["--min-score", "3"], "--min-score must be between 0 and 1"),
                        (["--every", "0"], "--every must be"), (["--start", "-1"], "--start must be >= 0")):
        r = run(drives, "--out", tmp_path / "out", "--method", "dem", *extra)
        assert r.exit_code == 2 and text in r.output and r.output.count("\n") == 1, r.output
        assert not (tmp_path / "out").exists()


def test_an_out_that_cannot_take_the_run_is_one_line(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=1)
    afile = tmp_path / "notes.txt"
    afile.write_text("mine")
    r = run(bag, "--out", afile, "--method", "dem")
    assert r.exit_code == 2 and "--out exists and is not a folder" in r.output and r.output.count("\n") == 1
    # the user's own images where a bag's would go
    (tmp_path / "mine" / "frames" / "images").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "mine" / "frames" / "images" / "a.png"), scene(0)[0])
    r = run(bag, "--out", tmp_path / "mine", "--method", "dem")
    assert r.exit_code == 2 and "stems_state.json" in r.output and (tmp_path / "mine" / "frames" / "images" / "a.png").exists()
    # a folder of bags into a folder whose failures.csv is the user's
    drives = tmp_path / "drives"
    drives.mkdir()
    realsense_bag(drives / "row1.bag", n=1)
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "failures.csv").write_text("plot,reason\n3,flooded\n")
    r = run(drives, "--out", tmp_path / "theirs", "--method", "dem")
    assert r.exit_code == 2 and "is not the failures.csv of a batch" in r.output, r.output
    assert (tmp_path / "theirs" / "failures.csv").read_text() == "plot,reason\n3,flooded\n"


def test_topics_names_the_camera_stems_would_take(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=1)
    r = CliRunner().invoke(app, ["topics", str(bag)])
    assert r.exit_code == 0, r.output
    row = next(line for line in r.output.splitlines() if line.strip().startswith(COLOUR))
    assert row.rstrip().endswith("camera (stems)") and f"phenocli stems would take the camera {COLOUR}" in r.output


def test_extract_camera_gives_the_folder_stems_reads(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=2)
    r = CliRunner().invoke(app, ["extract", str(bag), "--out", str(tmp_path / "imgs"), "--camera", "-q"])
    assert r.exit_code == 0, r.output
    names = [frame_name(T0 + i * STEP) for i in range(2)]
    assert sorted(p.stem for p in (tmp_path / "imgs" / "images").iterdir()) == names
    assert run(tmp_path / "imgs", "--out", tmp_path / "out", "--method", "dem").exit_code == 0
    assert sorted(p.stem for p in (tmp_path / "out" / "masks").glob("*.png")) == names
    r = CliRunner().invoke(app, ["extract", str(bag), "--out", str(tmp_path / "x"), "--topic", COLOUR])
    assert r.exit_code == 2 and "--topic is for --camera" in r.output


def test_a_missing_bag_is_named_as_a_bag(tmp_path):
    r = run(tmp_path / "nothere.bag", "--out", tmp_path / "o", "--method", "dem", "--every", "2")
    assert r.exit_code == 2 and "nothere.bag: bag does not exist" in r.output and r.output.count("\n") == 1, r.output


# regressions from the third review

def test_a_colour_stereo_pair_beside_its_grey_rectified_topics(tmp_path):
    grey, colour = cv2.cvtColor(scene(0)[0], cv2.COLOR_BGR2GRAY), scene(0)[0]
    bag = write_camera_bag(tmp_path / "s.bag", {f"/stereo/{side}/{leaf}": (enc, [(T0, img)])
                                                for side in ("left", "right")
                                                for leaf, enc, img in (("image_rect", "mono8", grey),
                                                                       ("image_color", "bgr8", colour))})
    with Bag(bag) as b:
        assert choose_camera(b.info, None, lambda t: "color" in t) == "/stereo/left/image_color"


def test_a_run_killed_half_way_leaves_nothing_a_rerun_trusts(tmp_path, monkeypatch):
    from phenocli.bags import camera
    front = [(T0 + i * STEP, scene(i)[0]) for i in range(3)]
    back = [(T0 + i * STEP, np.ascontiguousarray(scene(i)[0][::-1])) for i in range(3)]
    bag = write_camera_bag(tmp_path / "two.bag", {"/a/image_color": ("bgr8", front), "/b/image_color": ("bgr8", back)})
    out = tmp_path / "x"
    extract_camera(bag, out, topic="/a/image_color")
    real, calls = camera.write_if_changed, []

    def dies_after_one(*a, **k):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*a, **k)
    monkeypatch.setattr(camera, "write_if_changed", dies_after_one)
    with pytest.raises(KeyboardInterrupt):
        extract_camera(bag, out, topic="/b/image_color")        # one of b's images written, then killed
    monkeypatch.undo()
    extract_camera(bag, out, topic="/a/image_color")
    for stamp, img in front:
        assert np.array_equal(cv2.imread(str(out / "images" / f"{frame_name(stamp)}.png")), img)


def test_files_beside_the_images_are_kept_and_do_not_stop_reuse(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=2)
    out = tmp_path / "x"
    extract_camera(bag, out)
    (out / "images" / "classes.txt").write_text("stem\n")
    (out / "images" / ".x.png.tmp").write_bytes(b"half")
    again = extract_camera(bag, out)
    assert any("not read again" in n for n in again.notes)
    assert (out / "images" / "classes.txt").read_text() == "stem\n"
    extract_camera(bag, out, ExtractOptions(every=2))                # removes an image, not the user's file
    assert (out / "images" / "classes.txt").exists() and len(list((out / "images").glob("*.png"))) == 1


def test_a_window_with_no_colour_image_leaves_the_run_as_it_was(tmp_path):
    bag = realsense_bag(tmp_path / "rs.bag", n=3)             # the depth stream ends 1 µs after the last image
    out = tmp_path / "out"
    assert run(bag, "--out", out, "--method", "dem").exit_code == 0
    r = run(bag, "--out", out, "--method", "dem", "--start", str((2 * STEP + 500) / 1e9))
    assert r.exit_code == 2 and "no colour images extracted" in r.output, r.output
    assert len(list((out / "frames" / "images").iterdir())) == 3 and len(list((out / "masks").glob("*.png"))) == 3
