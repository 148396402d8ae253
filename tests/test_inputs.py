"""Input discovery over both layouts, and frames.csv / plots.csv."""

import math

import numpy as np
import pandas as pd
import pytest

from phenocli.errors import PhenoError
from phenocli.inputs import discover, positions_from_latlon, read_frame_positions, read_plots


def touch(p):
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"x")


def test_both_layouts_any_case_and_what_is_skipped(tmp_path):
    for name in ("a", "b"):
        touch(tmp_path / "left" / f"{name}.png")
        touch(tmp_path / "right" / f"{name}.png")
    touch(tmp_path / "left" / "lonely.png")          # no right twin
    touch(tmp_path / "c_left.JPG")
    touch(tmp_path / "c_right.JPG")
    touch(tmp_path / "d_Left.tiff")
    touch(tmp_path / "d_Right.tiff")
    touch(tmp_path / "e_right.bmp")                   # no left twin
    touch(tmp_path / "notes.txt")                     # not an image: ignored
    touch(tmp_path / "left" / ".z.png")               # hidden: ignored
    touch(tmp_path / "right" / ".z.png")
    touch(tmp_path / "disparity" / "a.npy")
    touch(tmp_path / "depth" / "b.png")
    d = discover(tmp_path)
    assert [f.name for f in d.frames] == ["a", "b", "c", "d"]  # no ".z"
    by = d.by_name()
    assert by["a"].disparity.name == "a.npy" and by["a"].depth is None
    assert by["b"].depth.name == "b.png" and by["b"].disparity is None
    assert by["c"].right.name == "c_right.JPG"
    reasons = {s.path.name: s.reason for s in d.skipped}
    assert set(reasons) == {"lonely.png", "e_right.bmp"}
    assert "no right image" in reasons["lonely.png"]
    assert "no left image" in reasons["e_right.bmp"]


def test_empty_or_missing_folder_is_one_clear_error(tmp_path):
    with pytest.raises(PhenoError, match="no stereo pairs"):
        discover(tmp_path)
    with pytest.raises(PhenoError, match="does not exist"):
        discover(tmp_path / "nope")


def test_positions_from_latlon_follow_the_direction_of_travel():
    # a straight drive 3 m heading 30° east of north, 1 m per fix, with 2 cm sideways jitter
    heading = math.radians(30)
    along = np.array([0.0, 1.0, 2.0, 3.0])
    side = np.array([0.0, 0.02, -0.02, 0.0])
    east = along * math.sin(heading) + side * math.cos(heading)
    north = along * math.cos(heading) - side * math.sin(heading)
    lat0, lon0 = 42.3758, -71.1474
    lat = lat0 + np.degrees(north / 6_378_137.0)
    lon = lon0 + np.degrees(east / (6_378_137.0 * math.cos(math.radians(lat0))))
    pos = positions_from_latlon(lat, lon)
    assert pos == pytest.approx(along, abs=0.002)


def test_frames_csv_and_plots_csv(tmp_path):
    p = tmp_path / "frames.csv"
    pd.DataFrame({"frame": ["a", "b"], "position_m": [0.0, 0.25]}).to_csv(p, index=False)
    assert read_frame_positions(p) == {"a": 0.0, "b": 0.25}
    pd.DataFrame({"frame": ["a"], "speed": [1]}).to_csv(p, index=False)
    with pytest.raises(PhenoError, match="position_m"):
        read_frame_positions(p)
    q = tmp_path / "plots.csv"
    pd.DataFrame({"plot_id": ["1", "2"], "start_m": [0, 1.5], "end_m": [1.5, 1.0]}).to_csv(q, index=False)
    with pytest.raises(PhenoError, match="plot 2 has end_m <= start_m"):
        read_plots(q)


def test_frame_names_are_kept_as_text(tmp_path):
    p = tmp_path / "frames.csv"
    p.write_text("frame,position_m\n0001,0.0\n1690000000.25,0.5\nimg_7.png,1.0\n")
    assert read_frame_positions(p) == {"0001": 0.0, "1690000000.25": 0.5, "img_7": 1.0}


def test_overlapping_plots_are_refused(tmp_path):
    q = tmp_path / "plots.csv"
    q.write_text("plot_id,start_m,end_m\nA,0,2\nB,1.5,3\n")
    with pytest.raises(PhenoError, match="plots A and B overlap"):
        read_plots(q)


# ---- tables and folders as field drives hold them ---------------------------------------------

def test_frames_tables_as_spreadsheets_write_them(tmp_path):
    from phenocli.inputs import read_frame_positions
    f = tmp_path / "frames.csv"
    f.write_text("frame, position_m\nf0, 0.5\nf1, 0.75,\n")                     # spaces, a trailing comma
    assert read_frame_positions(f) == {"f0": 0.5, "f1": 0.75}
    f.write_text("frame;position_m\r\nf0;0,5\r\nf1;1,25\r\n")                    # European Excel
    assert read_frame_positions(f) == {"f0": 0.5, "f1": 1.25}


