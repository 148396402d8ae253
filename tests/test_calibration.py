"""Tests for phenocli.calibration.

One camera pair is built by construction (known K, D, R, T), written in every accepted form,
and each load must give the same rectified intrinsics and baseline. Rectification is then
checked against geometry: 3-D points projected into the raw images must land, after
rectification, on equal rows with disparity fx*B/Z.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from phenocli.calibration import (
    FORM_OPENCV,
    FORM_RECTIFIED,
    FORM_ROS,
    StereoCalibration,
    load_calibration,
    write_ros_camera_info,
)
from phenocli.errors import PhenoError

W, H = 1280, 720


# --------------------------------------------------------------------------------------------
# The rig
# --------------------------------------------------------------------------------------------


class Rig:
    """Two cameras with different intrinsics, mild distortion and a ~1.4° relative rotation.

    OpenCV convention: X_right = R @ X_left + T, so a right camera 6 cm to the right of the
    left one has T_x = -0.06 m.
    """

    K1 = np.array([[1150.0, 0.0, 641.3], [0.0, 1148.2, 361.7], [0.0, 0.0, 1.0]])
    K2 = np.array([[1153.5, 0.0, 634.8], [0.0, 1151.9, 357.2], [0.0, 0.0, 1.0]])
    D1 = np.array([[-0.081, 0.052, 0.0006, -0.0004, 0.0]])
    D2 = np.array([[-0.076, 0.047, -0.0003, 0.0005, 0.0]])
    R = cv2.Rodrigues(np.array([0.012, -0.02, 0.008]))[0]
    T = np.array([[-0.06], [0.001], [0.0005]])

    def __init__(self) -> None:
        self.R1, self.R2, self.P1, self.P2, self.Q, _, _ = cv2.stereoRectify(
            self.K1, self.D1, self.K2, self.D2, (W, H), self.R, self.T, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0
        )
        # With CALIB_ZERO_DISPARITY the rectified baseline is the full camera distance |T|.
        self.baseline = float(np.linalg.norm(self.T))


@pytest.fixture(scope="module")
def rig() -> Rig:
    return Rig()


def write_ros_pair(directory: Path, rig: Rig) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    left, right = directory / "left.yaml", directory / "right.yaml"
    write_ros_camera_info(left, name="narrow_stereo/left", width=W, height=H, K=rig.K1, D=rig.D1, R=rig.R1, P=rig.P1)
    write_ros_camera_info(right, name="narrow_stereo/right", width=W, height=H, K=rig.K2, D=rig.D2, R=rig.R2, P=rig.P2)
    return left, right


def write_opencv(path: Path, rig: Rig, *, rectified: bool, size_style: str | None, T_scale=1.0, T_units=None) -> Path:
    """An OpenCV stereo file written by cv2.FileStorage (YAML or XML by the suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if size_style == "width_height":
        fs.write("image_width", W)
        fs.write("image_height", H)
    elif size_style in ("size", "imageSize"):
        fs.startWriteStruct(size_style, cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
        fs.write("", W)
        fs.write("", H)
        fs.endWriteStruct()
    for key, value in (("M1", rig.K1), ("D1", rig.D1), ("M2", rig.K2), ("D2", rig.D2), ("R", rig.R), ("T", rig.T * T_scale)):
        fs.write(key, value)
    if T_units is not None:
        fs.write("T_units", T_units)
    if rectified:
        P2 = rig.P2.copy()
        P2[:, 3] *= T_scale  # stereoRectify's P2 carries T's units
        for key, value in (("R1", rig.R1), ("R2", rig.R2), ("P1", rig.P1), ("P2", P2), ("Q", rig.Q)):
            fs.write(key, value)
    fs.release()
    return path


def write_opencv4_text(path: Path, rig: Rig) -> Path:
    """The same file as OpenCV 4's FileStorage writes it ('%YAML:1.0', imageSize as a sequence)."""

    def matrix(key: str, m: np.ndarray) -> str:
        data = ", ".join(repr(float(v)) for v in m.ravel())
        return f"{key}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n   dt: d\n   data: [ {data} ]\n"

    text = "%YAML:1.0\n---\n" + f"imageSize: [ {W}, {H} ]\n"
    for key, m in (("M1", rig.K1), ("D1", rig.D1), ("M2", rig.K2), ("D2", rig.D2), ("R", rig.R), ("T", rig.T)):
        text += matrix(key, m)
    text += 'T_units: "m"\n'
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def write_rectified(path: Path, rig: Rig, *, with_size: bool = True) -> Path:
    doc = {
        "fx": float(rig.P1[0, 0]),
        "fy": float(rig.P1[1, 1]),
        "cx": float(rig.P1[0, 2]),
        "cy": float(rig.P1[1, 2]),
        "baseline_m": float(-rig.P2[0, 3] / rig.P2[0, 0]),
    }
    if with_size:
        doc.update(image_width=W, image_height=H)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


# Each form: (writer returning the path to load, expected form, expected file names, needs rectification)
FORMS = {
    "ros_dir": (lambda d, rig: write_ros_pair(d, rig) and d, FORM_ROS, ["left.yaml", "right.yaml"], True),
    "ros_left_file": (lambda d, rig: write_ros_pair(d, rig)[0], FORM_ROS, ["left.yaml", "right.yaml"], True),
    "ros_right_file": (lambda d, rig: write_ros_pair(d, rig)[1], FORM_ROS, ["left.yaml", "right.yaml"], True),
    "opencv_yaml_full": (
        lambda d, rig: write_opencv(d / "stereo.yaml", rig, rectified=True, size_style="width_height") and d,
        FORM_OPENCV, ["stereo.yaml"], True,
    ),
    "opencv_yaml_computed": (
        lambda d, rig: write_opencv(d / "stereo.yml", rig, rectified=False, size_style="size"),
        FORM_OPENCV, ["stereo.yml"], True,
    ),
    "opencv_xml_full": (
        lambda d, rig: write_opencv(d / "stereo.xml", rig, rectified=True, size_style="imageSize") and d,
        FORM_OPENCV, ["stereo.xml"], True,
    ),
    "opencv_xml_computed": (
        lambda d, rig: write_opencv(d / "stereo.xml", rig, rectified=False, size_style="width_height"),
        FORM_OPENCV, ["stereo.xml"], True,
    ),
    "opencv4_yaml_text": (lambda d, rig: write_opencv4_text(d / "stereo.yml", rig) and d, FORM_OPENCV, ["stereo.yml"], True),
    # T in millimetres, and under the form-(c) file name: the form is found from the keys.
    "opencv_mm_as_calib_yaml": (
        lambda d, rig: write_opencv(d / "calib.yaml", rig, rectified=True, size_style="size", T_scale=1000.0, T_units="mm") and d,
        FORM_OPENCV, ["calib.yaml"], True,
    ),
    "opencv_cm_computed": (
        lambda d, rig: write_opencv(d / "stereo.yaml", rig, rectified=False, size_style="size", T_scale=100.0, T_units="cm"),
        FORM_OPENCV, ["stereo.yaml"], True,
    ),
    "rectified_calib_yaml": (lambda d, rig: write_rectified(d / "calib.yaml", rig) and d, FORM_RECTIFIED, ["calib.yaml"], False),
    # ... and a form-(c) file under a form-(b) name.
    "rectified_as_stereo_yaml": (lambda d, rig: write_rectified(d / "stereo.yaml", rig), FORM_RECTIFIED, ["stereo.yaml"], False),
}

RECTIFYING_FORMS = [name for name, spec in FORMS.items() if spec[3]]


def load_form(name: str, tmp_path: Path, rig: Rig) -> StereoCalibration:
    return load_calibration(FORMS[name][0](tmp_path / name, rig))


# --------------------------------------------------------------------------------------------
# All forms agree
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(FORMS))
def test_every_form_gives_the_same_rectified_camera(name, tmp_path, rig):
    _, form, file_names, needs = FORMS[name]
    calib = load_form(name, tmp_path, rig)

    assert calib.form == form
    assert calib.needs_rectification is needs
    assert [p.name for p in calib.files] == file_names
    assert calib.sha256 == hashlib.sha256(b"".join(p.read_bytes() for p in calib.files)).hexdigest()
    assert calib.image_size == (W, H)
    # the closed-form values: the rectified left camera of stereoRectify, baseline |T|
    assert calib.fx == pytest.approx(rig.P1[0, 0], abs=1e-9)
    assert calib.fy == pytest.approx(rig.P1[1, 1], abs=1e-9)
    assert calib.cx == pytest.approx(rig.P1[0, 2], abs=1e-9)
    assert calib.cy == pytest.approx(rig.P1[1, 2], abs=1e-9)
    assert calib.baseline_m == pytest.approx(rig.baseline, abs=1e-12)
    assert 0.0600 < calib.baseline_m < 0.0601
    if needs:
        for key in ("K1", "D1", "K2", "D2", "R1", "R2", "P1", "P2"):
            assert isinstance(getattr(calib, key), np.ndarray), key
        assert calib.P2[0, 3] == pytest.approx(-calib.fx * calib.baseline_m)  # metres, whatever T's unit
    else:
        assert calib.K1 is None and calib.P2 is None


def camera_calibration_text(name: str, K, D, R, P) -> str:
    """One camera's YAML exactly as ROS camera_calibration's calibrator.py formats it (5 decimals
    for K and P, 8 for R, '%8f' for D, matrices wrapped by numpy.array2string)."""

    def format_mat(x: np.ndarray, precision: int) -> str:
        text = np.array2string(x.reshape(-1), precision=precision, suppress_small=True, separator=", ")
        return "[%s]" % text.replace("[", "").replace("]", "").replace("\n", "\n        ")

    return "\n".join([
        f"image_width: {W}", f"image_height: {H}", f"camera_name: {name}",
        "camera_matrix:", "  rows: 3", "  cols: 3", "  data: " + format_mat(K, 5),
        "distortion_model: plumb_bob",
        "distortion_coefficients:", "  rows: 1", f"  cols: {D.size}", "  data: [%s]" % ", ".join("%8f" % x for x in D.flat),
        "rectification_matrix:", "  rows: 3", "  cols: 3", "  data: " + format_mat(R, 8),
        "projection_matrix:", "  rows: 3", "  cols: 4", "  data: " + format_mat(P, 5), "",
    ])


def test_reads_camera_calibration_output_verbatim(tmp_path, rig):
    (tmp_path / "left.yml").write_text(camera_calibration_text("narrow_stereo/left", rig.K1, rig.D1, rig.R1, rig.P1))
    (tmp_path / "right.yml").write_text(camera_calibration_text("narrow_stereo/right", rig.K2, rig.D2, rig.R2, rig.P2))
    calib = load_calibration(tmp_path)
    assert calib.form == FORM_ROS and calib.needs_rectification
    assert calib.fx == pytest.approx(rig.P1[0, 0], abs=1e-4)
    assert calib.cx == pytest.approx(rig.P1[0, 2], abs=1e-4)
    assert calib.baseline_m == pytest.approx(rig.baseline, rel=1e-6)


def test_to_dict_is_json_and_complete(tmp_path, rig):
    calib = load_form("ros_dir", tmp_path, rig)
    summary = json.loads(json.dumps(calib.to_dict()))
    assert summary["form"] == FORM_ROS
    assert [Path(p).name for p in summary["files"]] == ["left.yaml", "right.yaml"]
    assert summary["sha256"] == calib.sha256 and len(summary["sha256"]) == 64
    assert summary["image_size"] == [W, H]
    assert summary["baseline_m"] == pytest.approx(rig.baseline)
    assert {"fx", "fy", "cx", "cy", "needs_rectification"} <= summary.keys()


def test_sha256_changes_with_the_content(tmp_path, rig):
    a = load_calibration(write_rectified(tmp_path / "a" / "calib.yaml", rig))
    path = tmp_path / "b" / "calib.yaml"
    write_rectified(path, rig)
    path.write_text(path.read_text() + "# edited\n")
    assert load_calibration(path).sha256 != a.sha256


# --------------------------------------------------------------------------------------------
# Rectification geometry
# --------------------------------------------------------------------------------------------


def scene_points() -> np.ndarray:
    """3-D points in the raw left camera frame (metres), 0.5 to 2 m away, visible in both views."""
    # x/Z and y/Z on a grid (so every depth spans the same part of the image)
    u, v, z = (a.ravel() for a in np.meshgrid(np.linspace(-0.3, 0.3, 5), np.linspace(-0.2, 0.2, 4), [0.5, 0.8, 1.2, 2.0]))
    return np.stack([u * z, v * z, z], axis=1)


def project_raw(rig: Rig, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions of X in the raw (distorted, unrectified) left and right images."""
    left, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), rig.K1, rig.D1)
    right, _ = cv2.projectPoints(X, cv2.Rodrigues(rig.R)[0], rig.T, rig.K2, rig.D2)
    return left.reshape(-1, 2), right.reshape(-1, 2)


def project_rectified(calib: StereoCalibration, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed form: in the rectified frame (R1 @ X) both views are pinholes with the left's
    intrinsics, the right one shifted by the baseline along x. Returns left px, right px, Z."""
    Xr = X @ calib.R1.T
    Z = Xr[:, 2]
    left = np.stack([calib.fx * Xr[:, 0] / Z + calib.cx, calib.fy * Xr[:, 1] / Z + calib.cy], axis=1)
    right = left - np.stack([calib.fx * calib.baseline_m / Z, np.zeros_like(Z)], axis=1)
    return left, right, Z


def rectify_points(calib: StereoCalibration, left_px: np.ndarray, right_px: np.ndarray):
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    new_k = calib.P1[:3, :3]  # what rectify() uses for both views
    left = cv2.undistortPoints(left_px.reshape(-1, 1, 2), calib.K1, calib.D1, R=calib.R1, P=new_k, criteria=criteria)
    right = cv2.undistortPoints(right_px.reshape(-1, 1, 2), calib.K2, calib.D2, R=calib.R2, P=new_k, criteria=criteria)
    return left.reshape(-1, 2), right.reshape(-1, 2)


@pytest.mark.parametrize("name", RECTIFYING_FORMS)
def test_rectified_points_share_rows_and_give_true_disparity(name, tmp_path, rig):
    calib = load_form(name, tmp_path, rig)
    X = scene_points()
    raw_left, raw_right = project_raw(rig, X)
    assert np.all((raw_left >= 0) & (raw_left < [W, H])) and np.all((raw_right >= 0) & (raw_right < [W, H]))

    left, right = rectify_points(calib, raw_left, raw_right)
    expected_left, expected_right, Z = project_rectified(calib, X)

    assert np.abs(left[:, 1] - right[:, 1]).max() < 0.1  # rows agree
    disparity = left[:, 0] - right[:, 0]
    assert np.abs(disparity - calib.fx * calib.baseline_m / Z).max() < 0.1
    assert np.abs(left - expected_left).max() < 0.1 and np.abs(right - expected_right).max() < 0.1
    # and depth comes back from the disparity (0.1 px at 2 m is ~0.3 %)
    np.testing.assert_allclose(calib.depth_m(disparity), Z, rtol=5e-3)


def render_dots(points: np.ndarray, sigma: float = 1.6) -> np.ndarray:
    """A float32 image with a Gaussian dot (peak 1) centred on each sub-pixel point."""
    image = np.zeros((H, W), np.float32)
    r = int(4 * sigma) + 1
    for x, y in points:
        x0, y0 = int(round(x)), int(round(y))
        yy, xx = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
        image[yy, xx] += np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)).astype(np.float32)
    return image


