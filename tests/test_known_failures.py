"""Failures seen before (first_seen_utc) and --accept-known: a frame that stays broken is reported once.

Constructed inputs: a frame folder, a drive of rows and an image folder for stems, each with a file
made unreadable on purpose, rerun as cron would rerun them.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
from typer.testing import CliRunner

from constructed import write_input_folder
from phenocli.batch import BATCH_LAST_FAILURES
from phenocli.cli import app
from phenocli.known_failures import FIRST_SEEN, mark_first_seen

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def rows(*problems):
    return pd.DataFrame([{"frame": f, "stage": "width", "file": f"/d/{f}.png", "problem": p} for f, p in problems])


# ---------------------------------------------------------------------------------------- the rule

def test_a_row_seen_before_keeps_its_time_and_a_changed_one_is_new():
    before = rows(("f1", "truncated"), ("f2", "bad size"))
    before[FIRST_SEEN] = ["2026-12-01T02:00:00Z", "2026-12-03T02:00:00Z"]
    now = "2026-12-05T02:00:00Z"
    table, new = mark_first_seen(rows(("f1", "truncated"), ("f2", "other size"), ("f3", "truncated")), before, now)
    assert list(table.columns) == ["frame", "stage", "file", "problem", FIRST_SEEN]
    assert table[FIRST_SEEN].tolist() == ["2026-12-01T02:00:00Z", now, now]
    assert new.tolist() == [False, True, True]


def test_without_an_earlier_file_everything_is_new_and_an_older_file_without_times_still_matches():
    now = "2026-12-05T02:00:00Z"
    table, new = mark_first_seen(rows(("f1", "truncated")), None, now)
    assert new.tolist() == [True] and table[FIRST_SEEN].tolist() == [now]
    table, new = mark_first_seen(rows(("f1", "truncated")), rows(("f1", "truncated")), now)   # before the column existed
    assert new.tolist() == [False] and table[FIRST_SEEN].tolist() == [now]
    other = pd.DataFrame({"frame": ["f1"], "problem": ["truncated"]})                        # another file's columns
    assert mark_first_seen(rows(("f1", "truncated")), other, now)[1].tolist() == [True]


def test_the_same_row_twice_before_takes_the_earliest_time():
    before = pd.concat([rows(("f1", "x")), rows(("f1", "x"))], ignore_index=True)
    before[FIRST_SEEN] = ["2026-12-03T00:00:00Z", "2026-12-01T00:00:00Z"]
    table, new = mark_first_seen(rows(("f1", "x")), before, "2026-12-09T00:00:00Z")
    assert table[FIRST_SEEN].tolist() == ["2026-12-01T00:00:00Z"] and not new.any()


# ---------------------------------------------------------------------------------------- one folder

def break_frame(folder, name: str) -> None:
    (folder / "left" / f"{name}.png").write_bytes(b"not a png at all")


def test_a_frame_that_stays_broken_exits_1_once_with_accept_known(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    break_frame(inp, "f1")
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 1, r.output                      # the first night: new
    first = pd.read_csv(out / "failures.csv", dtype=str)
    assert first["frame"].tolist() == ["f1"] and first[FIRST_SEEN].str.match(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ").all()
    first.loc[0, FIRST_SEEN] = "2026-12-01T02:00:00Z"      # as if it broke a while ago
    first.to_csv(out / "failures.csv", index=False)

    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 0, r.output                      # the same failure again: accepted, still listed
    assert "accepted (--accept-known)" in r.output
    again = pd.read_csv(out / "failures.csv", dtype=str)
    assert again[["frame", FIRST_SEEN]].values.tolist() == [["f1", "2026-12-01T02:00:00Z"]]
    result = json.loads((out / "run.json").read_text())["result"]
    assert result["failed"] == 1 and result["new_problems"] == 0 and result["accept_known"] is True
    assert sorted(pd.read_csv(out / "frames.csv")["frame"]) == ["f0", "f2"]

    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 1   # without the option: as always

    break_frame(inp, "f2")                                  # a new failure beside the old one
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 1, r.output
    t = pd.read_csv(out / "failures.csv", dtype=str).set_index("frame")[FIRST_SEEN]
    assert t["f1"] == "2026-12-01T02:00:00Z" and t["f2"] != t["f1"]
    assert json.loads((out / "run.json").read_text())["result"]["new_problems"] == 1


def test_a_mended_frame_is_dropped_and_breaking_again_is_new(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    good = (inp / "left" / "f1.png").read_bytes()
    break_frame(inp, "f1")
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 1
    (inp / "left" / "f1.png").write_bytes(good)
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 0 and pd.read_csv(out / "failures.csv").empty
    assert sorted(pd.read_csv(out / "frames.csv")["frame"]) == ["f0", "f1", "f2"]     # retried, and measured
    break_frame(inp, "f1")                                  # no longer in failures.csv: new again
    assert invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known").exit_code == 1


def test_a_dry_run_with_accept_known_exits_0_on_a_skipped_input_listed_before(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    (inp / "right" / "f2.png").unlink()                     # f2 has no twin: a skipped input
    assert invoke("width", inp, "-d", coco, "-o", out, "--dry-run").exit_code == 1
    assert invoke("width", inp, "-d", coco, "-o", out, "--dry-run", "--accept-known").exit_code == 1   # not seen yet
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 1
    r = invoke("width", inp, "-d", coco, "-o", out, "--dry-run", "--accept-known")
    assert r.exit_code == 0 and "accepted (--accept-known)" in r.output
    assert invoke("width", inp, "-d", coco, "-o", out, "--dry-run").exit_code == 1
    assert invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known").exit_code == 0


def test_a_relative_input_and_an_absolute_one_and_force_see_the_same_failure(tmp_path, monkeypatch):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    break_frame(inp, "f1")
    monkeypatch.chdir(tmp_path)
    assert invoke("width", "in", "-d", "in/detections.json", "-o", "out", "-q").exit_code == 1
    fail = pd.read_csv(out / "failures.csv", dtype=str)
    assert fail["file"].tolist() == [str(inp / "left" / "f1.png")]          # absolute, whatever was typed
    r = invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 0, r.output
    assert invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known", "--force").exit_code == 0
    assert pd.read_csv(out / "failures.csv", dtype=str)[FIRST_SEEN].tolist() == fail[FIRST_SEEN].tolist()


def test_a_temporary_file_name_in_an_error_is_given_as_the_file_it_stands_for():
    from phenocli.atomic import without_temp_names
    assert (without_temp_names("[Errno 13] Permission denied: '/o/stalks/.f0.csv.hxl_ev9w.tmp'")
            == "[Errno 13] Permission denied: '/o/stalks/f0.csv'")
    assert without_temp_names("/o/.run.json.ab12cd34.tmp and .x.tmp") == "/o/run.json and .x.tmp"


def test_a_dry_run_foresees_a_frame_without_disparity_as_known_only_when_listed_so(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    (inp / "disparity" / "f1.npy").unlink()            # width alone (no disparity stage) cannot do f1
    pipe = tmp_path / "width_only.yaml"
    pipe.write_text("name: width_only\nstages:\n  - width: {}\n")
    args = ("run", pipe, inp, "-d", coco, "-o", out)
    assert invoke(*args, "--dry-run", "--accept-known").exit_code == 1
    assert invoke(*args, "-q").exit_code == 1
    assert pd.read_csv(out / "failures.csv")["problem"][0].startswith("no disparity:")
    assert invoke(*args, "--dry-run", "--accept-known").exit_code == 0
    fail = pd.read_csv(out / "failures.csv", dtype=str)
    fail.loc[0, "problem"] = "something else"          # the same frame, listed for another problem
    fail.to_csv(out / "failures.csv", index=False)
    assert invoke(*args, "--dry-run", "--accept-known").exit_code == 1


# ---------------------------------------------------------------------------------------- a drive

def test_a_drive_accepts_a_known_bad_row_and_known_bad_frames_but_not_new_ones(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    (drive / "row_c" / "left").mkdir(parents=True)          # never arrives
    break_frame(drive / "row_b", "f0")
    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 1, r.output
    fail = pd.read_csv(out / "failures.csv", dtype=str).set_index("source")
    assert sorted(s.rsplit("/", 1)[-1] for s in fail.index) == ["row_b", "row_c"]
    f0_seen = pd.read_csv(out / "row_b" / "failures.csv", dtype=str)[FIRST_SEEN].tolist()
    fail[FIRST_SEEN] = "2026-12-01T02:00:00Z"
    fail.reset_index().to_csv(out / "failures.csv", index=False)

    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 0, r.output
    assert "accepted (--accept-known)" in r.output
    again = pd.read_csv(out / "failures.csv", dtype=str)
    assert len(again) == 2 and (again[FIRST_SEEN] == "2026-12-01T02:00:00Z").all()
    assert not (out / BATCH_LAST_FAILURES).exists()         # kept only while a batch runs
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 1

    break_frame(drive / "row_b", "f2")                      # a new frame lost in a row already listed
    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 1, r.output
    row_b = pd.read_csv(out / "row_b" / "failures.csv", dtype=str).set_index("frame")[FIRST_SEEN]
    assert sorted(row_b.index) == ["f0", "f2"] and [row_b["f0"]] == f0_seen
    assert json.loads((out / "row_b" / "run.json").read_text())["result"]["new_problems"] == 1


def test_a_batch_stopped_before_it_wrote_failures_keeps_the_last_ones_for_the_next(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    (drive / "row_c" / "left").mkdir(parents=True)
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 1
    # as a batch killed after it began: begin_batch moved failures.csv aside and nothing replaced it
    last = pd.read_csv(out / "failures.csv", dtype=str)
    last[FIRST_SEEN] = "2026-12-01T02:00:00Z"
    last.to_csv(out / BATCH_LAST_FAILURES, index=False)
    (out / "failures.csv").unlink()
    assert invoke("width", drive, "-d", coco, "-o", out, "--dry-run", "--accept-known").exit_code == 0
    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 0, r.output
    assert pd.read_csv(out / "failures.csv", dtype=str)[FIRST_SEEN].tolist() == ["2026-12-01T02:00:00Z"]
    assert not (out / BATCH_LAST_FAILURES).exists()


def test_a_new_row_beside_a_known_one_and_a_known_row_that_fails_otherwise_are_new(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    write_input_folder(drive / "row_b")
    (drive / "row_c" / "left").mkdir(parents=True)
    args = ("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert invoke(*args).exit_code == 1
    assert invoke(*args).exit_code == 0
    (drive / "row_d" / "left").mkdir(parents=True)           # another row that cannot be run
    assert invoke(*args).exit_code == 1
    assert invoke(*args).exit_code == 0
    break_frame(drive / "row_b", "f0")
    assert invoke(*args).exit_code == 1                      # row_b loses a frame
    assert invoke(*args).exit_code == 0
    for name in ("f0", "f1", "f2"):                          # then cannot be run at all
        (drive / "row_b" / "left" / f"{name}.png").unlink()
    assert invoke("width", drive, "-d", coco, "-o", out, "--dry-run", "--accept-known").exit_code == 1
    assert invoke(*args).exit_code == 1


def test_a_row_that_loses_fewer_frames_keeps_its_batch_row_and_time(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    good = (drive / "row_a" / "left" / "f2.png").read_bytes()
    break_frame(drive / "row_a", "f0")
    break_frame(drive / "row_a", "f2")
    args = ("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert invoke(*args).exit_code == 1
    fail = pd.read_csv(out / "failures.csv", dtype=str)
    assert fail["problem"][0].startswith("2 frame(s)")
    fail[FIRST_SEEN] = "2026-12-01T02:00:00Z"
    fail.to_csv(out / "failures.csv", index=False)
    (drive / "row_a" / "left" / "f2.png").write_bytes(good)  # one of the two mended
    r = invoke(*args)
    assert r.exit_code == 0, r.output
    fail = pd.read_csv(out / "failures.csv", dtype=str)
    assert fail["problem"][0].startswith("1 frame(s)") and fail[FIRST_SEEN][0] == "2026-12-01T02:00:00Z"


def test_a_batch_where_nothing_could_run_exits_2_even_when_known(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    write_input_folder(drive / "row_a")
    for name in ("f0", "f1", "f2"):
        (drive / "row_a" / "left" / f"{name}.png").unlink()
    (drive / "row_c" / "left").mkdir(parents=True)
    coco = drive / "row_a" / "detections.json"
    assert invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known").exit_code == 2
    assert invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known").exit_code == 2


def test_a_batch_failures_csv_of_an_earlier_version_is_still_the_batchs(tmp_path):
    drive, out = tmp_path / "drive", tmp_path / "out"
    coco = write_input_folder(drive / "row_a")
    (drive / "row_c" / "left").mkdir(parents=True)
    assert invoke("width", drive, "-d", coco, "-o", out, "-q").exit_code == 1
    old = pd.read_csv(out / "failures.csv").drop(columns=[FIRST_SEEN])
    old.to_csv(out / "failures.csv", index=False)           # as the version before wrote it
    r = invoke("width", drive, "-d", coco, "-o", out, "-q", "--accept-known")
    assert r.exit_code == 0, r.output
    assert list(pd.read_csv(out / "failures.csv").columns) == ["source", "stage", "problem", FIRST_SEEN]


def test_a_runs_failures_csv_of_an_earlier_version_is_matched_and_given_the_column(tmp_path):
    inp, out = tmp_path / "in", tmp_path / "out"
    coco = write_input_folder(inp)
    break_frame(inp, "f1")
    assert invoke("width", inp, "-d", coco, "-o", out, "-q").exit_code == 1
    pd.read_csv(out / "failures.csv").drop(columns=[FIRST_SEEN]).to_csv(out / "failures.csv", index=False)
    assert invoke("width", inp, "-d", coco, "-o", out, "-q", "--accept-known").exit_code == 0
    assert pd.read_csv(out / "failures.csv", dtype=str)[FIRST_SEEN].str.endswith("Z").all()


# ---------------------------------------------------------------------------------------- stems

def test_stems_accepts_an_image_that_stays_broken(tmp_path):
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    for i in range(2):
        img = np.full((120, 160, 3), 10, np.uint8)
        img[5:115, 40 + 30 * i:50 + 30 * i] = (40, 170, 60)
        cv2.imwrite(str(images / f"img{i}.png"), img)
    (images / "img2.png").write_bytes(b"broken")
    args = ("stems", images, "--out", out, "--method", "dem", "-q")
    assert invoke(*args, "--accept-known").exit_code == 1
    fail = pd.read_csv(out / "failures.csv", dtype=str)
    assert fail["frame"].tolist() == ["img2"] and fail[FIRST_SEEN].iloc[0]
    r = invoke(*args, "--accept-known")
    assert r.exit_code == 0 and "accepted (--accept-known)" in r.output
    assert pd.read_csv(out / "failures.csv", dtype=str)[FIRST_SEEN].tolist() == fail[FIRST_SEEN].tolist()
    assert invoke(*args).exit_code == 1


# ---------------------------------------------------------------------------------------- bags

def test_a_cut_bag_is_reported_once_alone_and_in_a_folder_of_bags(tmp_path):
    from phenocli.bags.writer import write_stereo_bag
    from test_bags import _ros1_bag, cameras, cut_copy, frames
    (tmp_path / "drives").mkdir()
    cut = cut_copy(_ros1_bag(tmp_path)[0], tmp_path / "drives" / "cut.bag")
    drives = cut.parent
    one = ("disparity", cut, "--out", tmp_path / "one", "-q", "--accept-known")
    assert invoke(*one).exit_code == 1
    r = invoke(*one)
    assert r.exit_code == 0 and "accepted (--accept-known)" in r.output
    assert pd.read_csv(tmp_path / "one" / "failures.csv", keep_default_na=False)["stage"].tolist() == ["extract"]
    assert invoke("disparity", cut, "--out", tmp_path / "one", "--dry-run", "--accept-known").exit_code == 0
    assert invoke("disparity", cut, "--out", tmp_path / "one", "--dry-run").exit_code == 1
    write_stereo_bag(drives / "good.bag", frames(2), storage="ros1", cameras=cameras())
    many = ("disparity", drives, "--out", tmp_path / "many", "-q", "--accept-known")
    assert invoke(*many).exit_code == 1
    assert invoke("disparity", drives, "--out", tmp_path / "many", "--dry-run", "--accept-known").exit_code == 0
    r = invoke(*many)
    assert r.exit_code == 0, r.output
    assert pd.read_csv(tmp_path / "many" / "failures.csv")["source"].tolist() == [str(cut)]
    assert invoke("disparity", drives, "--out", tmp_path / "many", "-q").exit_code == 1


def test_stems_on_a_folder_of_bags_reports_a_cut_bag_once(tmp_path):
    from test_bags import cut_copy
    from test_stems_bags import realsense_bag
    bags = tmp_path / "bags"
    bags.mkdir()
    realsense_bag(bags / "good.bag", n=2)
    whole = realsense_bag(tmp_path / "rs.bag", n=6)
    cut_copy(whole, bags / "cut.bag")
    args = ("stems", bags, "--out", tmp_path / "out", "--method", "dem", "-q")
    assert invoke(*args, "--accept-known").exit_code == 1
    fail = pd.read_csv(tmp_path / "out" / "failures.csv", dtype=str)
    assert fail["source"].tolist() == [str(bags / "cut.bag")] and fail[FIRST_SEEN][0]
    r = invoke(*args, "--accept-known")
    assert r.exit_code == 0, r.output
    assert pd.read_csv(tmp_path / "out" / "failures.csv", dtype=str)[FIRST_SEEN].tolist() == fail[FIRST_SEEN].tolist()
    assert not (tmp_path / "out" / BATCH_LAST_FAILURES).exists()
    assert invoke(*args).exit_code == 1