@pytest.mark.parametrize("name, text, expected", [
    ("frames.csv", "frame,position_m\nf0,0.0,12.5\n", r"line 2 \(frame f0\) has 3 fields but the header has 2"),
    ("plots.csv", "plot_id,start_m,end_m\nP1,0,1,x\n", r"line 2 \(plot_id P1\) has 4 fields"),
    ("plots.csv", "plot_id,start_m,end_m\n\n", r"lists no plots \(a header only\)"),
    ("frames.csv", "frame,position_m\nf0,inf\n", "not a finite number for frame f0 on line 2"),
    ("frames.csv", "frame,latitude,longitude\nf0,52.1,4.3\n\nf1,52.1,x\n", "longitude is not a finite number for frame f1 on line 4"),
    ("frames.csv", "frame,position_m\nf0,0.0\nf0.png,0.5\n", "frame f0 appears more than once"),
    ("plots.csv", "plot_id, start_m, end_m\nP1, -inf, 0.1\n", "start_m is not a finite number for plot P1 on line 2"),
    ("plots.csv", "plot_id,start_m,end_m\nP1,0,1\nP1,1,2\n", "plot P1 appears more than once"),
    ("plots.csv", "plot_id,start_m,end_m\n,0,1\n", "plot_id is empty on line 2"),
])
def test_tables_a_count_cannot_trust_are_one_line_errors(tmp_path, name, text, expected):
    from phenocli.errors import PhenoError
    from phenocli.inputs import read_frame_positions, read_plots
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(PhenoError, match=expected) as exc:
        (read_frame_positions if name == "frames.csv" else read_plots)(f)
    assert exc.value.path == f


def test_ambiguous_and_broken_inputs_are_listed_not_dropped(tmp_path):
    import os

    from phenocli.inputs import discover
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
        for name in ("a", "b"):
            (tmp_path / side / f"{name}.png").write_bytes(b"x")
    (tmp_path / "left" / "a.jpg").write_bytes(b"y")                       # a.png and a.jpg: which one?
    for side in ("left", "right"):
        os.symlink(tmp_path / "nowhere.png", tmp_path / side / "c.png")     # a link to nothing
    disc = discover(tmp_path)
    assert [f.name for f in disc.frames] == ["b"]
    why = {(s.name, s.path.name): s.reason for s in disc.skipped}
    assert "which one is meant" in why[("a", "a.jpg")]
    assert why[("c", "c.png")].startswith("broken link to")


def test_folders_in_another_case_and_files_no_frame_reads(tmp_path):
    for name in ("a", "b"):
        touch(tmp_path / "Left" / f"{name}.png")                   # Left/ and RIGHT/, as some rigs write them
        touch(tmp_path / "RIGHT" / f"{name}.png")
    touch(tmp_path / "Disparity" / "a.npy")
    touch(tmp_path / "Disparity" / "b.png")                         # a KITTI-style PNG: not read
    touch(tmp_path / "Disparity" / "b_left.npy")                    # named after the left image, not the frame
    d = discover(tmp_path)
    assert [f.name for f in d.frames] == ["a", "b"] and d.skipped == []
    assert d.by_name()["a"].disparity.name == "a.npy" and d.by_name()["b"].disparity is None
    assert len(d.notes) == 2
    assert "1 file(s) in a format not read, e.g. b.png" in d.notes[0]
    assert "1 file(s) match no frame, e.g. b_left.npy" in d.notes[1]


def test_an_ambiguous_side_by_side_twin_is_said_once(tmp_path):
    touch(tmp_path / "b_left.png")
    touch(tmp_path / "b_left.jpg")                                  # which left image?
    touch(tmp_path / "b_right.png")
    touch(tmp_path / "c_left.png")
    touch(tmp_path / "c_right.png")
    d = discover(tmp_path)
    assert [f.name for f in d.frames] == ["c"]
    assert [(s.path.name, "which one is meant" in s.reason) for s in d.skipped] == [("b_left.jpg", True)]


def test_left_images_alone_are_frames_for_a_run_that_reads_no_depth(tmp_path):
    from phenocli.errors import PhenoError
    from phenocli.inputs import discover
    touch(tmp_path / "a" / "left" / "f0.png")
    touch(tmp_path / "a" / "left" / "f1.png")
    touch(tmp_path / "a" / "right" / "f1.png")
    d = discover(tmp_path / "a", left_only=True)
    assert [(f.name, f.right is None) for f in d.frames] == [("f0", True), ("f1", False)] and not d.skipped
    d = discover(tmp_path / "a")                              # a stereo run: f0 has no pair
    assert [f.name for f in d.frames] == ["f1"] and [s.name for s in d.skipped] == ["f0"]
    # side by side: a _left image without its _right
    touch(tmp_path / "b" / "p_left.png")
    assert [f.name for f in discover(tmp_path / "b", left_only=True).frames] == ["p"]
    # a plain folder of images: each is a frame; a stereo run finds no pair there
    touch(tmp_path / "c" / "IMG_1.jpg")
    touch(tmp_path / "c" / "IMG_2.JPG")
    touch(tmp_path / "c" / "notes.txt")
    assert [f.name for f in discover(tmp_path / "c", left_only=True).frames] == ["IMG_1", "IMG_2"]
    with pytest.raises(PhenoError, match="no stereo pairs found"):
        discover(tmp_path / "c")
    # one side-by-side photo does not hide the others; a photo named ..._right is a photo
    touch(tmp_path / "c" / "plot3_left.jpg")
    touch(tmp_path / "c" / "turn_right.jpg")
    d = discover(tmp_path / "c", left_only=True)
    assert [f.name for f in d.frames] == ["IMG_1", "IMG_2", "plot3", "turn_right"] and not d.skipped
    # one frame twice (left/X and X_left): skipped as such
    touch(tmp_path / "d" / "left" / "x.png")
    touch(tmp_path / "d" / "x_left.png")
    d = discover(tmp_path / "d", left_only=True)
    assert [f.name for f in d.frames] == ["x"] and d.skipped[0].reason == "frame x is also in left/"
