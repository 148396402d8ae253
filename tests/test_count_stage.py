"""Counting on constructed rows: known stalk positions seen by overlapping frames."""


import numpy as np
import pandas as pd
import pytest

from phenocli.stages.count import count, covered_length, merge_views, same_frame_duplicates

FX, CX, W, B = 1000.0, 639.5, 1280, 0.06
DEPTH = 0.7
FOOT = W * DEPTH / FX - B  # 0.836 m of the 0.896 m in view is seen in stereo
D_ROW = FX * B / DEPTH  # the left image's first ~86 columns have no stereo match


def observe(stalk_x, frame_pos, rng, jitter=0.004):
    """stalks.csv rows: every stalk inside each frame's stereo footprint, with a few mm of position noise."""
    rows = []
    for k, pos in enumerate(frame_pos):
        lo, hi = pos + (D_ROW - 0.5 - CX) * DEPTH / FX, pos + (W - 0.5 - CX) * DEPTH / FX
        for sx in stalk_x:
            if lo <= sx < hi:
                rows.append({"frame": f"f{k}", "x_m": sx - pos + rng.normal(0, jitter),
                             "depth_m": DEPTH + rng.normal(0, 0.005), "width_mm": 15.0, "status": "ok", "score": 1.0})
    return pd.DataFrame(rows)


def test_without_positions_counts_per_footprint():
    rng = np.random.default_rng(0)
    # 50 stalks per metre along a row longer than the view: the frame counts the ones it sees in stereo
    stalks = observe(np.arange(-0.5, 1.5, 0.02), [0.4], rng, jitter=0.0005)
    frames = pd.DataFrame({"frame": ["f0"], "image_width": [W], "position_m": [np.nan]})
    res = count(stalks, frames, None, FX, CX, B, {})
    assert set(res) == {"frames"}
    f = res["frames"].iloc[0]
    assert f.n_stalks in (41, 42)           # 0.836 m / 0.02 m
    assert f.footprint_m == pytest.approx(FOOT, rel=0.01)
    # the density of the row, not of the whole image width (which would read 46-47 stalks/m)
    assert f.stalks_per_m == pytest.approx(50.0, rel=0.03)


def test_overlapping_frames_merge_to_the_true_row_count():
    rng = np.random.default_rng(1)
    # an irregular row: 10 stalks per metre on average, some clumps 4 cm apart, over 3 m
    gaps = rng.choice([0.04, 0.08, 0.12, 0.16], size=40)
    stalk_x = np.cumsum(gaps)
    stalk_x = stalk_x[stalk_x < 3.0]
    frame_pos = np.arange(0.45, 2.6, 0.25)  # 0.25 m steps: each stalk seen 3–4 times
    stalks = observe(stalk_x, frame_pos, rng)
    frames = pd.DataFrame({"frame": [f"f{k}" for k in range(len(frame_pos))], "image_width": W, "position_m": frame_pos})
    plots = pd.DataFrame({"plot_id": ["A", "B"], "start_m": [0.0, 1.5], "end_m": [1.5, 3.0]})
    res = count(stalks, frames, plots, FX, CX, B, {})
    tracks, table = res["row_stalks"], res["plots"]
    lo, hi = frame_pos[0] + (D_ROW - 0.5 - CX) * DEPTH / FX, frame_pos[-1] + (W - 0.5 - CX) * DEPTH / FX
    seen = stalk_x[(stalk_x >= lo) & (stalk_x < hi)]
    assert len(tracks) == len(seen)
    assert tracks["n_views"].min() >= 1 and tracks["n_views"].max() >= 3
    for pl in table.itertuples():
        truth = np.count_nonzero((seen >= pl.start_m) & (seen < pl.end_m))
        length = max(0.0, min(pl.end_m, hi) - max(pl.start_m, lo))
        assert pl.stalks == truth
        assert pl.length_m == pytest.approx(length, rel=2e-3)  # row depth is the median of noisy depths
        assert pl.stalks_per_m == pytest.approx(truth / length, rel=2e-3)
        assert pl.width_mm_median == pytest.approx(15.0)


