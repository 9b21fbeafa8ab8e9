"""Conversions from other pose conventions into ours (see :mod:`.camera`).

Readers call these once, so that everything after a reader sees
camera-to-world matrices in OpenCV camera axes (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

#: Flips camera y and z: OpenGL/Blender camera axes (x right, y up, looking
#: along -z) <-> OpenCV camera axes. Its own inverse.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])

#: Flips camera x and y: PyTorch3D camera axes (x left, y up, z forward) <->
#: OpenCV camera axes. Its own inverse.
P3D_TO_CV = np.diag([-1.0, -1.0, 1.0])


def opengl_to_opencv(c2w_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL camera axes -> camera-to-world in OpenCV axes."""
    return np.asarray(c2w_gl, dtype=np.float64) @ GL_TO_CV


def opencv_to_opengl(c2w_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`opengl_to_opencv`."""
    return np.asarray(c2w_cv, dtype=np.float64) @ GL_TO_CV


def pytorch3d_to_opencv(R: np.ndarray, T: np.ndarray) -> np.ndarray:
    """PyTorch3D/CO3D extrinsics -> camera-to-world in OpenCV axes.

    PyTorch3D maps row vectors ``X_cam = X_world @ R + T`` into camera axes
    x left, y up, z forward. As column vectors that is ``x_cam = R^T x + T``;
    flipping x and y gives OpenCV camera axes.
    """
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T = np.asarray(T, dtype=np.float64).reshape(3)
    w2c = np.eye(4)
    w2c[:3, :3] = P3D_TO_CV @ R.T
    w2c[:3, 3] = P3D_TO_CV @ T
    return invert_rigid(w2c)


def opencv_to_pytorch3d(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pytorch3d_to_opencv`: returns ``(R, T)``."""
    w2c = invert_rigid(np.asarray(c2w, dtype=np.float64))
    R = (P3D_TO_CV @ w2c[:3, :3]).T
    T = P3D_TO_CV @ w2c[:3, 3]
    return R, T


def invert_rigid(m: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform (rotation transposed)."""
    r = m[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ m[:3, 3]
    return out


def rigidity_error(m: np.ndarray) -> float:
    """How far a 4x4 matrix is from a rigid transform.

    The largest of: |R^T R - I| (max abs entry), |det R - 1|, and the deviation
    of the last row from (0, 0, 0, 1). Text-rounded real poses give ~1e-4.
    """
    m = np.asarray(m, dtype=np.float64)
    r = m[:3, :3]
    ortho = np.abs(r.T @ r - np.eye(3)).max()
    det = abs(np.linalg.det(r) - 1.0)
    last = np.abs(m[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    return float(max(ortho, det, last))


def quaternion_to_matrix(tx, ty, tz, qx, qy, qz, qw) -> np.ndarray:
    """A 4x4 pose from a translation and a unit quaternion (x, y, z, w), TUM order."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    m[:3, 3] = [tx, ty, tz]
    return m


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-world (OpenCV axes) of a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that appears up in the image (the camera's
    -y axis points as close to it as possible).
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: any x will do
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m