def centroid_near(image: np.ndarray, point: np.ndarray, r: int = 7) -> np.ndarray:
    x0, y0 = int(round(point[0])), int(round(point[1]))
    patch = image[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1].astype(np.float64)
    yy, xx = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
    return np.array([(patch * xx).sum(), (patch * yy).sum()]) / patch.sum()


@pytest.mark.parametrize("name", ["ros_dir", "opencv_yaml_computed"])
def test_rectify_moves_dots_to_their_rectified_place(name, tmp_path, rig):
    calib = load_form(name, tmp_path, rig)
    X = scene_points()
    X = X[np.isclose(X[:, 2], 1.2)]  # one depth: dots well apart
    raw_left, raw_right = project_raw(rig, X)
    rect_left, rect_right = calib.rectify(render_dots(raw_left), render_dots(raw_right))
    assert rect_left.shape == (H, W) and rect_left.dtype == np.float32

    expected_left, expected_right, _ = project_rectified(calib, X)
    for image, expected in ((rect_left, expected_left), (rect_right, expected_right)):
        found = np.array([centroid_near(image, p) for p in expected])
        assert np.abs(found - expected).max() < 0.5

    # colour images and repeated calls (cached maps) work too
    colour = np.dstack([render_dots(raw_left)] * 3)
    again, _ = calib.rectify(colour, colour)
    assert again.shape == (H, W, 3)
    np.testing.assert_allclose(again[..., 1], rect_left, atol=1e-6)
    # a left image alone (a run that reads no depth) is rectified as it is in a pair
    alone, none = calib.rectify(render_dots(raw_left), None)
    assert none is None
    np.testing.assert_array_equal(alone, rect_left)


