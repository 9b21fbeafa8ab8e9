"""Random poses, orbits and rescaled cameras (perfception/geometry/poses.py)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perfception.errors import InputError
from perfception.geometry.camera import Camera
from perfception.geometry.conventions import look_at
from perfception.geometry.poses import RandomPoseConfig, eligible_pairs, mean_up, orbit_cameras, random_poses


def ring(n=24, radius=3.0, height=0.5, w=200, h=100):
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n
        eye = np.array([radius * math.cos(a), radius * math.sin(a), height])
        cams.append(Camera(w, h, 150.0 + k, 150.0 + k, w / 2, h / 2, look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))))
    return cams


def angle_deg(a, b):
    return float(np.degrees((Rotation.from_matrix(a[:3, :3]).inv() * Rotation.from_matrix(b[:3, :3])).magnitude()))


def test_only_pairs_within_both_thresholds_are_drawn():
    cams = ring()  # neighbours 15 degrees and 0.78 apart
    pairs = eligible_pairs(cams, 20.0, 1.0)
    assert len(pairs) == 24  # each camera with its next neighbour only
    for i, j in pairs:
        assert angle_deg(cams[i].c2w, cams[j].c2w) < 20 and np.linalg.norm(cams[i].center - cams[j].center) < 1.0
    assert len(eligible_pairs(cams, 20.0, 0.5)) == 0  # translation too tight ("or", not "and")
    assert len(eligible_pairs(cams, 10.0, 1.0)) == 0  # rotation too tight
    assert len(eligible_pairs(cams, 20.0, 0.5, unit_scale=0.5)) == 0
    assert len(eligible_pairs(cams, 20.0, 1.0, unit_scale=0.5)) == 0  # 0.78 world = 1.57 unit-cube units


def test_random_poses_lie_between_their_pair_and_are_seeded():
    cams = ring()
    cfg = RandomPoseConfig(count=30, max_rotation_deg=20.0, max_translation=1.0, longest_side=100, seed=3)
    poses = random_poses(cams, cfg)
    assert len(poses) == 30
    again = random_poses(cams, cfg)
    assert all(np.array_equal(p.c2w, q.c2w) and p.fx == q.fx for p, q in zip(poses, again))
    other = random_poses(cams, RandomPoseConfig(**{**cfg.__dict__, "seed": 4}))
    assert not all(np.array_equal(p.c2w, q.c2w) for p, q in zip(poses, other))
    for p in poses:
        assert max(p.width, p.height) == 100 and p.width == 2 * p.height
        # on the ring's chord between two neighbours, looking at the centre (rotation interpolated too)
        assert np.hypot(*p.center[:2]) == pytest.approx(3.0, rel=0.01) and p.center[2] == pytest.approx(0.5)
        near = min(cams, key=lambda c: np.linalg.norm(c.center - p.center))
        assert angle_deg(p.c2w, near.c2w) < 15.0 + 1e-6
        to_centre = -p.center / np.linalg.norm(p.center)
        assert float(p.forward @ to_centre) > math.cos(math.radians(1.0))
        assert np.allclose(p.c2w[:3, :3].T @ p.c2w[:3, :3], np.eye(3), atol=1e-9)
    with pytest.raises(InputError, match="no two training cameras"):
        random_poses(cams, RandomPoseConfig(max_rotation_deg=5.0))


def test_orbit_circles_the_up_axis_at_the_cameras_distance_and_height():
    cams = ring(n=10, radius=4.0, height=1.0)
    orbit = orbit_cameras(cams, np.zeros(3), 8, longest_side=64)
    assert np.allclose(mean_up(cams), [0, 0, 1], atol=0.3)
    for c in orbit:
        assert np.hypot(*c.center[:2]) == pytest.approx(4.0) and c.center[2] == pytest.approx(1.0, abs=1e-6)
        assert float(c.forward @ (-c.center / np.linalg.norm(c.center))) == pytest.approx(1.0)
        assert max(c.width, c.height) == 64
    angles = [math.atan2(c.center[1], c.center[0]) for c in orbit]
    steps = np.diff(np.unwrap(angles))
    np.testing.assert_allclose(steps, 2 * math.pi / 8)


def test_object_frames_drops_odd_sizes_far_cameras_and_repeated_poses():
    from perfception.geometry.poses import object_frames
    from perfception.geometry.scene import (
        SKIP_DUPLICATE_POSE,
        SKIP_FAR_CAMERA,
        SKIP_IMAGE_SIZE,
        FrameRecord,
        Scene,
    )

    cams = ring(n=12)
    odd = Camera(200, 130, 150.0, 150.0, 100, 65, cams[3].c2w)  # height 30 % off the median
    far = Camera(200, 100, 150.0, 150.0, 100, 50, look_at(np.array([40.0, 0, 0]), np.zeros(3)))
    recs = [FrameRecord(f"f{i}", c) for i, c in enumerate(cams)]
    recs[3] = FrameRecord("f3", odd)
    recs.insert(6, FrameRecord("dup", cams[5]))
    recs.append(FrameRecord("far", far))
    scene = Scene(__import__("pathlib").Path("x"), "nerf", recs, lambda i, r: None)
    kept = object_frames(scene)
    assert [r.name for r in kept.records] == [f"f{i}" for i in range(12) if i != 3]
    kinds = {s.name: s.kind for s in kept.skipped}
    assert kinds == {"f3": SKIP_IMAGE_SIZE, "dup": SKIP_DUPLICATE_POSE, "far": SKIP_FAR_CAMERA}
