"""Aligning cameras to a fitted grid: photometric pose refinement.

Poses of real scans come from depth tracking (7-Scenes' KinectFusion,
ScanNet's BundleFusion) and are off by centimetres and about a degree for
the colour camera (Brachmann et al., "On the Limits of Pseudo Ground Truth
in Visual Camera Re-localisation", ICCV 2021; on the kitchen sample a
first alignment pass at 5 % of the fit moves the training cameras by 2.4 cm
and 0.70 degrees RMS).
A grid fitted to such views blurs, and a held-out view scored at its
recorded pose carries its own pose error into the figure.

:func:`align_camera` moves one camera so that the grid's render matches
its photograph: the grid is rendered at the current pose (colour and
expected depth), and Open3D's RGB-D odometry with the photometric term
only (Steinbruecker et al. 2011) warps that render into the photograph,
coarse to fine, and returns the rigid motion that minimises the intensity
difference. Render and align again for ``rounds`` rounds; each round is
kept only if the render's MSE against the photograph went down and the
total correction stays within bounds, so alignment never makes a camera
worse by the measure it is scored with. The odometry treats the camera as
an ideal pinhole (render and photograph are both distorted alike, so
mild lens distortion only weakens the warp's accuracy at the borders).

Cameras whose photographs must not be used (held-out views of a
sequence) can borrow the corrections instead: :func:`interpolated_cameras`
moves each by the training cameras' corrections interpolated in capture
order. Depth-tracked pose errors drift rather than jump: on the kitchen
sample a training camera's correction correlates 0.80 (translation) and
0.85 (rotation) with the next one's, a third of a second later
(:func:`drift_correlation`, reported by the fitter as ``correction_drift``).

All poses are OpenCV camera-to-world; a correction ``C`` is the motion in
the camera's own frame, ``aligned.c2w = camera.c2w @ C``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ...geometry.camera import Camera
from ..config import AlignConfig
from ..evaluate.metrics import mse, render_camera
from ..grid.plenoxel_grid import PlenoxelGrid


@dataclass(frozen=True)
class CameraAlignment:
    """One camera's alignment.

    Attributes:
        camera: the aligned camera (the input's size and intrinsics, OpenCV c2w).
        correction: (4, 4) motion in the camera frame, ``camera.c2w = before.c2w @ correction``
            (the identity when nothing was accepted).
        mse_before, mse_after: the render's MSE against the photograph at the
            alignment size, at the input pose and at the returned one.
        rounds_accepted: how many rounds improved the MSE and were kept.
    """

    camera: Camera
    correction: np.ndarray
    mse_before: float
    mse_after: float
    rounds_accepted: int

    @property
    def rotation_deg(self) -> float:
        """The correction's rotation angle in degrees."""
        return motion_angle_deg(self.correction)

    @property
    def translation(self) -> float:
        """The correction's camera displacement, in world units."""
        return float(np.linalg.norm(self.correction[:3, 3]))


def align_camera(
    grid: PlenoxelGrid,
    camera: Camera,
    image: np.ndarray,
    *,
    background="black",
    config: AlignConfig | None = None,
    backend: str = "auto",
    near_clip: float = 0.0,
) -> CameraAlignment:
    """Align ``camera`` (OpenCV c2w, world frame of the grid) to its
    photograph ``image`` (H, W, 3) float in [0, 1] at the camera's size,
    rendering the grid over ``background`` (a name or a background model)."""
    import open3d as o3d

    cfg = config or AlignConfig()
    small = _alignment_size(camera, cfg.max_side)
    cam = camera.scaled(*small)
    target = _resize(image, small)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm()
    iterations = _pyramid(cfg.iterations, min(small))
    best = np.eye(4)
    render = render_camera(grid, cam, background, backend, near_clip)
    mse_before = best_mse = mse(render.rgb, target)
    accepted = 0
    for _ in range(cfg.rounds):
        depth = np.where(render.alpha >= cfg.min_alpha, render.depth, 0.0).astype(np.float32)
        valid = depth[depth > 0]
        if len(valid) < 64:  # too little of the grid in view to align against
            break
        median = float(np.median(valid))
        option = o3d.pipelines.odometry.OdometryOption(
            o3d.utility.IntVector(iterations), cfg.depth_diff * median, 0.0, float(valid.max()) * 1.01
        )
        ok, motion, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
            _rgbd(render.rgb, depth), _rgbd(target, depth), intrinsic, np.eye(4), jacobian, option
        )
        if not ok:
            break
        # odometry maps points of the render's camera into the photograph's: the photograph's pose is c2w @ motion^-1
        trial = best @ np.linalg.inv(motion)
        if not _within(trial, median, cfg):
            break
        moved = replace(cam, c2w=camera.c2w @ trial)
        render_t = render_camera(grid, moved, background, backend, near_clip)
        err = mse(render_t.rgb, target)
        if err >= best_mse:
            break
        best, best_mse, render, accepted = trial, err, render_t, accepted + 1
    return CameraAlignment(replace(camera, c2w=camera.c2w @ best), best, mse_before, best_mse, accepted)