def test_no_calibration_leaves_images_as_they_are():
    from phenocli.calibration import FORM_NONE, no_calibration
    calib = no_calibration()
    img = np.zeros((37, 53, 3), np.uint8)
    out, right = calib.rectify(img, None)
    assert out is img and right is None and calib.image_size is None   # any size, frame after frame
    d = calib.to_dict()
    assert d["form"] == FORM_NONE and d["fx"] is None and d["baseline_m"] is None and d["files"] == []


def test_already_rectified_pair_is_returned_as_is(tmp_path, rig):
    calib = load_form("rectified_calib_yaml", tmp_path, rig)
    left, right = np.zeros((H, W), np.uint8), np.ones((H, W), np.uint8)
    out_left, out_right = calib.rectify(left, right)
    assert out_left is left and out_right is right


def test_rectified_file_without_size_takes_it_from_the_first_pair(tmp_path, rig):
    calib = load_calibration(write_rectified(tmp_path / "calib.yaml", rig, with_size=False))
    assert calib.image_size is None and calib.resolved
    image = np.zeros((H, W), np.uint8)
    calib.rectify(image, image)
    assert calib.image_size == (W, H)


def test_ros_pair_with_no_distortion_counts_as_rectified(tmp_path):
    K = np.array([[900.0, 0, 320], [0, 900.0, 240], [0, 0, 1]])
    P1 = np.hstack([K, np.zeros((3, 1))])
    P2 = P1.copy()
    P2[0, 3] = -900.0 * 0.12
    write_ros_camera_info(tmp_path / "left.yaml", name="l", width=640, height=480, K=K, D=np.zeros(5), R=np.eye(3), P=P1)
    write_ros_camera_info(tmp_path / "right.yaml", name="r", width=640, height=480, K=K, D=[], R=np.eye(3), P=P2)
    calib = load_calibration(tmp_path)
    assert not calib.needs_rectification and calib.P1 is None
    assert (calib.fx, calib.cx, calib.cy, calib.baseline_m) == (900.0, 320.0, 240.0, pytest.approx(0.12))


