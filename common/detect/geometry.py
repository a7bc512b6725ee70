"""Rigid-transform helpers in OpenCV's calib3d convention.

A pose (rvec, tvec) takes object points X into the camera frame: x_cam = R(rvec) @ X + tvec, with the
camera's x right, y down, z forward, in metres. Quaternions are (x, y, z, w), scalar last.
"""
from __future__ import annotations

import cv2
import numpy as np


def point_keys(xy: np.ndarray) -> np.ndarray:
    """One int64 key per image point (N, 2), equal exactly when the float32 positions are: SIFT gives one
    keypoint a descriptor per orientation, all at one position, and they are one piece of evidence."""
    return np.ascontiguousarray(xy, dtype=np.float32).reshape(-1, 2).view(np.int64).reshape(-1)


def rvec_to_matrix(rvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]


def matrix_to_rvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0].reshape(3)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (x, y, z, w) with w >= 0."""
    from scipy.spatial.transform import Rotation  # here: scipy.spatial takes ~260 ms to import
    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat(canonical=True)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w), normalised first, to a rotation matrix."""
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix()


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle of the rotation Ra^T Rb, in degrees."""
    c = (np.trace(np.asarray(Ra).T @ np.asarray(Rb)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def turn_per_rvec(rvec: np.ndarray) -> np.ndarray:
    """The left Jacobian of SO(3) at ``rvec`` (3, 3): a step d in the rotation vector turns the rotation by
    w = J d on the left, R(rvec + d) = R(J d) R(rvec) to first order (T. Barfoot, "State Estimation for
    Robotics", 2017, section 7.1.5). It maps a Jacobian in left turns to one in rvec steps."""
    phi = np.asarray(rvec, np.float64).reshape(3)
    theta = float(np.linalg.norm(phi))
    P = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if theta < 1e-8:
        return np.eye(3) + 0.5 * P
    return np.eye(3) + (1 - np.cos(theta)) / theta ** 2 * P + (theta - np.sin(theta)) / theta ** 3 * (P @ P)


def rvec_angle_deg(rvec_a: np.ndarray, rvec_b: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two rotation vectors."""
    return rotation_angle_deg(rvec_to_matrix(rvec_a), rvec_to_matrix(rvec_b))


def midpoint_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The pose (6,: rvec, tvec) halfway between poses ``a`` and ``b``: half the rotation from one to the
    other, the mean translation."""
    Ra = rvec_to_matrix(a[:3])
    R = Ra @ rvec_to_matrix(0.5 * matrix_to_rvec(Ra.T @ rvec_to_matrix(b[:3])))
    return np.concatenate([matrix_to_rvec(R), 0.5 * (a[3:] + b[3:])])


def resized_to_source(resized: tuple[int, int], source: tuple[int, int]) -> np.ndarray:
    """The affine map (3, 3) taking a pixel (u, v, 1) of an image resized to ``resized`` (height, width) back
    to its pixel of the ``source`` (height, width) image it was resized from (``cv2.resize``, OpenCV's pixel
    centres at integers): pixel u covers source pixels around (u + 0.5) s - 0.5, each side by its own factor
    s (the two sides round to whole pixels differently)."""
    sy, sx = source[0] / resized[0], source[1] / resized[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def facing_camera(rvec: np.ndarray, tvec: np.ndarray, X: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Whether each object point X (N, 3) with outward ``normals`` (N, 3) faces the camera under the pose
    (its normal points to the camera's side of its tangent plane); True where the normal is unknown (0)."""
    n = np.asarray(normals, dtype=np.float64) @ rvec_to_matrix(rvec).T
    return (np.einsum("ij,ij->i", n, camera_points(rvec, tvec, X)) < 0) | ~np.any(normals, axis=1)


def camera_points(rvec: np.ndarray, tvec: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Object points X (N, 3) in the camera frame under the pose: R X + t, float64."""
    R = rvec_to_matrix(rvec)
    return np.asarray(X, dtype=np.float64) @ R.T + np.asarray(tvec, dtype=np.float64).reshape(1, 3)


def project_points(K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of object points X (N, 3): pixels (N, 2) and camera-frame depths (N,)."""
    Xc = camera_points(rvec, tvec, X)
    z = Xc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.empty((len(Xc), 2))
    uv[:, 0] = K[0, 0] * Xc[:, 0] / zs + K[0, 2]
    uv[:, 1] = K[1, 1] * Xc[:, 1] / zs + K[1, 2]
    return uv, z


def reprojection_errors_sq(K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                           X: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Squared reprojection error (px^2) of each correspondence; infinite for points behind the camera."""
    proj, z = project_points(K, rvec, tvec, X)
    err = np.sum((proj - uv) ** 2, axis=1)
    err[z <= 0] = np.inf
    return err


def box_corners(bbox: np.ndarray) -> np.ndarray:
    """The eight corners (8, 3) of the box ``bbox`` (min corner, max corner), in the order cv2 box drawing
    expects; ``bbox``'s dtype."""
    lo, hi = np.asarray(bbox)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])],
                    dtype=lo.dtype)


BOX_FACE_NAMES = ("FRONT", "BACK", "LEFT", "RIGHT", "TOP", "BOTTOM")


def box_faces(size: tuple) -> dict[str, tuple]:
    """The box net: each face's (centre, right, down, (width, height) metres) in the box frame.

    Origin at the box centre, x along W, y along H (down), z along D; FRONT is the z = -D/2 face. A face
    image is seen from outside: its columns run along ``right`` and its rows along ``down``.
    """
    w, h, d = (float(v) for v in size)
    x, y, z = np.eye(3)
    return {"FRONT": (-z * d / 2, x, y, (w, h)), "BACK": (z * d / 2, -x, y, (w, h)),
            "LEFT": (-x * w / 2, -z, y, (d, h)), "RIGHT": (x * w / 2, z, y, (d, h)),
            "TOP": (-y * h / 2, x, -z, (w, d)), "BOTTOM": (y * h / 2, x, z, (w, d))}