def align_cameras(
    grid: PlenoxelGrid,
    cameras: Sequence[Camera],
    images: Sequence[np.ndarray],
    *,
    background="black",
    config: AlignConfig | None = None,
    backend: str = "auto",
    near_clip: float = 0.0,
    on_camera=None,
) -> list[CameraAlignment]:
    """:func:`align_camera` for each camera and its image (``on_camera()``
    is called after each, for progress)."""
    out = []
    for cam, img in zip(cameras, images):
        out.append(
            align_camera(grid, cam, img, background=background, config=config, backend=backend, near_clip=near_clip)
        )
        if on_camera is not None:
            on_camera()
    return out


def summarize(alignments: Sequence[CameraAlignment]) -> dict:
    """Figures of a set of alignments: cameras moved, RMS translation (world
    units) and rotation (degrees), mean MSE before and after."""
    if not alignments:
        return {"cameras": 0, "moved": 0}
    return {
        "cameras": len(alignments),
        "moved": int(sum(a.rounds_accepted > 0 for a in alignments)),
        **motion_rms([a.correction for a in alignments]),
        "mse_before": float(np.mean([a.mse_before for a in alignments])),
        "mse_after": float(np.mean([a.mse_after for a in alignments])),
    }


def interpolate_corrections(
    known_at: Sequence[float], corrections: Sequence[np.ndarray], query_at: Sequence[float]
) -> list[np.ndarray]:
    """Corrections ((4, 4) rigid motions) at the times ``query_at``, from
    those known at the distinct times ``known_at``: linear in time between
    the nearest known times on either side (the rotation along the geodesic,
    the translation along the line), the nearest known one beyond the ends,
    the identity when none is known. Times are any increasing measure of
    capture order (frame indices)."""
    if not len(corrections):
        return [np.eye(4) for _ in query_at]
    order = np.argsort(np.asarray(known_at, np.float64), kind="stable")
    t = np.asarray(known_at, np.float64)[order]
    if np.any(np.diff(t) == 0):
        raise ValueError(f"two corrections are known at the same time: {sorted(known_at)}")
    m = np.stack([np.asarray(corrections[i], np.float64) for i in order])
    q = np.clip(np.asarray(query_at, np.float64), t[0], t[-1])
    out = np.tile(np.eye(4), (len(q), 1, 1))
    if len(t) == 1:
        out[:, :3] = m[0, :3]
        return list(out)
    out[:, :3, :3] = Slerp(t, Rotation.from_matrix(m[:, :3, :3]))(q).as_matrix()
    for axis in range(3):
        out[:, axis, 3] = np.interp(q, t, m[:, axis, 3])
    return list(out)