def test_opencv_file_without_size_rectifies_on_first_image(tmp_path, rig):
    calib = load_calibration(write_opencv(tmp_path / "stereo.yaml", rig, rectified=False, size_style=None))
    assert calib.image_size is None and not calib.resolved
    assert math.isnan(calib.fx)
    assert calib.baseline_m == pytest.approx(rig.baseline)  # known before the size
    with pytest.raises(PhenoError, match="image size"):
        calib.depth_m(np.array([10.0]))

    image = np.zeros((H, W), np.uint8)
    calib.rectify(image, image)
    assert calib.resolved and calib.image_size == (W, H)
    assert calib.fx == pytest.approx(rig.P1[0, 0], abs=1e-9)
    assert calib.cy == pytest.approx(rig.P1[1, 2], abs=1e-9)
    np.testing.assert_allclose(calib.P2, rig.P2, atol=1e-9)
    assert calib.to_dict()["fx"] == pytest.approx(rig.P1[0, 0])
    with pytest.raises(PhenoError, match="640x480"):  # the first image fixed the size
        small = np.zeros((480, 640), np.uint8)
        calib.rectify(small, small)


def test_rectify_refuses_other_sizes(tmp_path, rig):
    for name in ("ros_dir", "rectified_calib_yaml"):
        calib = load_form(name, tmp_path, rig)
        small = np.zeros((480, 640), np.uint8)
        with pytest.raises(PhenoError) as err:
            calib.rectify(small, small)
        assert err.value.path is None and "640x480" in str(err.value) and f"{W}x{H}" in str(err.value)
        with pytest.raises(PhenoError, match="right image"):
            calib.rectify(np.zeros((H, W), np.uint8), small)


