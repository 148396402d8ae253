"""The width stage on a constructed scene: flat ground 0.3 m below a level camera, one round stalk."""

import math

import numpy as np
import pytest

from phenocli.detections import Detection
from phenocli.stages.ground import fit_ground
from phenocli.stages.width import measure_frame

from constructed import CAM, CAM_HEIGHT, scene, traced_scene, with_mask


def test_ground_plane_is_found_at_camera_height():
    disp, mask, _ = scene()
    plane = fit_ground(disp, CAM.fx, CAM.fy, CAM.cx, CAM.cy, CAM.baseline_m, exclude=mask)
    assert plane is not None
    assert plane.normal[1] == pytest.approx(-1.0, abs=1e-3)
    assert plane.height_m(np.zeros(3)) == pytest.approx(CAM_HEIGHT, abs=0.002)


def test_width_read_at_set_height():
    disp, mask, det = scene(diameter_m=0.02)
    (row,), plane = measure_frame([with_mask(det, mask)], disp, CAM, {})
    assert row["status"] == "ok"
    assert row["width_mm"] == pytest.approx(20.0, abs=0.5)
    assert row["height_cm"] == pytest.approx(30.48, abs=1.0)
    assert row["depth_m"] == pytest.approx(0.99, abs=0.005)


def test_off_axis_stalk_tangent_beats_paper():
    from phenocli.geometry import width_tangent
    x0 = 1.0 * math.tan(math.radians(15))
    disp, mask, det = scene(diameter_m=0.02, x0=x0)
    (row,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {})
    # the mask is quantised to whole pixels: the stage must measure exactly its edges
    cols = np.nonzero(mask.any(0))[0]
    edges = ((cols[0] - 0.5, row["axis_y1"]), (cols[-1] + 0.5, row["axis_y1"]))
    expected = width_tangent(*edges, row["depth_m"], CAM.fx, CAM.fy, CAM.cx, CAM.cy, np.array([0, 1.0, 0])) * 1000
    assert row["width_mm"] == pytest.approx(expected, abs=0.05)
    assert row["width_mm"] == pytest.approx(20.0, abs=1.0)  # within a pixel of the truth
    # the paper's px·Z/f is too wide by about 1/cos(15°) off axis
    assert row["width_mm_paper"] / row["width_mm"] == pytest.approx(1 / math.cos(math.radians(15)), abs=0.01)
    (paper,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {"method": "paper"})
    assert paper["width_mm"] == pytest.approx(row["width_mm_paper"])


def test_two_boxes_on_one_stalk_give_one_width():
    import copy
    disp, mask, det = scene(diameter_m=0.02)
    hidden = copy.deepcopy(det)            # a lower-scoring box over the same pixels (a stalk hidden behind)
    hidden.det_id, hidden.score, hidden.x2 = 2, 0.6, det.x2 + 15
    rows, _ = measure_frame([with_mask(hidden, mask), with_mask(det, mask)], disp, CAM, {})
    assert [r["status"] for r in rows] == ["shared_axis", "ok"]
    assert math.isnan(rows[0]["width_mm"]) and rows[1]["width_mm"] == pytest.approx(20.0, abs=0.5)
    assert rows[0]["depth_m"] == pytest.approx(rows[1]["depth_m"])        # still located, for counting
    # a second stalk elsewhere in the frame keeps its own width
    disp2, mask2, det2 = scene(diameter_m=0.02, x0=0.2)
    both = np.where(mask2, disp2, disp)
    rows, _ = measure_frame([with_mask(det, mask), with_mask(det2, mask2)], both, CAM, {})
    assert [r["status"] for r in rows] == ["ok", "ok"]


def test_hidden_at_height_and_no_ground_and_no_disparity():
    disp, mask, det = scene()
    hidden = mask.copy()
    hidden[200:280] = False  # a leaf across the measurement height (rows ~235 ± 25)
    (row,), _ = measure_frame([with_mask(det, hidden)], disp, CAM, {})
    assert row["status"] == "not_visible_at_height"
    assert math.isnan(row["width_mm"])

    no_ground = disp.copy()
    no_ground[~mask] = np.nan
    (row,), plane = measure_frame([with_mask(scene()[2], mask)], no_ground, CAM, {})
    assert plane is None and row["status"] == "no_ground"
    assert row["width_mm"] == pytest.approx(20.0, abs=0.5)

    (row,), _ = measure_frame([with_mask(scene()[2], mask)], np.full_like(disp, np.nan), CAM, {})
    assert row["status"] == "no_disparity"


def test_box_only_detection_is_located_but_not_measured():
    disp, mask, det = scene()
    (row,), _ = measure_frame([det], disp, CAM, {})
    assert row["status"] == "no_mask"
    assert row["depth_m"] == pytest.approx(0.99, abs=0.01)
    assert row["x_m"] == pytest.approx(0.0, abs=0.003)