def interpolated_cameras(
    recorded: Sequence[Camera],
    aligned: Sequence[Camera],
    frames: Sequence[int],
    cameras: Sequence[Camera],
    camera_frames: Sequence[int],
) -> list[Camera]:
    """``cameras`` (at the sequence's frame indices ``camera_frames``) moved
    by the corrections that took the ``recorded`` cameras at ``frames`` to
    their ``aligned`` poses, interpolated in capture order
    (:func:`interpolate_corrections`). No photograph of ``cameras`` is used,
    so held-out views scored at these poses stay held out. All OpenCV
    camera-to-world, corrections in each camera's own frame."""
    moves = interpolate_corrections(frames, corrections_between(recorded, aligned), camera_frames)
    return [replace(cam, c2w=cam.c2w @ m) for cam, m in zip(cameras, moves)]


def corrections_between(before: Sequence[Camera], after: Sequence[Camera]) -> list[np.ndarray]:
    """Each camera's (4, 4) motion in its own frame, ``after.c2w = before.c2w @ C``."""
    return [np.linalg.inv(b.c2w) @ a.c2w for b, a in zip(before, after)]


def drift_correlation(corrections: Sequence[np.ndarray]) -> dict:
    """How smoothly corrections (in capture order) drift: the lag-one
    correlation of successive corrections' translations and of their rotation
    vectors, each with its mean removed (None with fewer than 3, or when
    nothing moved). Near 1, neighbours share their errors and
    :func:`interpolated_cameras` carries them over; near 0, each frame's
    error is its own and interpolation cannot help."""
    out = {"translation_lag1": None, "rotation_lag1": None}
    if len(corrections) < 3:
        return out
    m = np.stack([np.asarray(c, np.float64) for c in corrections])
    for key, y in (
        ("translation_lag1", m[:, :3, 3]),
        ("rotation_lag1", Rotation.from_matrix(m[:, :3, :3]).as_rotvec()),
    ):
        y = y - y.mean(0)
        scale = np.sqrt((y[:-1] ** 2).sum() * (y[1:] ** 2).sum())
        if scale > 1e-18:
            out[key] = float((y[:-1] * y[1:]).sum() / scale)
    return out


def motion_rms(motions: Sequence[np.ndarray]) -> dict:
    """RMS displacement (world units) and rotation angle (degrees) of (4, 4) rigid motions."""
    t = np.array([np.linalg.norm(m[:3, 3]) for m in motions])
    r = np.array([motion_angle_deg(m) for m in motions])
    return {"translation_rms": float(np.sqrt(np.mean(t**2))), "rotation_rms_deg": float(np.sqrt(np.mean(r**2)))}


def _alignment_size(camera: Camera, max_side: int) -> tuple[int, int]:
    w, h = camera.size_within(max_side)
    return max(8, w), max(8, h)


def _pyramid(iterations: tuple, short_side: int, min_side: int = 48) -> list:
    """The finest levels of ``iterations`` whose coarsest level keeps ``min_side`` pixels."""
    levels = len(iterations)
    while levels > 1 and short_side / 2 ** (levels - 1) < min_side:
        levels -= 1
    return list(iterations[-levels:])


def _resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    img = np.asarray(image, np.float32)
    if (img.shape[1], img.shape[0]) == size:
        return img
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def _rgbd(rgb: np.ndarray, depth: np.ndarray):
    import open3d as o3d

    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(np.clip(rgb, 0, 1), dtype=np.float32)),
        o3d.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
        depth_scale=1.0,
        depth_trunc=float(np.inf),
        convert_rgb_to_intensity=True,
    )


def motion_angle_deg(motion: np.ndarray) -> float:
    """The rotation angle of a (4, 4) rigid motion, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(motion[:3, :3]) - 1) / 2, -1.0, 1.0))))


def _within(correction: np.ndarray, median_depth: float, cfg: AlignConfig) -> bool:
    return (
        motion_angle_deg(correction) <= cfg.max_rotation_deg
        and np.linalg.norm(correction[:3, 3]) <= cfg.max_translation * median_depth
    )
