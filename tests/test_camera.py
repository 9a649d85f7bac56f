import cv2
import numpy as np
import pytest

from instrack.camera import Camera
from instrack.errors import DataError

CAMS = [
    Camera("PINHOLE", 320, 240, (300.0, 310.0, 160.5, 119.5)),
    Camera("SIMPLE_PINHOLE", 320, 240, (300.0, 160.0, 120.0)),
    Camera("OPENCV", 320, 240, (300.0, 305.0, 158.0, 121.0, -0.12, 0.03, 0.001, -0.0015)),
    Camera("OPENCV_FISHEYE", 1752, 1168, (800.0, 801.0, 876.3, 583.7, -0.03, 0.006, -0.002,
                                          0.0003)),
]


def _points(rng, n=2000, max_angle_deg=60):
    th = np.radians(rng.uniform(0, max_angle_deg, n))
    ph = rng.uniform(0, 2 * np.pi, n)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    return d * rng.uniform(0.3, 10.0, (n, 1))


@pytest.mark.parametrize("cam", CAMS, ids=lambda c: c.model)
def test_project_unproject_roundtrip(cam):
    rng = np.random.default_rng(0)
    p = _points(rng, max_angle_deg=70 if cam.model == "OPENCV_FISHEYE" else 30)
    uv = cam.project(p)
    d = cam.unproject(uv)
    assert np.all(np.isfinite(d))
    dirs = p / np.linalg.norm(p, axis=1, keepdims=True)
    np.testing.assert_allclose(d, dirs, atol=1e-9)
    np.testing.assert_allclose(cam.project(d), uv, atol=1e-6)


def test_fisheye_matches_opencv():
    cam = CAMS[3]
    rng = np.random.default_rng(1)
    p = _points(rng, max_angle_deg=75)
    ours = cam.project(p)
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K,
                                       cam.distortion.reshape(4, 1))
    assert np.max(np.abs(ours - ref.reshape(-1, 2))) < 1e-3


def test_opencv_matches_opencv():
    cam = CAMS[2]
    p = _points(np.random.default_rng(2), max_angle_deg=35)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.distortion)
    assert np.max(np.abs(cam.project(p) - ref.reshape(-1, 2))) < 1e-6


def test_ray_directions_through_pixel_centres():
    cam = CAMS[0]
    d = cam.ray_directions()
    assert d.shape == (240 * 320, 3)
    uv = cam.project(d)
    j, i = np.meshgrid(np.arange(320), np.arange(240))
    np.testing.assert_allclose(uv[:, 0], j.ravel() + 0.5, atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], i.ravel() + 0.5, atol=1e-9)


def test_scaling_keeps_pixel_centre_convention():
    cam = CAMS[2]
    half = cam.scaled(160, 120)
    p = _points(np.random.default_rng(3), max_angle_deg=30)
    np.testing.assert_allclose(half.project(p), cam.project(p) / 2, atol=1e-9)
    assert cam.scaled_to_max_side(100).width == 100


def test_unknown_model_and_bad_params():
    with pytest.raises(DataError, match="unknown camera model"):
        Camera("FOV", 10, 10, (1.0, 1, 1, 1, 1))
    with pytest.raises(DataError, match="takes 8 parameters"):
        Camera("OPENCV_FISHEYE", 10, 10, (1.0, 1, 1, 1))
    with pytest.raises(DataError, match="non-finite"):
        Camera("PINHOLE", 10, 10, (np.nan, 1, 1, 1))


def test_undistorted_camera_matches_toolkit_recipe():
    cam = CAMS[3]
    und = cam.undistorted()
    K = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
        cam.K, cam.distortion.reshape(4, 1), (cam.width, cam.height), np.eye(3), balance=0)
    assert und.model == "PINHOLE"
    assert abs(und.fx - K[0, 0]) < 1e-9 and abs(und.fy - K[1, 1]) < 1e-9
    assert (und.cx, und.cy) == (cam.width / 2, cam.height / 2)