def test_one_frame_never_merges_two_of_its_own_stalks():
    obs = pd.DataFrame({"frame": ["a", "a", "b"], "world_x_m": [1.00, 1.02, 1.01], "depth_m": [0.7, 0.7, 0.7],
                        "width_mm": [10.0, 12.0, 11.0]})
    tracks, label = merge_views(obs, 0.03, 0.08)
    assert len(tracks) == 2
    assert label[0] != label[1]


def test_a_stalk_boxed_twice_in_one_frame_counts_once():
    rng = np.random.default_rng(4)
    stalk_x = np.arange(0.05, 2.0, 0.08)  # 8 cm apart: never closer than the same-frame tolerance
    frame_pos = np.arange(0.45, 1.6, 0.25)
    stalks = observe(stalk_x, frame_pos, rng, jitter=0.002)
    # every third view gets a second, lower-scoring, unmeasured box a few mm to the side, as the
    # detector gives beside a nearer stalk
    extra = stalks.iloc[::3].assign(x_m=lambda d: d["x_m"] + 0.003, depth_m=lambda d: d["depth_m"] + 0.004,
                                    score=0.85, status="occluded_at_height", width_mm=np.nan)
    frames = pd.DataFrame({"frame": [f"f{k}" for k in range(len(frame_pos))], "image_width": W, "position_m": frame_pos})
    both = pd.concat([stalks, extra], ignore_index=True)
    on = {"same_frame_tol_m": 0.005}
    merged = count(both, frames, None, FX, CX, B, on)
    assert len(merged["row_stalks"]) == len(count(stalks, frames, None, FX, CX, B, on)["row_stalks"])
    assert merged["frames"]["n_duplicates"].sum() == len(extra)
    assert (merged["frames"]["n_stalks"].to_numpy() == stalks["frame"].value_counts()[merged["frames"]["frame"]].to_numpy()).all()
    assert merged["row_stalks"]["width_mm"].eq(15.0).all()  # the measured box of each pair is the one kept
    # with the merge switched off, each second box that no other frame's view can absorb adds a stalk
    off = count(both, frames, None, FX, CX, B, {})                  # the default: off
    assert len(off["row_stalks"]) > len(merged["row_stalks"])
    assert off["frames"]["n_duplicates"].sum() == 0


def test_same_frame_duplicates_keeps_measured_then_best_scoring_box():
    s = pd.DataFrame({"frame": ["a", "a", "a", "b", "a"], "x_m": [0.100, 0.104, 0.115, 0.101, 0.300],
                      "depth_m": [0.70, 0.70, 0.70, 0.70, 0.70], "score": [0.95, 0.90, 0.99, 0.80, 0.90],
                      "status": ["occluded_at_height", "ok", "ok", "ok", "ok"]})
    dup = same_frame_duplicates(s, 0.008, 0.02)
    # row 1 (measured) beats row 0 (higher score, unmeasured); row 2 is 11 mm from row 1: a neighbour;
    # a box of another frame and a far box are never touched
    assert list(dup) == [True, False, False, False, False]
    assert same_frame_duplicates(s, 0.0, 0.02).sum() == 0
    deeper = s.assign(depth_m=[0.70, 0.725, 0.70, 0.70, 0.70])  # 2.5 cm apart in depth: two stalks
    assert not same_frame_duplicates(deeper, 0.008, 0.02)[:2].any()


def test_covered_length_unions_overlaps():
    assert covered_length([(0, 1), (0.5, 1.5), (3, 4)], 0, 10) == pytest.approx(2.5)
    assert covered_length([(0, 1), (0.5, 1.5)], 1.0, 1.2) == pytest.approx(0.2)
    assert covered_length([], 0, 1) == 0.0


def test_stalks_of_the_row_behind_are_not_counted():
    rng = np.random.default_rng(2)
    front = observe(np.arange(0.05, 0.85, 0.1), [0.4], rng)
    behind = front.assign(depth_m=front["depth_m"] + 0.75, x_m=front["x_m"] + 0.03)  # the next row, 75 cm further
    frames = pd.DataFrame({"frame": ["f0"], "image_width": [W], "position_m": [0.4]})
    res = count(pd.concat([front, behind], ignore_index=True), frames, None, FX, CX, B, {})
    assert res["frames"].iloc[0].n_stalks == len(front)
    assert res["plots"].iloc[0].stalks == len(front)


