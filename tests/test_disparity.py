"""Tests of the disparity stage (phenocli.stages.disparity) and its file I/O."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from phenocli.disparity_io import (check_shape, read_depth_png, read_disparity,
                                   write_disparity_npy, write_pfm)
from phenocli.errors import PhenoError
from phenocli.geometry import depth_from_disparity
from phenocli.stages.disparity import DEFAULTS, compute_disparity, estimate_row_offset, validate_params

REPO = Path(__file__).resolve().parents[1]
IUHM = (REPO / ".." / "shared" / "data" / "stereo" / "iuhm_plant").resolve()

UP = 4  # the synthetic texture is defined on a 4x finer grid and sampled with a cubic


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    """Smooth random texture (float32, ~1.2 px correlation length at image scale)."""
    rng = np.random.default_rng(seed)
    t = cv2.resize(rng.random((h * UP // 2, w * UP // 2), dtype=np.float32), (w * UP, h * UP),
                   interpolation=cv2.INTER_CUBIC)
    t = cv2.GaussianBlur(t, (0, 0), 1.2 * UP)
    return (t - t.mean()) / t.std() * 50 + 128


def _sample(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    img = cv2.remap(tex, (x * UP).astype(np.float32), (y * UP).astype(np.float32), cv2.INTER_CUBIC)
    return img.clip(0, 255).round().astype(np.uint8)


def plane_pair(h: int, w: int, a: float, b: float = 0.0, c: float = 0.0, seed: int = 0):
    """Textured plane with left-frame disparity d = a + b*x + c*y (exact, fractional).

    Right pixel (xr, y) shows the point of left pixel xl with xl - d(xl, y) = xr.
    Returns (left, right, ground truth float32).
    """
    tex = _texture(h + 8, w + 96, seed)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    left = _sample(tex, xs + 48, ys + 4)
    xl = (xs + a + c * ys) / (1 - b)
    right = _sample(tex, xl + 48, ys + 4)
    return left, right, (a + b * xs + c * ys).astype(np.float32)


def _interior(gt: np.ndarray, margin: int = 6) -> np.ndarray:
    """Pixels away from the image borders and the unmatched left strip (x < d)."""
    h, w = gt.shape
    m = np.zeros_like(gt, dtype=bool)
    m[margin:h - margin, margin:w - margin] = True
    m &= np.arange(w)[None, :] >= gt + margin
    return m


SMALL = {"num_disparities": 48}


# ----------------------------------------------------------------------------- accuracy

@pytest.mark.parametrize("a,b,c", [(17.3, 0.0, 0.0), (21.6, 0.03, -0.02)], ids=["shift", "slanted"])
def test_known_disparity_within_quarter_pixel(a, b, c):
    left, right, gt = plane_pair(240, 320, a, b, c, seed=1)
    inner = _interior(gt)

    disp = compute_disparity(left, right, SMALL)
    assert disp.dtype == np.float32 and disp.shape == gt.shape
    ok = inner & np.isfinite(disp)
    assert ok.sum() >= 0.95 * inner.sum()
    err = np.abs(disp - gt)[ok]
    assert err.max() < 0.25
    assert err.mean() < 0.05

    # The refinement must beat SGBM's own 1/16-px (pixel-locked) output on the same pixels.
    sgbm_only = compute_disparity(left, right, {**SMALL, "subpixel": False})
    both = ok & np.isfinite(sgbm_only)
    assert np.abs(disp - gt)[both].mean() < 0.5 * np.abs(sgbm_only - gt)[both].mean()


def _layered_pair(h: int = 200, w: int = 320, d_bg: float = 8.0, d_fg: float = 30.0,
                  fg_cols: tuple[int, int] = (150, 200)):
    """Background at d_bg with a fronto-parallel block at d_fg over fg_cols (left frame)."""
    bg = _texture(h, w + 64, seed=3)
    fg = _texture(h, w + 64, seed=4)
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x0, x1 = fg_cols
    left = _sample(bg, xs + 32, ys)
    left_fg = _sample(fg, xs + 32, ys)
    left[:, x0:x1] = left_fg[:, x0:x1]
    right = _sample(bg, xs + d_bg + 32, ys)
    right_fg = _sample(fg, xs + d_fg + 32, ys)
    on_fg = (xs + d_fg >= x0) & (xs + d_fg < x1)
    right[on_fg] = right_fg[on_fg]
    gt = np.full((h, w), d_bg, np.float32)
    gt[:, x0:x1] = d_fg
    return left, right, gt


def test_left_only_region_is_nan_after_lr_check():
    d_bg, d_fg, (x0, x1) = 8.0, 30.0, (150, 200)
    left, right, gt = _layered_pair(d_bg=d_bg, d_fg=d_fg, fg_cols=(x0, x1))
    # SGBM's own one-way check, uniqueness test and speckle filter also drop occluded
    # pixels; turn them off so that what is asserted here is the LR check's own doing.
    params = {**SMALL, "disp12_max_diff": 1000, "uniqueness_ratio": 0, "speckle_window": 0}
    disp = compute_disparity(left, right, params)

    # Background just left of the block is hidden behind it in the right view.
    occluded = (slice(10, -10), slice(x0 - int(d_fg - d_bg) + 2, x0 - 2))
    assert np.isnan(disp[occluded]).mean() > 0.9
    unchecked = compute_disparity(left, right, {**params, "lr_check": False})
    assert np.isnan(unchecked[occluded]).mean() < 0.5

    # With the default filters: the occluded strip and the left border, where x < d
    # has no match in the right image at all, are NaN; visible surfaces are found.
    disp = compute_disparity(left, right, SMALL)
    assert np.isnan(disp[occluded]).mean() > 0.9
    assert np.isnan(disp[:, :int(d_bg) - 1]).all()
    fg = disp[10:-10, x0 + 4:x1 - 4]
    bg = disp[10:-10, x1 + 4:-10]
    assert np.nanmedian(np.abs(fg - d_fg)) < 0.1 and np.isfinite(fg).mean() > 0.95
    assert np.nanmedian(np.abs(bg - d_bg)) < 0.1 and np.isfinite(bg).mean() > 0.95


def test_flat_regions_have_no_disparity():
    # A constant frame matches at every disparity alike: SGBM alone reported 0 px (infinitely far)
    flat = np.full((80, 160), 128, np.uint8)
    assert np.isnan(compute_disparity(flat, flat.copy(), SMALL)).all()
    # a clipped patch inside a textured plane: its interior is NaN, the texture keeps its 12.4 px
    left, right, gt = plane_pair(120, 200, 12.4, seed=5)
    left[40:80, 100:160] = 255
    right[40:80, 100 - 12:160 - 12] = 255
    disp = compute_disparity(left, right, SMALL)
    assert np.isnan(disp[44:76, 104:156]).all()
    inner = _interior(gt)
    inner[36:84, 96:164] = False
    assert np.nanmedian(np.abs(disp - gt)[inner]) < 0.05 and np.isfinite(disp[inner]).mean() > 0.9


def test_bgr_input_and_full_width_search():
    left, right, gt = plane_pair(120, 200, 12.4, seed=5)
    bgr = compute_disparity(cv2.cvtColor(left, cv2.COLOR_GRAY2BGR), cv2.cvtColor(right, cv2.COLOR_GRAY2BGR), SMALL)
    inner = _interior(gt)
    assert np.nanmedian(np.abs(bgr - gt)[inner]) < 0.05
    # SGBM alone leaves the first min+num disparities columns empty; we match from x = d on.
    assert np.isfinite(bgr[10:-10, 20:48]).mean() > 0.95


def test_row_offset_auto_recovers_vertical_misalignment():
    left, right, gt = plane_pair(200, 320, 15.2, seed=6)
    assert abs(estimate_row_offset(left, right)) < 0.1  # rectified: nothing to undo
    # Right image content moved down by 2.5 rows: right row y + 2.5 matches left row y.
    shifted = cv2.warpAffine(right, np.float32([[1, 0, 0], [0, 1, 2.5]]), right.shape[::-1],
                             borderMode=cv2.BORDER_REPLICATE)
    # Phase correlation's sub-pixel peak is pulled a little toward whole pixels;
    # a residual of a few tenths of a row is harmless to block matching.
    assert abs(estimate_row_offset(left, shifted) - 2.5) < 0.3
    inner = _interior(gt, margin=10)
    fixed = compute_disparity(left, shifted, {**SMALL, "row_offset": "auto"})
    assert np.nanmedian(np.abs(fixed - gt)[inner]) < 0.05
    assert np.isfinite(fixed[inner]).mean() > 0.95


def test_mismatched_images_raise():
    a = np.zeros((20, 30), np.uint8)
    with pytest.raises(ValueError, match="right image"):
        compute_disparity(a, np.zeros((20, 31), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        compute_disparity(a.astype(np.float32), a.astype(np.float32))


# ----------------------------------------------------------------------------- parameters

def test_defaults_are_valid():
    assert validate_params(DEFAULTS) == []
    assert validate_params({}) == []


def test_validate_params_reports_every_problem():
    problems = validate_params({
        "num_disparities": 100, "block_size": 4, "mode": "fast", "lr_check": "yes",
        "p1": 40, "bogus": 1, "uniqueness_ratio": 1.5, "row_offset": "maybe",
    })
    text = "\n".join(problems)
    for needle in ("num_disparities", "block_size", "mode", "lr_check", "'p2'", "bogus",
                   "uniqueness_ratio", "row_offset"):
        assert needle in text, needle
    assert len(problems) == 8
    assert any("multiple of 16" in p for p in problems)
    # bool is not accepted where a count is expected.
    assert validate_params({"speckle_window": True})
    # P2 large enough to overflow OpenCV's 16-bit costs is caught up front.
    assert any("overflow" in p for p in validate_params({"p2": 512}))
    with pytest.raises(ValueError, match="block_size"):
        compute_disparity(np.zeros((8, 8), np.uint8), np.zeros((8, 8), np.uint8), {"block_size": 4})


def test_disparity_to_depth():
    z = depth_from_disparity(np.array([[69.3, 138.6, 0.0, np.nan, -1.0]], np.float32), 1155.0, 0.06)
    np.testing.assert_allclose(z[0, :2], [1.0, 0.5], rtol=1e-5)
    assert np.isnan(z[0, 2:]).all()
    assert depth_from_disparity(69.3, 1155.0, 0.06) == pytest.approx(1.0)      # a lone number too
    assert math.isnan(depth_from_disparity(0.0, 1155.0, 0.06))


def test_a_right_minus_left_map_is_refused_and_invalid_codes_are_not(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.uniform(20, 60, (40, 50)).astype(np.float32)
    np.save(tmp_path / "neg.npy", -d)
    with pytest.raises(PhenoError, match="neg.npy: 100% of the disparities are negative: a right-minus-left map"):
        read_disparity(tmp_path / "neg.npy")
    coded = d.copy()
    coded[:, :30] = -1.0                                               # "no match" written as -1
    np.save(tmp_path / "coded.npy", coded)
    assert (read_disparity(tmp_path / "coded.npy") == coded).all()
    np.save(tmp_path / "none.npy", np.full((40, 50), -16.0, np.float32))   # nothing matched at all
    assert (read_disparity(tmp_path / "none.npy") == -16).all()
    sparse = np.full((40, 50), -1.0, np.float32)                       # little matched, three invalid codes
    sparse[::7, ::9] = -2.0
    sparse[::11, ::5] = -3.0
    sparse[0, :20] = 80.0
    np.save(tmp_path / "sparse.npy", sparse)
    assert (read_disparity(tmp_path / "sparse.npy") == sparse).all()


# ----------------------------------------------------------------------------- file I/O

KNOWN = np.array([[1.5, 2.25, np.nan], [100.0, -3.0, 0.0]], np.float32)


def test_npy_round_trip_and_atomic(tmp_path):
    path = tmp_path / "sub" / "d.npy"
    write_disparity_npy(path, KNOWN)
    write_disparity_npy(path, KNOWN * 2)  # overwrite in place
    out = read_disparity(path)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, KNOWN * 2)
    assert sorted(p.name for p in path.parent.iterdir()) == ["d.npy"]  # no temp files left
    np.save(tmp_path / "f64.npy", KNOWN.astype(np.float64))
    assert read_disparity(tmp_path / "f64.npy").dtype == np.float32


def test_pfm_round_trip(tmp_path):
    write_pfm(tmp_path / "d.pfm", KNOWN)
    np.testing.assert_array_equal(read_disparity(tmp_path / "d.pfm"), KNOWN)


@pytest.mark.parametrize("order,scale", [(">f4", b"1.0"), ("<f4", b"-1.0")], ids=["big", "little"])
def test_pfm_both_endiannesses_bottom_up(tmp_path, order, scale):
    top_down = np.array([[1, 2, 3], [4, 5, np.inf]], np.float32)
    raw = b"Pf\n3 2\n" + scale + b"\n" + top_down[::-1].astype(order).tobytes()  # rows stored bottom-up
    (tmp_path / "x.pfm").write_bytes(raw)
    out = read_disparity(tmp_path / "x.pfm")
    np.testing.assert_array_equal(out[:, :], np.array([[1, 2, 3], [4, 5, np.nan]], np.float32))


def test_pfm_errors(tmp_path):
    (tmp_path / "rgb.pfm").write_bytes(b"PF\n1 1\n-1.0\n" + bytes(12))
    with pytest.raises(PhenoError, match="3 colour channels") as e:
        read_disparity(tmp_path / "rgb.pfm")
    assert "rgb.pfm" in str(e.value)
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 4\n-1.0\n" + bytes(20))
    with pytest.raises(PhenoError, match="truncated"):
        read_disparity(tmp_path / "short.pfm")
    (tmp_path / "junk.pfm").write_bytes(b"hello")
    with pytest.raises(PhenoError, match="not a PFM"):
        read_disparity(tmp_path / "junk.pfm")


def test_tiff_round_trip(tmp_path):
    for name in ("d.tif", "d.tiff"):
        assert cv2.imwrite(str(tmp_path / name), KNOWN)
        np.testing.assert_array_equal(read_disparity(tmp_path / name), KNOWN)


def test_depth_png(tmp_path):
    mm = np.array([[500, 1000], [0, 2000]], np.uint16)
    assert cv2.imwrite(str(tmp_path / "z.png"), mm)
    disp = read_depth_png(tmp_path / "z.png", fx=1155.0, baseline_m=0.06)
    assert disp.dtype == np.float32
    np.testing.assert_allclose(disp[[0, 0, 1], [0, 1, 1]], [138.6, 69.3, 34.65], rtol=1e-5)
    assert np.isnan(disp[1, 0])
    assert cv2.imwrite(str(tmp_path / "z8.png"), mm.astype(np.uint8))
    with pytest.raises(PhenoError, match="16-bit") as e:
        read_depth_png(tmp_path / "z8.png", 1155.0, 0.06)
    assert "z8.png" in str(e.value)


def test_bad_files_name_the_file(tmp_path):
    cases = {
        "missing.npy": None,
        "int.npy": np.zeros((4, 4), np.int16),
        "cube.npy": np.zeros((2, 4, 4), np.float32),
        "u8.tif": np.zeros((4, 4), np.uint8),
    }
    for name, arr in cases.items():
        path = tmp_path / name
        if arr is not None and name.endswith(".npy"):
            np.save(path, arr)
        elif arr is not None:
            cv2.imwrite(str(path), arr)
        with pytest.raises(PhenoError) as e:
            read_disparity(path)
        msg = str(e.value)
        assert name in msg and "\n" not in msg
    (tmp_path / "broken.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(PhenoError, match="broken.npy"):
        read_disparity(tmp_path / "broken.npy")
    (tmp_path / "broken.tif").write_bytes(b"not a tiff")
    with pytest.raises(PhenoError, match="broken.tif"):
        read_disparity(tmp_path / "broken.tif")
    (tmp_path / "d.txt").write_text("1 2")
    with pytest.raises(PhenoError, match="unsupported"):
        read_disparity(tmp_path / "d.txt")


def test_check_shape(tmp_path):
    path = tmp_path / "frame_0001.npy"
    check_shape(np.zeros((960, 1280), np.float32), (960, 1280, 3), path)  # fine
    with pytest.raises(PhenoError) as e:
        check_shape(np.zeros((80, 100), np.float32), (960, 1280, 3), path)
    assert str(e.value) == f"{path}: disparity is 100×80 but the image is 1280×960"


# ----------------------------------------------------------------------------- real data

@pytest.mark.skipif(not IUHM.is_dir(), reason=f"IUHM stereo data not found at {IUHM}")
def test_iuhm_beats_plain_sgbm():
    spec = importlib.util.spec_from_file_location("disparity_iuhm", REPO / "benchmarks" / "disparity_iuhm.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    left, right, gt = bench.load_frame("000", IUHM)
    plain = bench.metrics(bench.plain_sgbm(left, right), gt)
    ours = bench.metrics(compute_disparity(left, right, bench.IUHM_PARAMS), gt)
    assert ours["epe"] < plain["epe"]
    assert ours["epe_f"] < plain["epe_f"]  # also with holes filled: not just by dropping pixels


def test_row_offset_auto_is_not_fooled_by_a_repeated_texture():
    # frame_0006 of the example is rectified exactly; over the whole image phase correlation peaks
    # at a false 8 px vertical shift there (rows of leaves), which would halve the valid disparity
    import cv2
    from pathlib import Path
    ex = Path(__file__).resolve().parents[1] / "examples" / "sorghum_row"
    left, right = (cv2.imread(str(ex / side / "frame_0006.jpg")) for side in ("left", "right"))
    assert abs(estimate_row_offset(left, right)) < 0.5
    shifted = cv2.warpAffine(right, np.float32([[1, 0, 0], [0, 1, 2.5]]), (right.shape[1], right.shape[0]))
    assert abs(estimate_row_offset(left, shifted) - 2.5) < 0.3


def test_the_depth_unit_that_fits_the_stereo_pair_is_found():
    from constructed import CAM, depth_unit_pair
    from phenocli.disparity_io import better_depth_unit, depth_to_disparity, depth_unit_errors
    left, right, raw = depth_unit_pair(unit_mm=0.1)
    grey = [im[..., 0] for im in (left, right)]
    errors = depth_unit_errors(*grey, raw, CAM.fx, CAM.baseline_m)
    assert errors[0.1] < 1.0 and min(v for u, v in errors.items() if u != 0.1) > 10.0   # grey levels
    assert better_depth_unit(errors, 1.0) == 0.1 and better_depth_unit(errors, 0.1) is None
    # a unit whose disparities leave the image is judged only by a unit that clearly beats the rest:
    # a unit set ten times too small is found ...
    mm = depth_unit_errors(*grey, depth_unit_pair(unit_mm=1.0)[2], CAM.fx, CAM.baseline_m)
    assert better_depth_unit(mm, 0.1) == 1.0
    assert better_depth_unit({0.1: math.inf, 0.2: 13.2, 0.25: 12.0, 0.5: 11.0, 1.0: 0.8, 10.0: math.inf}, 0.1) == 1.0
    # ... but one finite unit alone (a pair textured on one side only) names nothing
    assert better_depth_unit({1.0: math.inf, 10.0: 15.0, 0.1: math.inf}, 1.0) is None
    # read at its unit, the disparities are the ones the pair was made with (whole pixels here)
    d = depth_to_disparity(raw, CAM.fx, CAM.baseline_m, 0.1)
    assert np.nanmax(np.abs(d - np.rint(d))) < 0.01
    # a pair the depth was not made from (uncorrelated images) fits no unit better than another
    rng = np.random.default_rng(3)
    noise = [rng.integers(0, 256, raw.shape, dtype=np.uint8) for _ in range(2)]
    assert better_depth_unit(depth_unit_errors(*noise, raw, CAM.fx, CAM.baseline_m), 1.0) is None


def test_a_pair_matches_far_better_the_right_way_round():
    from phenocli.stages.disparity import matched_fractions
    left, right, _ = plane_pair(240, 320, a=20.0, seed=3)
    given, mirrored = matched_fractions(left, right, {"num_disparities": 64}, scale=0.5)
    assert given > 0.8 and mirrored < 0.3
    given, mirrored = matched_fractions(right, left, {"num_disparities": 64}, scale=0.5)   # swapped
    assert mirrored > 0.8 and given < 0.3
    # a rig whose right rows sit 16 px lower, with its row_offset set: judged at that offset
    lower = np.roll(right, 16, axis=0)
    given, mirrored = matched_fractions(left, lower, {"num_disparities": 64, "row_offset": 16.0}, scale=0.5)
    assert given > 0.7 and mirrored < 0.3


@pytest.mark.skipif(not IUHM.is_dir(), reason=f"IUHM stereo data not found at {IUHM}")
def test_real_pairs_are_not_taken_for_swapped_ones_and_their_swaps_are():
    import benchmarks.disparity_iuhm as bench
    from phenocli.stages.disparity import matched_fractions
    for name in ("000", "060", "119"):
        left, right, _ = bench.load_frame(name, IUHM)
        given, mirrored = matched_fractions(left, right)
        assert not (mirrored >= 0.3 and mirrored > 2 * given), (name, given, mirrored)
        given, mirrored = matched_fractions(right, left)
        assert mirrored >= 0.3 and mirrored > 2 * given, (name, given, mirrored)
