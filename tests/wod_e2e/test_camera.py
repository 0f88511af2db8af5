import numpy as np
import pytest

from wod_e2e.camera import pixel_rays, project_to_image
from wod_e2e.frames import Calibration

F, CU, CV = 1000.0, 486.0, 540.0


def _calibration(k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0, yaw=0.0, position=(1.5, 0.0, 2.0)):
    """A camera at `position` in the vehicle frame looking along +x rotated by `yaw` about z."""
    c, s = np.cos(yaw), np.sin(yaw)
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]  # camera axes (x fwd, y left, z up) in the vehicle
    extrinsic[:3, 3] = position
    return Calibration(np.array([F, F, CU, CV, k1, k2, p1, p2, k3]), extrinsic, 972, 1079)


def test_a_point_straight_ahead_lands_on_the_principal_point():
    pixels, visible = project_to_image(np.array([[21.5, 0.0, 2.0]]), _calibration())
    np.testing.assert_allclose(pixels[0], [CU, CV], atol=1e-9)
    assert visible[0]


def test_left_and_up_are_left_and_up_in_the_image():
    # 20 m ahead of the camera, 1 m to the left and 0.5 m up: u = cu - f * 1 / 20, v = cv - f * 0.5 / 20.
    pixels, _ = project_to_image(np.array([[21.5, 1.0, 2.5]]), _calibration())
    np.testing.assert_allclose(pixels[0], [CU - F / 20, CV - F * 0.5 / 20], atol=1e-9)


def test_radial_distortion_follows_the_k1_k2_k3_model():
    k1, k2, k3 = -0.1, 0.02, 0.001
    x, y = -2.0 / 10, -1.0 / 10  # normalised image coordinates of (10, 2, 1) ahead/left/up of the camera
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    pixels, _ = project_to_image(np.array([[11.5, 2.0, 3.0]]), _calibration(k1=k1, k2=k2, k3=k3))
    np.testing.assert_allclose(pixels[0], [CU + F * x * radial, CV + F * y * radial], atol=1e-9)


def test_yawed_camera_sees_points_in_its_own_direction():
    calibration = _calibration(yaw=np.pi / 2)  # looking left
    pixels, visible = project_to_image(np.array([[1.5, 20.0, 2.0], [21.5, 0.0, 2.0]]), calibration)
    np.testing.assert_allclose(pixels[0], [CU, CV], atol=1e-9)
    assert visible.tolist() == [True, False]  # the second point is beside the camera, not in front


def test_points_behind_or_outside_are_not_visible():
    pixels, visible = project_to_image(np.array([[-10.0, 0.0, 2.0], [21.5, 30.0, 2.0]]), _calibration())
    assert not visible.any()


@pytest.mark.parametrize("distortion", [dict(), dict(k1=-0.05, k2=0.01, p1=1e-3, p2=-1e-3)])
def test_pixel_rays_invert_the_projection(distortion):
    calibration = _calibration(**distortion)
    points = np.array([[12.0, 3.0, 0.0], [30.0, -4.0, 1.0], [8.0, 0.5, 3.0]])
    pixels, visible = project_to_image(points, calibration)
    assert visible.all()
    origin, directions = pixel_rays(calibration, pixels)
    expected = (points - origin) / np.linalg.norm(points - origin, axis=1, keepdims=True)
    np.testing.assert_allclose(directions, expected, atol=1e-6)
