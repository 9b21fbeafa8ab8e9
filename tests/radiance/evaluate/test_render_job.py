"""Separable renders of a scene file (perfception/radiance/evaluate/render_job.py)."""

import cv2
import numpy as np
import pytest
import torch

from perfception.geometry.camera import Camera
from perfception.geometry.conventions import look_at
from perfception.geometry.readers.nerf import read_cameras
from perfception.options import ConfigError
from perfception.radiance.evaluate.render_job import RenderConfig, render_cameras
from perfception.radiance.formats.scene_file import SceneFile
from perfception.radiance.render.background import Background
from tests.radiance.helpers import random_grid


def scene_with_background() -> SceneFile:
    grid = random_grid(r=16, fill=0.15, seed=5, density_range=(-20.0, 80.0))
    g = torch.Generator().manual_seed(6)
    bg = Background.empty(4, 8, density=300.0)
    bg.color.copy_(torch.randn(bg.color.shape, generator=g))
    return SceneFile(grid, {"type": "msi"}, background_model=bg)


def cameras(n=2):
    return [
        Camera(48, 32, 40.0, 40.0, 23.5, 15.5, look_at(np.array([2.5 * np.cos(a), 2.5 * np.sin(a), 0.4]), np.zeros(3)))
        for a in np.linspace(0, 1.5, n)
    ]


def read(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return img


def test_layers_recombine_into_the_render_and_the_cameras_are_written(tmp_path):
    scene = scene_with_background()
    cams = cameras()
    cfg = RenderConfig(layers=("rgb", "fg", "bg", "mask", "depth"), backend="torch")
    written = render_cameras(scene, cams, ["a", "views/b"], tmp_path, cfg, show_progress=False)
    assert len(written) == 2 * 5 + 1
    for name in ("a", "views/b"):
        rgb = read(tmp_path / f"{name}.png")[..., ::-1].astype(np.float64) / 255
        fg = read(tmp_path / f"{name}_fg.png")
        colour, alpha = fg[..., 2::-1].astype(np.float64) / 255, fg[..., 3].astype(np.float64) / 255
        bg = read(tmp_path / f"{name}_bg.png")[..., ::-1].astype(np.float64) / 255
        mask = read(tmp_path / f"{name}_mask.png")
        assert 0.05 < alpha.mean() < 0.95 and bg.std() > 0.01  # both layers carry something
        # composite = foreground over background (to 8-bit rounding; stopped rays see no background)
        recombined = colour * alpha[..., None] + (1 - alpha[..., None]) * bg
        assert np.abs(recombined - rgb).max() < 4 / 255
        assert np.mean((mask > 0) == (alpha > 0.1)) > 0.99
        assert read(tmp_path / f"{name}_depth.png").dtype == np.uint16
    back = read_cameras(tmp_path / "transforms.json")
    assert [fp for fp, _ in back] == ["a.png", "views/b.png"]
    for (_, c), ref in zip(back, cams):
        np.testing.assert_allclose(c.c2w, ref.c2w, atol=1e-9)
        assert (c.width, c.height, c.fx, c.cx) == (ref.width, ref.height, ref.fx, ref.cx)


def test_scale_resizes_every_camera_and_bad_layers_are_refused(tmp_path):
    scene = scene_with_background()
    render_cameras(scene, cameras(1), ["x"], tmp_path, RenderConfig(scale=0.5, backend="torch"), show_progress=False)
    assert read(tmp_path / "x.png").shape == (16, 24, 3)
    with pytest.raises(ConfigError, match="layers"):
        RenderConfig(layers=("rgb", "normals"))


def test_a_distorted_camera_renders_the_pinhole_render_remapped_by_opencv():
    """Rays go through the lens model: the render of a distorted camera equals
    the render of the same camera without distortion, remapped with OpenCV
    (cv2.undistortPoints for the map, cv2.remap to resample)."""
    from perfception.geometry.camera import Distortion
    from perfception.radiance.evaluate.metrics import render_camera

    grid = random_grid(r=8, fill=0.2, seed=1, density_range=(-5.0, -1.0))  # empty: only the background shows
    bg = Background.empty(3, 32, density=2000.0)
    lat = torch.linspace(0, np.pi, 32)[None, :, None]
    lon = torch.linspace(0, 2 * np.pi, 64)[None, None, :]
    for ch, f in enumerate((1.0, 2.0, 3.0)):
        bg.color[..., ch] = (torch.sin(f * lon) * torch.cos(lat) * 1.2).expand(3, 32, 64)  # smooth in angle
    pose = look_at(np.array([0.3, -0.2, 0.1]), np.array([3.0, 1.0, 0.5]))
    dist = Distortion(k1=-0.18, k2=0.05, p1=0.002, p2=-0.001)
    w, h, f = 160, 120, 110.0
    distorted = Camera(w, h, f, f, 79.3, 60.1, pose, dist)
    pinhole = Camera(w, h, f, f, 79.3, 60.1, pose)
    a = render_camera(grid, distorted, bg, "torch").rgb
    b = render_camera(grid, pinhole, bg, "torch").rgb
    K = np.array([[f, 0, 79.3], [0, f, 60.1], [0, 0, 1.0]])
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    und = cv2.undistortPoints(pts, K, dist.as_array(), P=K, criteria=crit).reshape(h, w, 2).astype(np.float32)
    remapped = cv2.remap(b, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    inside = (und[..., 0] >= 1) & (und[..., 0] <= w - 2) & (und[..., 1] >= 1) & (und[..., 1] <= h - 2)
    assert inside.mean() > 0.8
    assert np.abs(a - remapped)[inside].mean() < 0.004 and np.abs(a - remapped)[inside].max() < 0.05
    assert np.abs(a - b)[inside].mean() > 5 * np.abs(a - remapped)[inside].mean()  # the distortion is visible