def test_depth_m(tmp_path, rig):
    calib = load_form("rectified_calib_yaml", tmp_path, rig)
    d = np.array([[10.0, 0.0], [-3.0, np.nan]], dtype=np.float32)
    depth = calib.depth_m(d)
    assert depth.dtype == np.float32 and depth.shape == (2, 2)
    assert depth[0, 0] == pytest.approx(calib.fx * calib.baseline_m / 10.0, rel=1e-6)
    assert np.isnan(depth[0, 1]) and np.isnan(depth[1, 0]) and np.isnan(depth[1, 1])
    assert calib.depth_m(np.array([5, 0])).dtype == np.float64


def test_calibration_pickles_for_worker_processes(tmp_path, rig):
    calib = load_form("ros_dir", tmp_path, rig)
    image = np.zeros((H, W), np.uint8)
    calib.rectify(image, image)  # fills the map cache, which must not travel
    copy = pickle.loads(pickle.dumps(calib))
    assert copy.fx == calib.fx and copy.sha256 == calib.sha256
    out, _ = copy.rectify(image, image)
    assert out.shape == (H, W)


# --------------------------------------------------------------------------------------------
# write_ros_camera_info
# --------------------------------------------------------------------------------------------


def test_write_ros_camera_info_round_trip(tmp_path, rig):
    path = tmp_path / "cams" / "left.yaml"  # parent made on demand
    D = np.array([1e-5, -2.5e-7, 0.0, 3.0, 0.123456789012345678])
    write_ros_camera_info(path, name="narrow_stereo/left", width=W, height=H, K=rig.K1, D=D, R=rig.R1, P=rig.P1)
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == [
        "image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
        "distortion_coefficients", "rectification_matrix", "projection_matrix",
    ]
    assert doc["image_width"] == W and doc["image_height"] == H
    assert doc["camera_name"] == "narrow_stereo/left" and "camera_name: narrow_stereo/left\n" in path.read_text()
    assert doc["distortion_model"] == "plumb_bob"
    for key, expected in (("camera_matrix", rig.K1), ("distortion_coefficients", D.reshape(1, -1)),
                          ("rectification_matrix", rig.R1), ("projection_matrix", rig.P1)):
        block = doc[key]
        assert (block["rows"], block["cols"]) == expected.shape
        assert all(isinstance(v, float) for v in block["data"]), key  # no '1e-05' strings
        assert np.array_equal(np.array(block["data"]).reshape(expected.shape), expected), key  # exact

    # overwriting is atomic and leaves no temp files; names YAML would misread are quoted
    write_ros_camera_info(path, name="123", width=640, height=480, K=rig.K1, D=np.zeros(8), R=np.eye(3), P=rig.P1)
    doc = yaml.safe_load(path.read_text())
    assert doc["camera_name"] == "123" and doc["image_width"] == 640
    assert doc["distortion_model"] == "rational_polynomial"
    assert [p.name for p in path.parent.iterdir()] == ["left.yaml"]

    with pytest.raises(ValueError):
        write_ros_camera_info(path, name="x", width=W, height=H, K=np.eye(2), D=D, R=np.eye(3), P=rig.P1)


# --------------------------------------------------------------------------------------------
# Malformed input: one-line PhenoError naming the file
# --------------------------------------------------------------------------------------------


def ros_docs(rig: Rig, tmp_path: Path) -> tuple[dict, dict]:
    left, right = write_ros_pair(tmp_path / "src", rig)
    return yaml.safe_load(left.read_text()), yaml.safe_load(right.read_text())


