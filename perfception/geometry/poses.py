"""New cameras from a capture's cameras: PeRFception's random poses, orbits
and rescaled camera sets.

Every camera here is a :class:`~.camera.Camera` (OpenCV axes,
camera-to-world, world frame of the capture).

Random poses (the paper's appendix): draw two training cameras whose
relative rotation is below ``max_rotation_deg`` *and* whose centres are
closer than ``max_translation`` (the appendix's loop condition reads "and"
where it means "or": a pair is redrawn when either is too large); place the
new camera at ``s ~ U(0, 1)`` between them, the rotation interpolated along
the relative axis-angle (scipy's ``Rotation``), the centre linearly; take
intrinsics and image size from a random training camera and scale it to
``longest_side`` pixels. Defaults: 40 degrees (the released code; the paper
says pi/24, 7.5 degrees) and 0.5 in the unit-cube frame of the scene
(distances are divided by ``unit_scale``, the scene's normalisation radius).
Instead of redrawing until a pair passes, the pairs that pass are listed
and one is drawn uniformly, which is the same distribution and cannot loop
forever.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import InputError
from ..options import ConfigError, JsonConfig, nonnegative, positive
from .camera import Camera
from .conventions import look_at
from .scene import SKIP_DUPLICATE_POSE, SKIP_FAR_CAMERA, SKIP_IMAGE_SIZE, Scene, SkippedFrame

#: the most cameras one orbit or set of random poses holds
MAX_CAMERAS = 100_000


@dataclass(frozen=True)
class RandomPoseConfig(JsonConfig):
    """Attributes:
    count: poses per scene.
    max_rotation_deg: largest relative rotation of the two cameras drawn (degrees).
    max_translation: largest distance of their centres, in units of the median
        camera distance from the scene centre (the reference normalises that
        distance to 1; see :func:`pose_unit`).
    longest_side: image size of the new cameras (longest side, pixels; aspect kept).
    seed: seeds every draw.
    """

    count: int = positive(50)
    max_rotation_deg: float = positive(40.0)
    max_translation: float = positive(0.5)
    longest_side: int = positive(300)
    seed: int = nonnegative(0)

    def __post_init__(self):
        super().__post_init__()
        if self.count > MAX_CAMERAS:
            raise ConfigError(
                "count",
                self.count,
                f"is more than the {MAX_CAMERAS:,} cameras one run makes",
                f"give {MAX_CAMERAS:,} or fewer",
            )


def scaled_camera(cam: Camera, scale: float | None = None, longest_side: int | None = None) -> Camera:
    """``cam`` resized by ``scale``, or to ``longest_side`` pixels (aspect kept)."""
    s = scale if scale is not None else longest_side / max(cam.width, cam.height)
    return cam.scaled(max(1, round(cam.width * s)), max(1, round(cam.height * s)))


def eligible_pairs(cameras: Sequence[Camera], max_rotation_deg: float, max_translation: float, unit_scale: float = 1.0):
    """(K, 2) index pairs i < j of cameras within both thresholds."""
    rots = Rotation.from_matrix(np.stack([c.c2w[:3, :3] for c in cameras]))
    centres = np.stack([c.center for c in cameras]) / unit_scale
    pairs = []
    for i in range(len(cameras)):
        rel = (rots[i].inv() * rots[i + 1 :]).magnitude() if i + 1 < len(cameras) else np.zeros(0)
        dist = np.linalg.norm(centres[i + 1 :] - centres[i], axis=1)
        for k in np.flatnonzero((np.degrees(rel) < max_rotation_deg) & (dist < max_translation)):
            pairs.append((i, i + 1 + int(k)))
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def random_poses(cameras: Sequence[Camera], config: RandomPoseConfig = RandomPoseConfig(), unit_scale: float = 1.0):
    """``config.count`` cameras between pairs of ``cameras`` (see the module docstring)."""
    pairs = eligible_pairs(cameras, config.max_rotation_deg, config.max_translation, unit_scale)
    if len(pairs) == 0:
        raise InputError(
            None,
            f"no two training cameras are within {config.max_rotation_deg:g} degrees and "
            f"{config.max_translation:g} x the camera distance of each other",
            "raise ${max_rotation_deg} or ${max_translation}",
        )
    rng = np.random.default_rng(config.seed)
    out = []
    for _ in range(config.count):
        i, j = pairs[rng.integers(len(pairs))]
        s = float(rng.uniform())
        a, b = cameras[i], cameras[j]
        key = Rotation.from_matrix(np.stack([a.c2w[:3, :3], b.c2w[:3, :3]]))
        c2w = np.eye(4)
        c2w[:3, :3] = Slerp([0.0, 1.0], key)(s).as_matrix()  # the axis-angle of R_a^T R_b, scaled by s
        c2w[:3, 3] = (1 - s) * a.center + s * b.center
        intr = cameras[int(rng.integers(len(cameras)))]
        cam = Camera(intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, c2w, intr.distortion)
        out.append(scaled_camera(cam, longest_side=config.longest_side))
    return out


def pose_unit(cameras: Sequence[Camera], center) -> float:
    """The length ``max_translation`` is measured in: the median distance of
    the cameras from the scene centre (world units)."""
    d = [float(np.linalg.norm(c.center - np.asarray(center, dtype=np.float64))) for c in cameras]
    return float(np.median(d)) if d else 1.0


def mean_up(cameras: Sequence[Camera]) -> np.ndarray:
    """The cameras' mean up direction (OpenCV: minus the camera y axis), unit length."""
    up = -np.mean([c.c2w[:3, 1] for c in cameras], axis=0)
    n = np.linalg.norm(up)
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def up_rotation(cameras: Sequence[Camera]) -> np.ndarray:
    """The smallest rotation taking the cameras' mean up to +z (object cubes
    are turned with it, so the cube's z and the background's latitude are
    the capture's up)."""
    up = -np.mean([c.c2w[:3, 1] for c in cameras], axis=0)
    if np.linalg.norm(up) < 1e-9:
        return np.eye(3)
    rot, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up / np.linalg.norm(up)])
    return rot.as_matrix()


