"""Camera geometry for WOD-E2E calibrations: vehicle points to pixels, and pixels to rays.

A calibration holds f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 and a camera-to-vehicle extrinsic. Waymo
camera axes are x forward, y left, z up; OpenCV's are x right, y down, z forward, and OpenCV's
distortion vector is (k1, k2, p1, p2, k3), the same model and order. The synthetic renderer casts the
rays of `pixel_rays` and the report projects trajectories with `project_to_image`, so both use one
camera model.
"""

from __future__ import annotations

import cv2
import numpy as np

from wod_e2e.frames import Calibration

# Rows map Waymo camera axes (forward, left, up) to OpenCV camera axes (right, down, forward).
WAYMO_TO_OPENCV = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
MIN_DEPTH_M = 0.1  # points closer than this in front of the lens are not projected


def camera_matrix(calibration: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), distortion (5,) = k1, k2, p1, p2, k3) in OpenCV's convention."""
    f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = calibration.intrinsics
    K = np.array([[f_u, 0.0, c_u], [0.0, f_v, c_v], [0.0, 0.0, 1.0]])
    return K, np.array([k1, k2, p1, p2, k3])


def vehicle_to_opencv_camera(calibration: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) with p_cam_opencv = R @ p_vehicle + t."""
    camera_to_vehicle = calibration.extrinsic
    vehicle_to_camera_rotation = camera_to_vehicle[:3, :3].T
    vehicle_to_camera_translation = -vehicle_to_camera_rotation @ camera_to_vehicle[:3, 3]
    return WAYMO_TO_OPENCV @ vehicle_to_camera_rotation, WAYMO_TO_OPENCV @ vehicle_to_camera_translation


def project_to_image(points: np.ndarray, calibration: Calibration) -> tuple[np.ndarray, np.ndarray]:
    """Project vehicle-frame points (N, 3) to pixels (N, 2) with lens distortion.

    Returns the pixels and a mask (N,) of points in front of the camera and inside the image;
    pixels of points outside that mask are not meaningful.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    R, t = vehicle_to_opencv_camera(calibration)
    depth = points @ R[2] + t[2]
    K, distortion = camera_matrix(calibration)
    rvec, _ = cv2.Rodrigues(R)
    pixels, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, t, K, distortion)
    pixels = pixels.reshape(-1, 2)
    inside = ((depth > MIN_DEPTH_M) & (pixels[:, 0] >= 0) & (pixels[:, 0] < calibration.width)
              & (pixels[:, 1] >= 0) & (pixels[:, 1] < calibration.height))
    return pixels, inside


def pixel_rays(calibration: Calibration, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixels (N, 2), undistorted: (origin (3,), unit directions (N, 3)), vehicle frame."""
    K, distortion = camera_matrix(calibration)
    normalized = cv2.undistortPoints(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2), K, distortion)
    normalized = normalized.reshape(-1, 2)
    directions_opencv = np.concatenate([normalized, np.ones((len(normalized), 1))], axis=1)
    R, _ = vehicle_to_opencv_camera(calibration)
    directions = directions_opencv @ R  # R.T applied to each row: OpenCV camera axes -> vehicle
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return calibration.extrinsic[:3, 3].copy(), directions
