"""Seeded object-centric scenes: one object, optionally on a ground plane,
seen by cameras on a sphere that look at it (the CO3D / NeRF-synthetic setup).

World frame: z up, the object roughly inside the ball of radius 1 around
the origin, the ground (if any) at the object's lowest point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...options import check_fields
from ..camera import Camera
from ..classes import nyu40_id
from ..conventions import look_at
from .room import _material
from .shapes import box, concat, cylinder, sphere
from .world import Material, World, WorldObject


@dataclass(frozen=True)
class ObjectConfig:
    """Attributes:
    seed: everything random derives from it.
    ground: put a textured ground plane under the object.
    environment: surround everything with a textured room-sized dome and a
        few pillars (every ray hits something, so no constant background can
        stand in for what is behind the object; images are opaque).
    parts: how many primitives make up the object.
    spacing: largest vertex spacing of the meshes.
    """

    seed: int = 0
    ground: bool = False
    environment: bool = False
    parts: int = 4
    spacing: float = 0.03

    def __post_init__(self):
        check_fields(self, positive=("parts", "spacing"))


def make_object_world(config: ObjectConfig = ObjectConfig()) -> World:
    """A toy-like object of boxes, cylinders and spheres (NYU40 'otherprop')."""
    rng = np.random.default_rng(config.seed)
    sp = config.spacing
    parts = [box([0, 0, -0.35], [1.0, 0.8, 0.3], sp)]  # a base, so the object is one connected thing
    for _ in range(config.parts - 1):
        kind = rng.integers(3)
        c = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25), rng.uniform(-0.15, 0.3)])
        if kind == 0:
            parts.append(box(c, rng.uniform(0.2, 0.5, size=3), sp))
        elif kind == 1:
            parts.append(cylinder(c - [0, 0, 0.2], rng.uniform(0.1, 0.22), rng.uniform(0.3, 0.7), sp))
        else:
            parts.append(sphere(c, rng.uniform(0.15, 0.3), sp))
    objects = [WorldObject("object", nyu40_id("otherprop"), concat(parts), _material(rng))]
    if config.ground:
        ground_mat = Material((0.6, 0.6, 0.55), "checker", 0.4, (1.0, 0.0, 0.0), 0.3)
        objects.append(WorldObject("ground", nyu40_id("floor"), box([0, 0, -0.55], [6.0, 6.0, 0.1], 0.25), ground_mat))
    if config.environment:
        objects += _environment(rng)
    return World(objects, light=(2.0, -1.5, 3.0), ambient=0.5)


def _environment(rng: np.random.Generator) -> list:
    """A dome of radius 9 (waves of colour, about 1.5 m period) around the
    origin and four pillars between it and the object, at random angles."""
    dome_mat = Material(tuple(float(c) for c in rng.uniform(0.35, 0.8, 3)), "waves", 1.6, (0.6, 0.8, 0.0), 0.45)
    parts = [WorldObject("dome", nyu40_id("wall"), sphere([0, 0, 0], 9.0, 0.6), dome_mat)]
    for k in range(4):
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(5.5, 7.5)
        mat = _material(rng)
        parts.append(
            WorldObject(
                f"pillar{k}",
                nyu40_id("otherstructure"),
                cylinder([r * np.cos(a), r * np.sin(a), -0.6], rng.uniform(0.3, 0.6), 4.0, 0.3),
                mat,
            )
        )
    return parts


def sphere_cameras(
    n: int,
    width: int,
    height: int,
    radius: float = 4.0,
    fov_x_deg: float = 40.0,
    upper_only: bool = False,
    seed: int = 0,
) -> list[Camera]:
    """Cameras spread evenly over a sphere (Fibonacci spiral), all looking at
    the origin with world z up in the image. ``upper_only`` keeps them above
    the ground (elevation 10-70 degrees)."""
    rng = np.random.default_rng(seed + 2000)
    fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    golden = math.pi * (3 - math.sqrt(5))
    cams = []
    for i in range(n):
        if upper_only:
            z = math.sin(math.radians(10 + 60 * (i + 0.5) / n))
        else:
            z = 1 - 2 * (i + 0.5) / n
            z = float(np.clip(z, -0.95, 0.95))
        r = math.sqrt(max(0.0, 1 - z * z))
        th = golden * i + rng.uniform(0, 0.05)
        eye = radius * np.array([r * math.cos(th), r * math.sin(th), z])
        cams.append(Camera(width, height, fx, fx, (width - 1) / 2, (height - 1) / 2, look_at(eye, np.zeros(3))))
    return cams