def broken_ros(edit):
    """A case: write a ROS pair into calib/, let `edit(left_doc, right_doc)` break it, load calib/."""

    def make(tmp_path: Path, rig: Rig):
        left, right = ros_docs(rig, tmp_path)
        target = edit(left, right)  # returns 'left' or 'right': the file at fault
        directory = tmp_path / "calib"
        directory.mkdir()
        (directory / "left.yaml").write_text(yaml.safe_dump(left, sort_keys=False))
        (directory / "right.yaml").write_text(yaml.safe_dump(right, sort_keys=False))
        return directory, directory / f"{target}.yaml"

    return make


def set_data(block: dict, index: int, value) -> None:
    block["data"][index] = value


def broken_opencv(edit, name="stereo.yml"):
    """A case: an OpenCV stereo file written by FileStorage from `edit(values)`."""

    def make(tmp_path: Path, rig: Rig):
        values = {"image_width": W, "image_height": H, "M1": rig.K1, "D1": rig.D1, "M2": rig.K2, "D2": rig.D2,
                  "R": rig.R, "T": rig.T}
        edit(values, rig)
        path = tmp_path / name
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        for key, value in values.items():
            fs.write(key, value)
        fs.release()
        return path, path

    return make


def text_file(name: str, text: str | bytes):
    def make(tmp_path: Path, rig: Rig):
        path = tmp_path / name
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        return path, path

    return make


def rectified_file(**changes):
    def make(tmp_path: Path, rig: Rig):
        path = write_rectified(tmp_path / "calib.yaml", rig)
        doc = yaml.safe_load(path.read_text())
        for key, value in changes.items():
            if value is None:
                del doc[key]
            else:
                doc[key] = value
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        return path, path

    return make


def only_left(tmp_path: Path, rig: Rig):
    left, right = write_ros_pair(tmp_path / "calib", rig)
    right.unlink()
    return left.parent, right


def partial_rectification(values, rig):
    values["R1"], values["P1"] = rig.R1, rig.P1


BAD_YAML = "image_width: 1280\nimage_height: 720\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 2\nfoo: 3\n"
BAD_OPENCV_YAML = "%YAML:1.0\n---\nM1: !!opencv-matrix\n   rows: 3\n  cols: 3\n   dt: d\n"
BAD_XML = '<?xml version="1.0"?>\n<opencv_storage>\n<M1 type_id="opencv-matrix">\n<rows>3</rows>\n</opencv_storage>\n'

