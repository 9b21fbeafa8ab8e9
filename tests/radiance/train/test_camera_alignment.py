"""Photometric camera alignment: a perturbed camera goes back to where its
photograph was taken, a worse pose is never returned, the fitter's
alignment passes survive a resume, and held-out cameras borrow the
training cameras' corrections, interpolated in capture order."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from perfception.geometry.camera import Camera
from perfception.geometry.normalization import Normalization
from perfception.geometry.readers import open_scene
from perfception.options import ConfigError
from perfception.radiance.config import BackgroundConfig, FitAlignConfig, FitConfig
from perfception.radiance.evaluate.metrics import render_camera
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from perfception.radiance.grid.sh import rgb_to_sh_dc
from perfception.radiance.presets import preset
from perfception.radiance.train.camera_alignment import (
    AlignConfig,
    align_camera,
    corrections_between,
    drift_correlation,
    interpolate_corrections,
    interpolated_cameras,
    motion_angle_deg,
)
from perfception.radiance.train.fit_job import run_fit
from perfception.radiance.train.fitter import Fitter
from perfception.radiance.train.views import ViewSet, split_indices
from tests.radiance.train.test_fit import TINY

R = 64


@pytest.fixture(scope="module")
def textured_room() -> PlenoxelGrid:
    """A textured back wall and a box in front of it (opaque, view-independent
    colour), so that rotation and translation are not confused."""
    idx = np.arange(R)
    coords = np.stack(np.meshgrid(idx, idx, idx, indexing="ij"), -1).reshape(-1, 3)
    norm = Normalization(np.zeros(3), 1.0)
    x, y, z = norm.grid_points_to_world(coords, R).T
    wall = (z > 0.6) & (z < 0.7)
    box = (np.abs(x + 0.1) < 0.2) & (np.abs(y - 0.05) < 0.25) & (np.abs(z - 0.1) < 0.1)
    keep = wall | box
    grid = PlenoxelGrid.from_coords(R, coords[keep], norm)
    p = norm.grid_points_to_world(grid.coords.numpy(), R)
    rgb = np.stack(
        [
            0.5 + 0.35 * np.sin(2 * np.pi * (p[:, 0] / 0.37 + k / 3)) * np.cos(2 * np.pi * (p[:, 1] / 0.29 - k / 5))
            for k in range(3)
        ],
        1,
    )
    rgb[box[keep]] = 1.0 - rgb[box[keep]]
    dens = torch.full((grid.num_voxels,), 400.0)
    return grid.with_data(dens, rgb_to_sh_dc(torch.from_numpy(rgb).float()))


def camera(c2w: np.ndarray) -> Camera:
    return Camera(160, 120, 140.0, 140.0, 79.5, 59.5, c2w)


def pose(rotvec_deg, t) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    m[:3, 3] = t
    return m


def errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    d = np.linalg.inv(a) @ b
    return np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))), np.linalg.norm(d[:3, 3])


def test_a_perturbed_camera_goes_back_to_its_photographs_pose(textured_room):
    truth = camera(pose([2.0, -3.0, 1.0], [0.05, -0.04, -1.2]))
    photo = render_camera(textured_room, truth).rgb
    start = dataclasses.replace(truth, c2w=truth.c2w @ pose([0.4, 0.8, -0.3], [0.02, -0.015, 0.01]))
    rot0, t0 = errors(truth.c2w, start.c2w)
    got = align_camera(textured_room, start, photo, config=AlignConfig(rounds=3))
    rot1, t1 = errors(truth.c2w, got.camera.c2w)
    assert got.rounds_accepted >= 1
    # 0.94 deg and 2.7 cm at the start; about 0.17 deg and 0.8 cm are left (the
    # render's blurred depth edges bias the warp a little)
    assert rot1 < 0.25 * rot0 and t1 < 0.4 * t0, (rot0, rot1, t0, t1)
    assert got.mse_after < 0.05 * got.mse_before
    np.testing.assert_allclose(got.camera.c2w, start.c2w @ got.correction, atol=1e-12)
    # the returned MSE is that of the returned pose
    assert np.mean((render_camera(textured_room, got.camera).rgb - photo) ** 2) == pytest.approx(
        got.mse_after, rel=1e-4
    )
    assert (got.camera.fx, got.camera.width) == (start.fx, start.width)


def test_alignment_never_returns_a_worse_pose_and_keeps_to_its_bounds(textured_room):
    truth = camera(pose([0.0, 2.0, 0.0], [0.0, 0.0, -1.2]))
    photo = render_camera(textured_room, truth).rgb
    start = dataclasses.replace(truth, c2w=truth.c2w @ pose([0.0, 1.0, 0.0], [0.02, 0.0, 0.0]))
    # a correction of more than 0.01 degrees is refused: the camera stays put
    held = align_camera(textured_room, start, photo, config=AlignConfig(max_rotation_deg=0.01))
    assert held.rounds_accepted == 0
    np.testing.assert_array_equal(held.correction, np.eye(4))
    np.testing.assert_array_equal(held.camera.c2w, start.c2w)
    assert held.mse_after == held.mse_before
    # a photograph of something else: whatever is returned is no worse than the start
    noise = np.random.default_rng(0).random(photo.shape).astype(np.float32)
    got = align_camera(textured_room, start, noise)
    assert got.mse_after <= got.mse_before
    assert np.mean((render_camera(textured_room, got.camera).rgb - noise) ** 2) == pytest.approx(
        got.mse_after, rel=1e-4
    )


@pytest.mark.slow
def test_aligned_poses_are_checkpointed_and_the_aligned_scores_never_lower(jittered_object, tmp_path):
    scene = open_scene(jittered_object)
    cfg = preset("quick", **TINY, align={"steps": (30,), "eval": True})
    full = run_fit(scene, tmp_path / "full", cfg, show_progress=False)
    (entry,) = full.metrics["camera_alignment"]
    assert entry["step"] == 30 and entry["cameras"] == len(full.fitter.views) and entry["moved"] > 0
    assert entry["mse_after"] < entry["mse_before"]
    train, _ = split_indices(len(scene), cfg.views.holdout)
    moved = [not np.array_equal(a.c2w, scene.cameras[i].c2w) for a, i in zip(full.fitter.views.cameras, train)]
    assert sum(moved) == entry["moved"]
    # stopped after the alignment (checkpoint at 40), resumed: the same run, poses included
    assert run_fit(scene, tmp_path / "split", cfg, show_progress=False, stop_after=40) is None
    resumed = run_fit(scene, tmp_path / "split", cfg, resume=True, show_progress=False)
    # (Open3D's odometry sums in parallel: two runs agree to about 1e-12, not bit for bit)
    for a, b in zip(full.fitter.views.cameras, resumed.fitter.views.cameras):
        np.testing.assert_allclose(a.c2w, b.c2w, rtol=0, atol=1e-9)
    torch.testing.assert_close(full.fitter.grid.density, resumed.fitter.grid.density, rtol=1e-4, atol=1e-4)
    # the alignment's time is checkpointed too, and the throughput leaves it out
    m, r = full.metrics, resumed.metrics
    assert 0 < m["align_seconds"] < m["train_seconds"] and 0 < r["align_seconds"] < r["train_seconds"]
    assert m["samples_per_second"] == pytest.approx(
        full.fitter.samples_in_box / (m["train_seconds"] - m["align_seconds"])
    )
    (again,) = resumed.metrics["camera_alignment"]
    assert again["moved"] == entry["moved"] and again["mse_after"] == pytest.approx(entry["mse_after"], rel=1e-6)
    # each held-out view scores at least as well after its camera is aligned
    m = full.metrics
    for raw, aligned in zip(m["per_view"], m["aligned_per_view"]):
        assert aligned["psnr"] >= raw["psnr"] - 1e-9
    assert m["aligned_psnr_mean"] >= m["psnr_mean"]
    assert m["test_alignment"]["cameras"] == m["test_views"]


@pytest.mark.parametrize("rounds", [1, 2])
def test_a_fitters_pass_aligns_each_camera_with_the_configured_rounds(textured_room, rounds):
    truths = [camera(pose([2.0, -3.0 + k, 1.0], [0.05 * k, -0.04, -1.2])) for k in range(3)]
    photos = [render_camera(textured_room, c, "black").rgb for c in truths]
    starts = [dataclasses.replace(c, c2w=c.c2w @ pose([0.4, 0.8, -0.3], [0.02, -0.015, 0.01])) for c in truths]
    views = ViewSet(
        starts, torch.from_numpy(np.stack([np.round(p * 255) for p in photos]).astype(np.uint8)), None, "abc"
    )
    cfg = FitConfig(background=BackgroundConfig("black", "black"), align=FitAlignConfig(rounds=rounds))
    fitter = Fitter(cfg, views, textured_room)
    expected = [
        align_camera(
            textured_room, cam, views.target(i, np.zeros(3)), background="black", config=AlignConfig(rounds=rounds)
        )
        for i, cam in enumerate(starts)
    ]
    fitter.align_cameras()
    # (Open3D's odometry sums in parallel: two runs agree to about 1e-12, not bit for bit)
    for got, want in zip(fitter.views.cameras, expected):
        np.testing.assert_allclose(got.c2w, want.camera.c2w, rtol=0, atol=1e-9)
    # every camera moves; a second round is taken where it helps, and only when allowed
    accepted = [a.rounds_accepted for a in expected]
    assert min(accepted) >= 1 and max(accepted) == rounds, accepted


def test_alignment_rounds_must_be_positive():
    with pytest.raises(ConfigError, match="rounds"):
        FitAlignConfig(rounds=0)


def test_corrections_interpolate_along_the_geodesic_and_hold_beyond_the_ends():
    a, b = pose([0.0, 0.0, 1.0], [0.01, 0.0, 0.0]), pose([0.0, 0.0, 3.0], [0.03, 0.02, -0.01])
    # known out of order: sorted by time first
    mid, before, after, at_b = interpolate_corrections([10, 0], [b, a], [5, -3, 14, 10])
    np.testing.assert_allclose(mid, pose([0.0, 0.0, 2.0], [0.02, 0.01, -0.005]), atol=1e-12)
    np.testing.assert_allclose(before, a, atol=1e-12)
    np.testing.assert_allclose(after, b, atol=1e-12)
    np.testing.assert_allclose(at_b, b, atol=1e-12)
    # about different axes: a quarter of the way is a quarter of the angle between them, on the geodesic
    c, d = pose([2.0, 0.0, 0.0], [0, 0, 0]), pose([0.0, -3.0, 1.0], [0, 0, 0])
    (q,) = interpolate_corrections([0, 4], [c, d], [1])
    whole = motion_angle_deg(np.linalg.inv(c) @ d)
    assert motion_angle_deg(np.linalg.inv(c) @ q) == pytest.approx(whole / 4, rel=1e-9)
    assert motion_angle_deg(np.linalg.inv(q) @ d) == pytest.approx(3 * whole / 4, rel=1e-9)
    # one known correction holds everywhere; none is the identity
    np.testing.assert_allclose(interpolate_corrections([3], [b], [0, 9])[1], b, atol=1e-12)
    np.testing.assert_array_equal(interpolate_corrections([], [], [2])[0], np.eye(4))
    with pytest.raises(ValueError, match="same time"):
        interpolate_corrections([1, 1], [a, b], [0])


def test_held_out_cameras_take_the_drift_of_their_neighbours():
    """A trajectory whose pose error drifts linearly in time (a turn about a
    fixed axis and a shift, both growing per frame): the training cameras'
    corrections, interpolated, give the held-out cameras their true poses."""

    def error(i):
        return pose([0.1 * i, -0.05 * i, 0.02 * i], [0.002 * i, 0.0, -0.001 * i])

    truth = [camera(pose([0.0, 3.0 * i, 0.0], [0.1 * i, 0.0, -1.2])) for i in range(10)]
    recorded = [dataclasses.replace(c, c2w=c.c2w @ np.linalg.inv(error(i))) for i, c in enumerate(truth)]
    train, test = [1, 2, 4, 6, 7, 9], [0, 3, 5, 8]
    moved = interpolated_cameras(
        [recorded[i] for i in train], [truth[i] for i in train], train, [recorded[i] for i in test], test
    )
    for i, cam in zip(test[1:], moved[1:]):
        np.testing.assert_allclose(cam.c2w, truth[i].c2w, atol=1e-12)
        assert errors(recorded[i].c2w, truth[i].c2w)[0] > 0.1  # it was off before
    # frame 0 lies before the first training frame: it takes frame 1's correction
    np.testing.assert_allclose(moved[0].c2w, recorded[0].c2w @ error(1), atol=1e-12)
    assert (moved[0].fx, moved[0].width) == (recorded[0].fx, recorded[0].width)


def test_drift_correlation_tells_a_drift_from_independent_errors():
    drift = [pose([0.5 * np.sin(i / 8), 0.02 * i, 0.0], [0.001 * i, 0.01 * np.cos(i / 5), 0.0]) for i in range(40)]
    rng = np.random.default_rng(0)
    jitter = [pose(rng.normal(size=3), 0.01 * rng.normal(size=3)) for _ in range(400)]
    smooth, rough = drift_correlation(drift), drift_correlation(jitter)
    assert smooth["translation_lag1"] > 0.9 and smooth["rotation_lag1"] > 0.9, smooth
    assert abs(rough["translation_lag1"]) < 0.15 and abs(rough["rotation_lag1"]) < 0.15, rough
    # alternating errors anticorrelate
    flip = drift_correlation([pose([(-1) ** i, 0, 0], [0.01 * (-1) ** i, 0, 0]) for i in range(10)])
    assert flip["translation_lag1"] < -0.9 and flip["rotation_lag1"] < -0.9, flip
    # too few, or nothing moved: no figure
    assert drift_correlation(drift[:2]) == {"translation_lag1": None, "rotation_lag1": None}
    assert drift_correlation([np.eye(4)] * 5)["rotation_lag1"] is None
    # corrections_between inverts the composition
    a, b = camera(drift[3]), camera(drift[7])
    np.testing.assert_allclose(a.c2w @ corrections_between([a], [b])[0], b.c2w, atol=1e-12)


def test_interpolated_scores_need_aligned_training_cameras():
    with pytest.raises(ConfigError, match="interpolate.*alignment steps"):
        FitAlignConfig(interpolate=True)


def test_held_out_cameras_borrowing_aligned_neighbours_corrections_come_closer(textured_room):
    """A pass along the wall whose pose error drifts (0.8 to 1.5 degrees,
    2 to 3.5 cm): the training cameras are aligned to their photographs, and the
    held-out cameras, never aligned, get nearer their true poses and render
    nearer their photographs with the interpolated corrections."""

    def error(i):
        return pose([0.6 + 0.08 * i, -0.4 - 0.05 * i, 0.2], [0.015 + 0.002 * i, -0.01 - 0.001 * i, 0.005])

    truth = [camera(pose([0.0, 2.0 * i - 8.0, 0.0], [0.03 * i - 0.12, 0.0, -1.2])) for i in range(9)]
    recorded = [dataclasses.replace(c, c2w=c.c2w @ error(i)) for i, c in enumerate(truth)]
    photos = [render_camera(textured_room, c).rgb for c in truth]
    train, test = [0, 1, 3, 4, 6, 8], [2, 5, 7]
    aligned = [align_camera(textured_room, recorded[i], photos[i], config=AlignConfig(rounds=3)).camera for i in train]
    moved = interpolated_cameras([recorded[i] for i in train], aligned, train, [recorded[i] for i in test], test)
    for i, cam in zip(test, moved):
        rot0, t0 = errors(truth[i].c2w, recorded[i].c2w)
        rot1, t1 = errors(truth[i].c2w, cam.c2w)
        before = np.mean((render_camera(textured_room, recorded[i]).rgb - photos[i]) ** 2)
        after = np.mean((render_camera(textured_room, cam).rgb - photos[i]) ** 2)
        # measured: rotation error down 8-17x, translation 4-13x, MSE 5-45x
        assert rot1 < 0.25 * rot0 and t1 < 0.35 * t0, (i, rot0, rot1, t0, t1)
        assert after < 0.3 * before, (i, before, after)