def orbit_cameras(cameras: Sequence[Camera], center, count: int, longest_side: int | None = None) -> list:
    """``count`` cameras on a circle around the axis through ``center`` along
    the cameras' mean up: at their median distance from that axis and median
    height along it, looking at ``center``, with the first camera's intrinsics."""
    if not 1 <= count <= MAX_CAMERAS:
        raise InputError(None, f"an orbit of {count} cameras", f"give between 1 and {MAX_CAMERAS:,} cameras")
    center = np.asarray(center, dtype=np.float64)
    up = mean_up(cameras)
    rel = np.stack([c.center for c in cameras]) - center
    height = float(np.median(rel @ up))
    radial = rel - np.outer(rel @ up, up)
    radius = float(np.median(np.linalg.norm(radial, axis=1)))
    e1 = radial[int(np.argmax(np.linalg.norm(radial, axis=1) > 0))]
    e1 = e1 / max(np.linalg.norm(e1), 1e-12)
    e2 = np.cross(up, e1)
    ref = cameras[0]
    out = []
    for k in range(count):
        a = 2 * math.pi * k / count
        eye = center + height * up + radius * (math.cos(a) * e1 + math.sin(a) * e2)
        cam = Camera(ref.width, ref.height, ref.fx, ref.fy, ref.cx, ref.cy, look_at(eye, center, up), ref.distortion)
        out.append(scaled_camera(cam, longest_side=longest_side) if longest_side else cam)
    return out


def cube_ring_cameras(normalization, count: int = 12, size: int = 256) -> list:
    """For a scene that came without cameras (a converted svox2 grid or a
    released checkpoint): ``count`` cameras (OpenCV camera-to-world, square
    ``size`` images, 50 degree field of view) on a ring about the cube's up
    axis (unit +z), 2.5 radii out and 1 radius up, looking at its centre.
    They stand in for training cameras to place random poses and orbits by."""
    rot = np.eye(3) if normalization.rotation is None else np.asarray(normalization.rotation, np.float64)
    e1, e2, up = rot.T  # the cube's x, y and z axes in the world
    c = np.asarray(normalization.center, np.float64)
    r = float(normalization.radius)
    f = 0.5 * size / math.tan(math.radians(25))
    out = []
    for k in range(count):
        a = 2 * math.pi * k / count
        eye = c + r * (2.5 * (math.cos(a) * e1 + math.sin(a) * e2) + up)
        out.append(Camera(size, size, f, f, (size - 1) / 2, (size - 1) / 2, look_at(eye, c, up)))
    return out


def object_frames(scene: Scene, size_tolerance: float = 0.1, distance_factor: float = 5.0) -> Scene:
    """The frames of an object capture the reference fits (PeRFception's CO3D
    reading): frames whose image width or height is more than
    ``size_tolerance`` from the median are dropped, then cameras farther than
    ``distance_factor`` x the median distance from the cameras' median centre,
    then repeated poses (the first is kept). The dropped ones are counted in
    ``scene.skipped``."""
    cams = [r.camera for r in scene.records]
    if not cams:
        return scene
    sizes = np.array([[c.width, c.height] for c in cams], dtype=np.float64)
    med = np.median(sizes, axis=0)
    centres = np.stack([c.center for c in cams])
    dist = np.linalg.norm(centres - np.median(centres, axis=0), axis=1)
    far = dist > distance_factor * max(float(np.median(dist)), 1e-12)
    keep, skipped, seen = [], [], []
    for i, (c, rec) in enumerate(zip(cams, scene.records)):
        off = np.abs(sizes[i] - med) / med
        if off.max() > size_tolerance:
            skipped.append(
                SkippedFrame(
                    rec.name,
                    f"image {c.width}x{c.height} is far from the median {med[0]:.0f}x{med[1]:.0f}",
                    SKIP_IMAGE_SIZE,
                )
            )
        elif far[i]:
            skipped.append(
                SkippedFrame(
                    rec.name,
                    f"camera {dist[i]:.3g} from the cameras' median centre, over {distance_factor:g}x their median",
                    SKIP_FAR_CAMERA,
                )
            )
        elif any(np.allclose(c.c2w, s.c2w, atol=1e-9) for s in seen):
            skipped.append(SkippedFrame(rec.name, "the same pose as an earlier frame", SKIP_DUPLICATE_POSE))
        else:
            keep.append(i)
            seen.append(c)
    return scene.select(keep, skipped)