def test_a_camera_facing_right_of_travel_places_views_backwards():
    rng = np.random.default_rng(3)
    stalk_x = np.cumsum(rng.uniform(0.05, 0.17, size=20))  # irregular, so wrongly placed views cannot line up
    frame_pos = np.arange(0.5, 1.6, 0.25)
    fwd = observe(stalk_x, frame_pos, rng)
    # the same drive seen by a camera facing the other side: image X runs against the travel
    flipped = fwd.assign(x_m=-fwd["x_m"])
    frames = pd.DataFrame({"frame": [f"f{k}" for k in range(len(frame_pos))], "image_width": W, "position_m": frame_pos})
    left = count(fwd, frames, None, FX, CX, B, {})
    right = count(flipped, frames, None, FX, CX, B, {"camera_looks": "right"})
    assert len(right["row_stalks"]) == len(left["row_stalks"])
    assert right["row_stalks"]["position_m"].to_numpy() == pytest.approx(left["row_stalks"]["position_m"].to_numpy())
    wrong = count(flipped, frames, None, FX, CX, B, {})
    assert len(wrong["row_stalks"]) > len(left["row_stalks"])  # views no longer meet


def test_a_view_whose_width_was_left_out_for_its_score_still_places_the_stalk():
    # three views of one stalk: two seen in full (one of them left unmeasured for a low score) and a
    # partly hidden one whose centre is 2 cm off; the position is the mean of the two full views
    obs = pd.DataFrame({"frame": ["a", "b", "c"], "world_x_m": [1.000, 1.004, 1.020], "depth_m": [0.7, 0.7, 0.7],
                        "width_mm": [15.0, np.nan, np.nan]})
    full = np.array([True, True, False])
    tracks, _ = merge_views(obs, 0.03, 0.08, full)
    assert len(tracks) == 1
    assert tracks.loc[0, "position_m"] == pytest.approx(1.002)
    assert tracks.loc[0, "width_mm"] == pytest.approx(15.0)       # the median of measured widths only
    tracks, _ = merge_views(obs, 0.03, 0.08)                       # default: views with a width
    assert tracks.loc[0, "position_m"] == pytest.approx(1.000)


def test_a_view_joins_the_track_whose_mean_moved_ahead_of_a_newer_one():
    # a0 and b28 are one stalk (mean 0.014 m), a10 a stalk behind it; c43 lies 0.029 m from the
    # first track's mean: it joins it, although a newer track (a10) was opened after that track began
    obs = pd.DataFrame({"frame": ["a", "a", "b", "c"], "world_x_m": [0.000, 0.010, 0.028, 0.043],
                        "depth_m": [0.70, 0.79, 0.70, 0.70], "width_mm": [15.0] * 4})
    tracks, label = merge_views(obs, 0.03, 0.08)
    assert len(tracks) == 2 and label[0] == label[2] == label[3] != label[1]


def test_a_frame_without_usable_disparity_covers_no_row():
    rng = np.random.default_rng(0)
    stalk_x = np.arange(0.05, 1.0, 0.1)
    stalks = observe(stalk_x, [0.4, 5.0], rng)           # frame f1 sees no stalk of the row ...
    blind = pd.DataFrame([{"frame": "f1", "x_m": 0.1, "depth_m": np.nan, "width_mm": np.nan,
                           "status": "no_disparity", "score": 1.0}])   # ... only a box without a depth
    frames = pd.DataFrame({"frame": ["f0", "f1"], "image_width": [W, W], "position_m": [0.4, 5.0]})
    res = count(pd.concat([stalks, blind], ignore_index=True), frames, None, FX, CX, B, {})
    ft = res["frames"].set_index("frame")
    assert np.isnan(ft.loc["f1", "start_m"]) and np.isnan(ft.loc["f1", "stalks_per_m"])
    row = res["plots"].iloc[0]
    stereo = (W - 0.5 - CX) * DEPTH / FX - (D_ROW - 0.5 - CX) * DEPTH / FX
    assert row["length_m"] == pytest.approx(stereo, rel=0.02)   # one frame's stretch, not two
