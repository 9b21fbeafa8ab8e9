import numpy as np
import pytest

from perfception.geometry.camera import Camera, Distortion
from perfception.geometry.conventions import (
    invert_rigid,
    look_at,
    opencv_to_opengl,
    opencv_to_pytorch3d,
    opengl_to_opencv,
    pytorch3d_to_opencv,
    quaternion_to_matrix,
    rigidity_error,
)


def random_pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return quaternion_to_matrix(*rng.normal(size=3), *q)


def test_look_at_axes_are_opencv():
    c2w = look_at(np.array([0.0, -3.0, 0.0]), np.zeros(3), up=np.array([0.0, 0.0, 1.0]))
    x, y, z = c2w[:3, 0], c2w[:3, 1], c2w[:3, 2]
    np.testing.assert_allclose(z, [0, 1, 0], atol=1e-12)  # looks at the target
    np.testing.assert_allclose(x, [1, 0, 0], atol=1e-12)  # image right
    np.testing.assert_allclose(y, [0, 0, -1], atol=1e-12)  # image down = world down
    assert rigidity_error(c2w) < 1e-12


def test_rays_hit_the_points_they_project_from():
    rng = np.random.default_rng(0)
    cam = Camera(64, 48, 50.0, 52.0, 31.2, 24.7, random_pose(rng))
    pts_cam = np.stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(1, 4, 50)], 1)
    pts = pts_cam @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    uv, z = cam.project(pts)
    np.testing.assert_allclose(z, pts_cam[:, 2], atol=1e-9)
    rays = cam.rays(uv)
    to_pts = pts - rays.origins
    to_pts /= np.linalg.norm(to_pts, axis=1, keepdims=True)
    np.testing.assert_allclose(rays.directions, to_pts, atol=1e-6)


def test_distorted_rays_invert_projection():
    rng = np.random.default_rng(1)
    dist = Distortion(k1=-0.25, k2=0.08, p1=0.001, p2=-0.0015, k3=-0.01)
    cam = Camera(80, 60, 70.0, 70.0, 40.3, 29.1, random_pose(rng), dist)
    pts_cam = np.stack([rng.uniform(-0.5, 0.5, 40), rng.uniform(-0.4, 0.4, 40), rng.uniform(1, 3, 40)], 1)
    pts = pts_cam @ cam.c2w[:3, :3].T + cam.c2w[:3, 3]
    uv, _ = cam.project(pts)
    ideal = Camera(80, 60, 70.0, 70.0, 40.3, 29.1, cam.c2w)
    uv_ideal, _ = ideal.project(pts)
    assert np.abs(uv - uv_ideal).max() > 0.5  # the distortion is not negligible
    d = cam.rays(uv).directions
    expected = (pts - cam.center) / np.linalg.norm(pts - cam.center, axis=1, keepdims=True)
    np.testing.assert_allclose(d, expected, atol=1e-5)


def test_scaled_intrinsics_keep_pixel_centres_on_the_same_rays():
    cam = Camera(640, 480, 585.0, 585.0, 320.0, 240.0, random_pose(np.random.default_rng(2)))
    small = cam.scaled(320, 240)
    assert (small.fx, small.cx, small.cy) == (292.5, 159.75, 119.75)
    # The centre of small pixel (u, v) covers original pixels 2u..2u+1: its
    # position in the original image is 2u + 0.5.
    uv_small = np.array([[10.0, 7.0], [100.0, 200.0]])
    a = small.rays(uv_small).directions
    b = cam.rays(uv_small * 2 + 0.5).directions
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_unproject_then_project_returns_the_pixels():
    rng = np.random.default_rng(3)
    cam = Camera(40, 30, 35.0, 35.0, 19.5, 14.5, random_pose(rng))
    depth = rng.uniform(0.5, 3.0, (30, 40)).astype(np.float32)
    depth[5:8, 10:20] = 0.0
    pts, idx = cam.unproject(depth)
    assert len(pts) == 30 * 40 - 30
    uv, z = cam.project(pts)
    np.testing.assert_allclose(uv[:, 0], idx % 40, atol=1e-6)
    np.testing.assert_allclose(uv[:, 1], idx // 40, atol=1e-6)
    np.testing.assert_allclose(z, depth.ravel()[idx], rtol=1e-6)


def test_opengl_and_pytorch3d_conversions_round_trip():
    rng = np.random.default_rng(4)
    c2w = random_pose(rng)
    np.testing.assert_allclose(opengl_to_opencv(opencv_to_opengl(c2w)), c2w, atol=1e-12)
    # OpenGL looks along -z: the OpenCV forward axis is the OpenGL -z axis.
    gl = opencv_to_opengl(c2w)
    np.testing.assert_allclose(-gl[:3, 2], c2w[:3, 2], atol=1e-12)
    R, T = opencv_to_pytorch3d(c2w)
    np.testing.assert_allclose(pytorch3d_to_opencv(R, T), c2w, atol=1e-12)
    # PyTorch3D projects row vectors: X_cam = X_world @ R + T with x left, y up.
    p = rng.normal(size=3)
    p3d_cam = p @ R + T
    cv_cam = invert_rigid(c2w)[:3, :3] @ p + invert_rigid(c2w)[:3, 3]
    np.testing.assert_allclose(p3d_cam, cv_cam * [-1, -1, 1], atol=1e-12)


def test_camera_rejects_a_bad_pose_shape():
    with pytest.raises(ValueError, match="4x4"):
        Camera(10, 10, 1, 1, 5, 5, np.eye(3))


def test_camera_dict_round_trip():
    cam = Camera(20, 10, 9.0, 8.0, 9.5, 4.5, random_pose(np.random.default_rng(5)), Distortion(0.1, 0.01))
    back = Camera.from_dict(cam.describe())
    np.testing.assert_allclose(back.c2w, cam.c2w)
    assert back.distortion == cam.distortion and back.fx == cam.fx and back.cy == cam.cy


def test_distortion_follows_the_radial_tangential_model_and_inverts():
    """OpenCV does the work; this pins its result to the model's formula
    (Brown-Conrady, OpenCV's coefficient order) and the inverse to 1e-10."""
    rng = np.random.default_rng(3)
    dist = Distortion(k1=-0.28, k2=0.09, p1=0.0012, p2=-0.0009, k3=-0.012)
    xy = np.stack([rng.uniform(-0.7, 0.7, 500), rng.uniform(-0.5, 0.5, 500)], 1)
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + dist.k1 * r2 + dist.k2 * r2**2 + dist.k3 * r2**3
    expected = np.stack(
        [
            x * radial + 2 * dist.p1 * x * y + dist.p2 * (r2 + 2 * x * x),
            y * radial + dist.p1 * (r2 + 2 * y * y) + 2 * dist.p2 * x * y,
        ],
        1,
    )
    np.testing.assert_allclose(dist.apply(xy), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dist.undistort(dist.apply(xy)), xy, rtol=0, atol=1e-10)
