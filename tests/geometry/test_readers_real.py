"""The real samples, read through the readers, with their decoded values
and conventions checked against what their sources state."""

import numpy as np
import pytest

from perfception.errors import InputError
from perfception.geometry.camera import Camera
from perfception.geometry.conventions import invert_rigid, rigidity_error
from perfception.geometry.readers import detect_format, open_scene
from tests.conftest import KITCHEN, LABELFUSION, LEGO, needs_kitchen, needs_lego


def reprojection_residual(fa, fb, cam_a: Camera, cam_b: Camera) -> float:
    """Median |z_b(projected) - depth_b| over points of frame a visible in b (m)."""
    pts, _ = cam_a.unproject(fa.depth, stride=2)
    uv, z = cam_b.project(pts)
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (z > 0) & (u >= 0) & (v >= 0) & (u < cam_b.width) & (v < cam_b.height)
    db = fb.depth[v[inside], u[inside]]
    ok = db > 0
    r = np.abs(z[inside][ok] - db[ok])
    assert ok.sum() > 1000, "too few points overlap to judge"
    return float(np.median(r))


@needs_kitchen
def test_kitchen_decodes_as_documented():
    scene = open_scene(KITCHEN)
    assert scene.format == "7scenes" and len(scene) == 100 and not scene.skipped
    cam = scene.cameras[0]
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (640, 480, 585.0, 585.0, 320.0, 240.0)
    assert max(rigidity_error(c.c2w) for c in scene.cameras) < 1e-3
    f = scene[0]
    assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
    valid = f.depth[f.depth > 0]
    assert 0.8 < valid.min() and valid.max() < 4.0  # metres, as SOURCE.md states
    assert 0.85 < (f.depth > 0).mean() < 0.95


@needs_kitchen
def test_kitchen_depth_reprojects_between_frames_to_centimetres():
    scene = open_scene(KITCHEN)
    a, b = scene[0], scene[5]  # frames 0 and 50, some 0.3 m apart
    good = reprojection_residual(a, b, a.camera, b.camera)
    assert good < 0.015
    # The inverse reading of the poses (world-to-camera) does not fit: the
    # convention is really camera-to-world.
    wrong_a = a.camera.with_pose(invert_rigid(a.camera.c2w))
    wrong_b = b.camera.with_pose(invert_rigid(b.camera.c2w))
    assert reprojection_residual(a, b, wrong_a, wrong_b) > 5 * good


def test_labelfusion_needs_the_sun3d_encoding():
    with pytest.raises(InputError) as err:
        open_scene(LABELFUSION)[0]
    msg = str(err.value)
    assert "frame-000000.depth.png" in msg and "sun3d" in msg


def test_labelfusion_decodes_sun3d_depth_and_labels():
    scene = open_scene(LABELFUSION, depth_encoding="sun3d")
    assert len(scene) == 15
    cam = scene.cameras[0]
    assert cam.fx == pytest.approx(611.686) and cam.cy == pytest.approx(243.152)
    f = scene[0]
    valid = f.depth[f.depth > 0.3]
    assert 0.3 < np.median(valid) < 0.82
    assert set(np.unique(f.labels)) <= {0, 48, 132} and (f.labels == 48).any()
    g = scene[5]
    for fr in (f, g):
        fr.depth[fr.depth < 0.3] = 0  # sensor noise below 0.3 m (SOURCE.md)
    assert reprojection_residual(f, g, f.camera, g.camera) < 0.015


@needs_lego
def test_lego_cameras_look_at_the_origin():
    scene = open_scene(LEGO)
    assert detect_format(LEGO) == "nerf" and len(scene) == 100
    cam = scene.cameras[0]
    assert (cam.width, cam.height) == (800, 800)
    assert cam.fx == pytest.approx(1111.11, abs=0.01) and cam.fx == cam.fy
    assert cam.cx == pytest.approx(399.5)  # image centre, centre-origin pixels
    for c in scene.cameras:
        assert np.linalg.norm(c.center) == pytest.approx(4.0311, abs=1e-3)
        assert np.dot(c.forward, -c.center / np.linalg.norm(c.center)) > 0.9999
    f = scene[0]
    assert f.alpha is not None and 0.15 < f.mask.mean() < 0.35
    # The world's up (+z) appears up in the image: the camera's y axis points down in the world.
    assert all(c.c2w[2, 1] < 0.2 for c in scene.cameras)
