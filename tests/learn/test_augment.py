"""The training augmentations (3D for both tasks, 2D, background augmentation)."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from perfception.learn.augment import (
    CLASSIFICATION_AUGMENT,
    NO_AUGMENT,
    AugmentConfig,
    augment_points,
    background_augment,
    elastic_distortion,
)


def test_augmentations_are_seeded_and_switchable():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 3, (2000, 3))
    feats = rng.normal(size=(2000, 4)).astype(np.float32)
    labels = rng.integers(0, 5, 2000)
    a = augment_points(pts, feats, labels, AugmentConfig(), np.random.default_rng(7))
    b = augment_points(pts, feats, labels, AugmentConfig(), np.random.default_rng(7))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    p, f, l = a
    assert 0.5 * len(pts) < len(p) < len(pts)  # dropout removed some
    only_crop = AugmentConfig(
        rotate_z=False,
        scale=None,
        flip=(),
        translate=0.0,
        elastic=(),
        dropout=0.0,
        feature_jitter=0.0,
        crop=0.5,
        crop_probability=1.0,
    )
    c, _, _ = augment_points(pts, feats, labels, only_crop, np.random.default_rng(7))
    assert 0.15 * len(pts) < len(c) < 0.35 * len(pts)  # a quarter of the footprint
    c, _, _ = augment_points(pts, feats, labels, replace(only_crop, crop_probability=0.0), np.random.default_rng(7))
    assert len(c) == len(pts)
    same = augment_points(pts, feats, labels, AugmentConfig(enabled=False), np.random.default_rng(7))
    np.testing.assert_array_equal(same[0], pts)
    # Rotation about z keeps heights (up to scaling and translation): z ordering is preserved.
    only_rot = AugmentConfig(scale=None, flip=(), translate=0.0, elastic=(), dropout=0.0, crop=1.0, jitter=0.0)
    q, _, _ = augment_points(pts, feats, labels, only_rot, np.random.default_rng(3))
    np.testing.assert_allclose(q[:, 2], pts[:, 2] - pts[:, 2].mean(), atol=1e-9)
    np.testing.assert_allclose(
        np.linalg.norm(q[:, :2], axis=1), np.linalg.norm(pts[:, :2] - pts[:, :2].mean(0), axis=1), atol=1e-9
    )


def test_elastic_distortion_is_smooth_and_bounded():
    # 1,000 points, each with a twin 1 cm away: twins must move almost alike,
    # while random pairs (mostly tens of cm apart) move differently.
    rng = np.random.default_rng(4)
    base = rng.uniform(0, 2, (1000, 3))
    offset = rng.normal(size=(1000, 3))
    pts = np.concatenate([base, base + 0.01 * offset / np.linalg.norm(offset, axis=1, keepdims=True)])
    moved = elastic_distortion(pts, 0.2, 0.1, rng)
    disp = moved - pts
    assert 0.01 < np.abs(disp).max() < 0.3
    twins = np.abs(disp[:1000] - disp[1000:]).mean()
    strangers = np.abs(disp[:1000] - disp[rng.permutation(1000)]).mean()
    assert twins < 0.2 * strangers, (twins, strangers)


def test_voxel_augmentation_keeps_the_cloud_and_drops_about_the_dropout_share():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 20, (2000, 3))
    f = np.ones((2000, 28), np.float32)
    q, g, _ = augment_points(p, f, None, CLASSIFICATION_AUGMENT, np.random.default_rng(1))
    assert 0.75 < len(q) / len(p) < 0.85
    assert np.linalg.norm(q.mean(0)) < 4  # turned about the centre (now the origin), shifted <= 2 per axis
    assert np.abs(g[:, :27] - 1).max() > 0 and np.all(g[:, 27] == 1)  # SH jittered, density not
    same, _, _ = augment_points(p, f, None, NO_AUGMENT, rng)
    assert same is p


def test_background_augmentation_pastes_the_scaled_foreground_over_another_background():
    rng = np.random.default_rng(0)
    h, w = 40, 60
    fg = np.zeros((h, w, 3), np.float32)
    fg[..., 0] = 1.0
    alpha = np.zeros((h, w), np.float32)
    alpha[10:30, 20:40] = 1.0
    bg = rng.uniform(size=(80, 120, 3)).astype(np.float32)
    same = background_augment(fg, alpha, bg, np.random.default_rng(1), scale_range=(1.0, 1.0))
    bg_small = cv2.resize(bg, (w, h), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(same[10:30, 20:40], fg[10:30, 20:40], atol=1e-6)
    np.testing.assert_allclose(same[:5], bg_small[:5], atol=1e-6)
    a = background_augment(fg, alpha, bg, np.random.default_rng(7))
    b = background_augment(fg, alpha, bg, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    half = background_augment(fg, alpha, bg, np.random.default_rng(1), scale_range=(0.5, 0.5))
    red = (half[..., 0] > 0.99) & (half[..., 1] < 0.01)
    assert red.sum() == pytest.approx(alpha.sum() / 4, rel=0.25)
    ys, xs = np.nonzero(red)
    assert abs(ys.mean() - (h - 1) / 2) < 1 and abs(xs.mean() - (w - 1) / 2) < 1  # about the centre