def test_a_box_wholly_outside_the_image_says_so(recwarn):
    disp, mask, det = scene()
    h, w = disp.shape
    outside = Detection(7, w + 20, 10, w + 50, 110, 0.9)        # right of the frame
    above = Detection(8, 10, -120, 40, -20, 0.9)                # above it
    rows, _ = measure_frame([det, outside, above], disp, CAM, {})
    assert [r["status"] for r in rows] == ["no_mask", "outside_image", "outside_image"]
    assert math.isnan(rows[1]["depth_m"]) and rows[1]["x1"] == w + 20
    assert not [w_ for w_ in recwarn if issubclass(w_.category, RuntimeWarning)]   # no numpy noise


def test_axes_a_few_rows_apart_over_the_same_columns_coincide():
    from phenocli.stages.width import _axes_coincide

    def row(x1, y1, x2, y2):
        return {"axis_x1": x1, "axis_y1": y1, "axis_x2": x2, "axis_y2": y2}

    a = row(1257.5, 339.0, 1272.5, 339.8)                       # 15 px wide
    assert _axes_coincide(a, row(1257.5, 348.0, 1272.5, 349.2))  # 9 px lower, same columns
    assert not _axes_coincide(a, row(1266.0, 339.0, 1290.0, 339.0))   # overlaps 6.5 of 15 px: a neighbour
    assert not _axes_coincide(a, row(1257.5, 370.0, 1272.5, 370.0))   # 31 px lower: beyond 1.5 widths


def test_row_medians_equal_numpys_median_to_the_bit():
    from phenocli.stages.width import _row_medians, _window
    rng = np.random.default_rng(3)
    values = rng.normal(100.0, 5.0, (40, 17)).astype(np.float32)
    use = rng.random((40, 17)) < 0.6
    use[0] = False                    # a row with nothing used
    use[1] = False
    use[1, 4] = True                  # one value
    use[2, :2] = True                 # an even count
    n, med = _row_medians(values, use)
    assert n.tolist() == use.sum(axis=1).tolist()
    assert np.isinf(med[0])
    for r in range(1, 40):
        assert med[r] == np.median(values[r][use[r]])
        assert med[r].dtype == np.float32
    region = np.zeros((30, 50), bool)
    region[5:9, 40:49] = True
    assert _window(region, margin=2) == (3, 11, 38, 50)     # clipped at the right edge
    assert _window(np.zeros((30, 50), bool), margin=2) == (0, 30, 0, 50)


def test_low_scoring_detection_is_located_but_its_width_left_out():
    disp, mask, det = scene(diameter_m=0.02)
    det.score = 0.9
    (row,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {"min_score": 0.95})
    assert row["status"] == "low_score"
    assert math.isnan(row["width_mm"]) and math.isnan(row["width_px"])
    assert row["depth_m"] == pytest.approx(0.99, abs=0.005)   # still located, so the count keeps it
    assert row["x_m"] == pytest.approx(0.0, abs=0.003)
    (row,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {"min_score": 0.9})
    assert row["status"] == "ok" and row["width_mm"] == pytest.approx(20.0, abs=0.5)


def test_sliver_beside_a_sheath_is_not_a_width():
    """A leaf sheath hides the stalk well beyond the reference rows around the set height, and the
    mask keeps only a 3 px sliver of the stalk's edge there (seed 101 frame_0004: 4.1 mm measured on
    a 16.1 mm stalk). Above and below, the stalk shows whole."""
    disp, mask, det = scene(diameter_m=0.02)
    cols = np.nonzero(mask.any(0))[0]
    assert cols.size >= 15                      # the stalk is wide enough for a sliver to be a small share
    sliver = mask.copy()
    sliver[100:380, : cols[-1] - 2] = False     # rows ~235 ± 25 are the band; ± 5 cm is about ± 40 rows
    (row,), _ = measure_frame([with_mask(det, sliver)], disp, CAM, {})
    assert row["status"] == "occluded_at_height"
    assert math.isnan(row["width_mm"])
    assert row["depth_m"] == pytest.approx(0.99, abs=0.005)    # still located, for counting
    # without the whole-mask share the sliver's 3 px would pass for the stalk's width
    (row,), _ = measure_frame([with_mask(det, sliver)], disp, CAM, {"min_stalk_share": 0.0})
    assert row["status"] == "ok" and row["width_px"] == pytest.approx(3.0, abs=0.6)
    # the stalk seen whole is measured as before
    (row,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {})
    assert row["status"] == "ok" and row["width_mm"] == pytest.approx(20.0, abs=0.5)