ERROR_CASES = {
    "ros_missing_key": (broken_ros(lambda l, r: l.pop("projection_matrix") and "left"), "missing key 'projection_matrix'"),
    "ros_rows_cols_mismatch": (broken_ros(lambda l, r: l["camera_matrix"]["data"].pop() and "left"),
                               "rows*cols = 3*3 = 9 but data has 8 values"),
    "ros_wrong_shape": (broken_ros(lambda l, r: r["projection_matrix"].update(cols=3, data=r["projection_matrix"]["data"][:9]) or "right"),
                        "projection_matrix is 3x3, expected 3x4"),
    "ros_non_finite": (broken_ros(lambda l, r: set_data(l["camera_matrix"], 2, float("nan")) or "left"), "non-finite"),
    "ros_fx_not_positive": (broken_ros(lambda l, r: set_data(r["camera_matrix"], 0, 0.0) or "right"), "fx = 0"),
    "ros_negative_baseline": (broken_ros(lambda l, r: set_data(r["projection_matrix"], 3, 69.0) or "right"), "must be > 0"),
    "ros_swapped": (broken_ros(lambda l, r: set_data(l["projection_matrix"], 3, -69.0) or "left"), "swapped"),
    "ros_sizes_disagree": (broken_ros(lambda l, r: r.update(image_width=640) or "right"), "differs from left.yaml's 1280x720"),
    "ros_not_a_rotation": (broken_ros(lambda l, r: set_data(l["rectification_matrix"], 0, 2.0) or "left"), "not a rotation"),
    "ros_fisheye": (broken_ros(lambda l, r: r.update(distortion_model="equidistant") or "right"), "not supported"),
    "ros_bad_yaml": (text_file("left.yaml", BAD_YAML), "unreadable YAML at line 7"),
    "ros_right_missing": (only_left, "not found"),
    "opencv_T_two_elements": (broken_opencv(lambda v, rig: v.update(T=rig.T[:2])), "T has 2 elements, expected 3"),
    "opencv_T_in_mm_without_units": (broken_opencv(lambda v, rig: v.update(T=rig.T * 1000)), "add T_units: mm"),
    "opencv_bad_units": (broken_opencv(lambda v, rig: v.update(T_units="inch")), "T_units is 'inch'"),
    "opencv_T_in_cm_without_units": (broken_opencv(lambda v, rig: v.update(T=rig.T * 75)), "T has length 4.501 and no T_units"),
    "opencv_misspelt_units": (broken_opencv(lambda v, rig: v.update(T_unit="cm")), "has 'T_unit', which is not read"),
    "kitti_calib": (text_file("calib.yaml", "P0: 7.07e+02 0 6.0e+02 0 0 7.07e+02 1.8e+02 0 0 0 1 0\n"
                                            "P2: 7.07e+02 0 6.0e+02 4.5e+01 0 7.07e+02 1.8e+02 0 0 0 1 0\n"
                                            "P3: 7.07e+02 0 6.0e+02 -3.3e+02 0 7.07e+02 1.8e+02 0 0 0 1 0\n"
                                            "Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n"), "a KITTI calibration file is not read"),
    "middlebury_calib": (text_file("calib.txt", "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
                                                "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
                                                "doffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\n"),
                         "a Middlebury calib.txt is not read: write a calib.yaml with fx = fy = cam0[0,0]"),
    "opencv_missing_M2": (broken_opencv(lambda v, rig: v.pop("M2")), "missing key 'M2'"),
    "opencv_partial_rectification": (broken_opencv(partial_rectification), "has R1 P1 but not R2 P2"),
    "opencv_bad_distortion": (broken_opencv(lambda v, rig: v.update(D2=np.zeros((1, 3)))), "D2 has 3 elements"),
    "opencv_only_width": (broken_opencv(lambda v, rig: v.pop("image_height")), "missing key 'image_height'"),
    "opencv_xml_zero_baseline": (broken_opencv(lambda v, rig: v.update(T=np.zeros((3, 1))), name="stereo.xml"), "baseline 0"),
    "opencv_vertical_rig": (broken_opencv(lambda v, rig: v.update(T=np.array([[0.001], [-0.06], [0.0]]))),
                            "only a horizontal left/right pair"),
    "opencv_bad_yaml": (text_file("stereo.yml", BAD_OPENCV_YAML), "unreadable OpenCV FileStorage file at line"),
    "opencv_bad_xml": (text_file("stereo.xml", BAD_XML), "unreadable OpenCV FileStorage file at line"),
    "rectified_fx_negative": (rectified_file(fx=-5.0), "fx is -5, must be > 0"),
    "rectified_zero_baseline": (rectified_file(baseline_m=0.0), "baseline_m is 0, must be > 0"),
    "rectified_baseline_text": (rectified_file(baseline_m="six cm"), "baseline_m must be a number"),
    "rectified_infinite_cx": (rectified_file(cx=float("inf")), "cx is inf"),
    "rectified_missing_cy": (rectified_file(cy=None), "missing key 'cy'"),
    "unknown_keys": (text_file("calib.yaml", "foo: 1\nbar: 2\n"), "not a stereo calibration"),
    "top_level_list": (text_file("calib.yaml", "- 1\n- 2\n"), "mapping"),
    "empty_file": (text_file("calib.yaml", ""), "empty"),
    "binary_file": (text_file("calib.yaml", b"\xff\xfe\x00\x01"), "not a text file"),
    "nonexistent": (lambda tmp_path, rig: (tmp_path / "nope", tmp_path / "nope"), "no such file"),
    "lonely_camera_info": (lambda tmp_path, rig: (write_ros_pair(tmp_path, rig)[0].rename(tmp_path / "cam0.yaml"),) * 2,
                           "neither left nor right"),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_bad_input_names_the_file(case, tmp_path, rig):
    make, fragment = ERROR_CASES[case]
    load_path, culprit = make(tmp_path, rig)
    with pytest.raises(PhenoError) as err:
        load_calibration(load_path)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{culprit}: "), message
    assert err.value.path == culprit
    assert fragment in message, message


def test_missing_key_message_is_exactly_file_and_key(tmp_path, rig):
    make, _ = ERROR_CASES["ros_missing_key"]
    load_path, culprit = make(tmp_path, rig)
    with pytest.raises(PhenoError) as err:
        load_calibration(load_path)
    assert str(err.value) == f"{culprit}: missing key 'projection_matrix'"


def test_empty_directory(tmp_path):
    with pytest.raises(PhenoError) as err:
        load_calibration(tmp_path)
    assert str(err.value).startswith(f"calibration: no calibration found in {tmp_path} (looked for left.yaml+right.yaml")


@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_an_opencv_file_saved_with_a_bom_reads_as_without(tmp_path, rig, suffix):
    plain = write_opencv(tmp_path / "a" / f"stereo{suffix}", rig, rectified=False, size_style="width_height")
    bom = tmp_path / "b" / f"stereo{suffix}"
    bom.parent.mkdir()
    bom.write_bytes(b"\xef\xbb\xbf" + plain.read_bytes())      # as Notepad saves UTF-8
    a, b = load_calibration(plain.parent), load_calibration(bom.parent)
    assert (a.fx, a.cx, a.baseline_m, a.image_size) == (b.fx, b.cx, b.baseline_m, b.image_size)


def camera_info_echo(K, D, R, P, ros2: bool) -> str:
    """A CameraInfo message as `rostopic echo -n1` (ROS 1: K D R P) or `ros2 topic echo --once`
    (ROS 2: k d r p) prints it, '---' and all."""
    key = str.lower if ros2 else str.upper
    stamp = "  stamp:\n    sec: 5\n    nanosec: 0\n" if ros2 else "  seq: 7\n  stamp:\n    secs: 5\n    nsecs: 0\n"
    lines = ["header:", stamp.rstrip("\n"), "  frame_id: cam", f"height: {H}", f"width: {W}",
             "distortion_model: plumb_bob"]
    for name, m in (("d", D), ("k", K), ("r", R), ("p", P)):
        lines.append(f"{key(name)}: [{', '.join(repr(float(v)) for v in np.ravel(m))}]")
    lines += ["binning_x: 0", "binning_y: 0", "roi:", "  x_offset: 0", "  y_offset: 0", "  height: 0", "  width: 0",
              "  do_rectify: false", "---"]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("ros2", [False, True])
def test_a_camera_info_message_dump_reads_as_the_camera_calibration_pair(tmp_path, rig, ros2):
    (tmp_path / "echo").mkdir()
    (tmp_path / "echo" / "left.yaml").write_text(camera_info_echo(rig.K1, rig.D1, rig.R1, rig.P1, ros2))
    (tmp_path / "echo" / "right.yaml").write_text(camera_info_echo(rig.K2, rig.D2, rig.R2, rig.P2, ros2))
    got = load_calibration(tmp_path / "echo")
    want = load_calibration(write_ros_pair(tmp_path / "pair", rig)[0].parent)
    assert got.form == FORM_ROS and got.image_size == (W, H)
    for name in ("fx", "fy", "cx", "cy", "baseline_m"):
        assert getattr(got, name) == pytest.approx(getattr(want, name), abs=1e-6), name
    np.testing.assert_allclose(got.P2, want.P2, atol=1e-4)


@pytest.mark.parametrize("name", ["rectified_no_size", "opencv_no_size"])
def test_a_file_without_a_size_refuses_frames_of_another_resolution(tmp_path, rig, name):
    """Calibrated at 1280x720, frames recorded at 640x360: the principal point lies at the frames'
    corner, so fx and cx would be twice too large; refused, while 1280x720 frames are taken."""
    path = (write_rectified(tmp_path / "calib.yaml", rig, with_size=False) if name == "rectified_no_size"
            else write_opencv(tmp_path / "stereo.yaml", rig, rectified=False, size_style=None))
    small = np.zeros((H // 2, W // 2), np.uint8)
    with pytest.raises(PhenoError, match=r"principal point \(6\d\d\.\d, 3\d\d\.\d\) px fits images of about "
                                         r"1[23]\d\dx7\d\d, but the frames are 640x360") as err:
        load_calibration(path).rectify(small, small)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    large = np.zeros((H * 3 // 2, W * 3 // 2), np.uint8)             # 1920x1080: the point at a third
    with pytest.raises(PhenoError, match="but the frames are 1920x1080"):
        load_calibration(path).rectify(large, large)
    calib = load_calibration(path)
    full = np.zeros((H, W), np.uint8)
    calib.rectify(full, full)
    assert calib.image_size == (W, H)


def test_boxes_made_without_a_rectifying_calibration_are_stale_once_one_is_given(tmp_path, rig):
    """The networks see the rectified left image: boxes of the images as they are (no calibration,
    or an already rectified one) are not the boxes of a rectifying calibration's images."""
    import cv2

    from phenocli.pipeline import load_pipeline
    from phenocli.runner import Run, RunOptions
    folder = tmp_path / "photos"
    (folder / "left").mkdir(parents=True)
    cv2.imwrite(str(folder / "left" / "a.png"), np.zeros((H, W, 3), np.uint8))
    pipe = load_pipeline("detect")

    def key():
        return Run(pipe, RunOptions(input=folder, out=tmp_path / "out", dry_run=True)).keys["detect"]

    bare = key()
    write_ros_pair(folder / "calibration", rig)               # distorted, rotated: a real rectification
    assert key() != bare
    for name in ("left.yaml", "right.yaml"):
        (folder / "calibration" / name).unlink()
    write_rectified(folder / "calibration" / "calib.yaml", rig)   # images used as they are: the same boxes
    assert key() == bare
    # boxes found on the images as they are, given to a run that rectifies them: said
    import json
    dets = tmp_path / "dets.json"
    dets.write_text(json.dumps({"info": {"images": "as-is"}, "categories": [{"id": 1, "name": "stalk"}],
                                "images": [{"id": 1, "file_name": "left/a.png", "width": W, "height": H}],
                                "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 20, 200]}]}))
    seg = load_pipeline("segment")

    def warnings():
        return Run(seg, RunOptions(input=folder, out=tmp_path / "out", detections=dets, dry_run=True)).warnings

    assert not any("boxes may be off" in w for w in warnings())
    (folder / "calibration" / "calib.yaml").unlink()
    write_ros_pair(folder / "calibration", rig)
    assert any("its boxes were found on the images as they are and this run rectifies them" in w for w in warnings())