@pytest.mark.parametrize("invalid", [0.0, -1.0, np.nan])
def test_disparity_marked_invalid_with_zero_or_negative_is_no_disparity(invalid):
    # many tools write 0 or -1 where they found no match: that is no disparity, not a far stalk
    disp, mask, det = scene(diameter_m=0.02)
    d = disp.copy()
    d[mask & (np.arange(disp.shape[0])[:, None] < 150)] = invalid
    (row,), _ = measure_frame([with_mask(det, mask)], d, CAM, {})
    assert row["status"] == "ok"
    assert row["width_mm"] == pytest.approx(20.0, abs=0.5) and row["depth_m"] == pytest.approx(0.99, abs=0.005)


def test_a_stalk_cut_by_the_image_edge_has_no_width():
    from constructed import W
    from phenocli.detections import Detection
    x_edge = (W - 1 - CAM.cx) / CAM.fx                 # a 20 mm stalk centred on the last column
    disp, mask, det = scene(0.02, x0=x_edge)
    cols = np.nonzero(mask.any(0))[0]
    det = Detection(1, float(cols[0]), 0.0, float(W), det.y2, 1.0)
    (row,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {})
    assert row["status"] == "occluded_at_height" and math.isnan(row["width_mm"])   # it read 10.4 mm as ok
    # whole, a few pixels in from the edge, it is still measured
    disp, mask, det = scene(0.02, x0=(W - 14 - CAM.cx) / CAM.fx)
    (row,), _ = measure_frame([with_mask(det, mask)], disp, CAM, {})
    assert row["status"] == "ok" and row["width_mm"] == pytest.approx(20.0, abs=0.5)


@pytest.mark.parametrize("lean", [0.0, 10.0, 20.0, 25.0])
def test_a_leaning_stalk_is_measured_across_its_own_axis(lean):
    """A 20 mm stalk leaning in the image: the viewing rays are compared across the stalk's axis, not
    across the vertical (which took 1 − cos(lean) off: 18.2 mm at 20°)."""
    disp, mask, det, cam = traced_scene(lean_deg=lean)
    (row,), _ = measure_frame([det], disp, cam, {})
    assert row["status"] == "ok"
    assert row["width_mm"] == pytest.approx(20.0, abs=0.7)
    assert row["height_cm"] == pytest.approx(30.48, abs=0.3)


def test_a_band_cut_by_the_bottom_of_the_image_is_not_visible_at_height():
    """A level camera 0.6 m up sees the set height only in its last rows: the band is a sliver, which
    is "not visible at height", not "no valid axis"."""
    disp, mask, det, cam = traced_scene(cam_h=0.6)
    (row,), _ = measure_frame([det], disp, cam, {})
    assert row["status"] == "not_visible_at_height"


@pytest.mark.parametrize("tol", [0.4, 1.0])
def test_a_band_thinner_than_the_stalk_is_wide_still_gives_its_width(tol):
    """±0.4 cm is a band 13 px tall on a 33 px wide stalk: its ellipse lies on its side, and the
    angle limit dropped the axis (no_valid_axis); it is now fitted on 1.5 stalk widths of rows."""
    disp, mask, det, cam = traced_scene(diameter_m=0.02 if tol < 1 else 0.025)
    (row,), _ = measure_frame([det], disp, cam, {"height_tol_cm": tol})
    assert row["status"] == "ok"
    assert row["width_mm"] == pytest.approx(20.0 if tol < 1 else 25.0, abs=0.8)
    assert row["height_cm"] == pytest.approx(30.48, abs=1.5)


def test_an_overlay_label_beside_a_stalk_at_the_right_edge_is_drawn_whole():
    import cv2
    import pandas as pd

    from phenocli.detections import Detection
    from phenocli.overlays import draw_overlay

    def label_pixels(x0: int) -> int:
        """Green label pixels drawn for a stalk box at x0..x0+18 (the box's own lines left out)."""
        img = np.zeros((200, 400, 3), np.uint8)
        row = pd.DataFrame([{"status": "ok", "width_mm": 12.3, "axis_x1": x0 + 1.0, "axis_y1": 100.0,
                             "axis_x2": x0 + 17.0, "axis_y2": 100.0}])
        out = draw_overlay(img, [Detection(0, x0, 20, x0 + 18, 180, 1.0)], [None], row)
        green = (out[..., 1] > 60) & (out[..., 1] > out[..., 2])
        box = np.zeros((200, 400), np.uint8)
        cv2.rectangle(box, (x0, 20), (x0 + 17, 179), 1, 3)
        return int((green & (box == 0)).sum())

    # beside a stalk at the right edge it is moved in, not cut off at the image's edge
    assert label_pixels(380) >= 0.8 * label_pixels(100) > 50     # (it was 0: drawn past the edge)
