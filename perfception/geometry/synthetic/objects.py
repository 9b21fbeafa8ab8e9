"""Seeded object-centric scenes: one object, optionally on a ground plane,
seen by cameras on a sphere that look at it (the CO3D / NeRF-synthetic setup).

World frame: z up, the object roughly inside the ball of radius 1 around
the origin, the ground (if any) at the object's lowest point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ...options import JsonConfig, positive
from ..camera import Camera
from ..classes import nyu40_id
from ..conventions import look_at
from .room import random_material
from .shapes import box, concat, cylinder, sphere
from .world import Material, World, WorldObject


@dataclass(frozen=True)
class ObjectConfig(JsonConfig):
    """Attributes:
    seed: everything random derives from it.
    ground: put a textured ground plane under the object.
    environment: surround everything with a textured room-sized dome and a
        few pillars (every ray hits something, so no constant background can
        stand in for what is behind the object; images are opaque).
    environment_seed: the environment's own seed (none: drawn from seed),
        so that objects can share an environment.
    family: the object's shape family (a class for classification): toy
        (random primitives on a base), table, snowman, tower, mug or lamp;
        sizes, proportions and colours vary with the seed.
    parts: toy: how many primitives make up the object.
    spacing: largest vertex spacing of the meshes.
    """

    seed: int = 0
    ground: bool = False
    environment: bool = False
    environment_seed: int | None = None
    family: Literal["toy", "table", "snowman", "tower", "mug", "lamp"] = "toy"
    parts: int = positive(4)
    spacing: float = positive(0.03)


#: the shape families (classes) of :class:`ObjectConfig`
FAMILIES = ("toy", "table", "snowman", "tower", "mug", "lamp")


def make_object_world(config: ObjectConfig = ObjectConfig()) -> World:
    """A toy-like object of boxes, cylinders and spheres (NYU40 'otherprop')."""
    rng = np.random.default_rng(config.seed)
    sp = config.spacing
    if config.family != "toy":
        parts = _family_parts(config.family, rng, sp)
    else:
        parts = _toy_parts(config.parts, rng, sp)
    objects = [WorldObject("object", nyu40_id("otherprop"), concat(parts), random_material(rng))]
    if config.ground:
        ground_mat = Material((0.6, 0.6, 0.55), "checker", 0.4, (1.0, 0.0, 0.0), 0.3)
        objects.append(WorldObject("ground", nyu40_id("floor"), box([0, 0, -0.55], [6.0, 6.0, 0.1], 0.25), ground_mat))
    if config.environment:
        env_rng = rng if config.environment_seed is None else np.random.default_rng(10_000 + config.environment_seed)
        objects += _environment(env_rng)
    return World(objects, light=(2.0, -1.5, 3.0), ambient=0.5)


def _toy_parts(n: int, rng: np.random.Generator, sp: float) -> list:
    parts = [box([0, 0, -0.35], [1.0, 0.8, 0.3], sp)]  # a base, so the object is one connected thing
    for _ in range(n - 1):
        kind = rng.integers(3)
        c = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.25, 0.25), rng.uniform(-0.15, 0.3)])
        if kind == 0:
            parts.append(box(c, rng.uniform(0.2, 0.5, size=3), sp))
        elif kind == 1:
            parts.append(cylinder(c - [0, 0, 0.2], rng.uniform(0.1, 0.22), rng.uniform(0.3, 0.7), sp))
        else:
            parts.append(sphere(c, rng.uniform(0.15, 0.3), sp))
    return parts


def _family_parts(family: str, rng: np.random.Generator, sp: float) -> list:
    """One object of a shape family, standing on z = -0.5, within the unit ball."""
    u = rng.uniform
    if family == "table":
        w, d, top = u(0.8, 1.1), u(0.5, 0.8), u(-0.05, 0.15)
        r = u(0.035, 0.06)
        legs = [
            cylinder([sx * (w / 2 - 0.08), sy * (d / 2 - 0.08), -0.5], r, top + 0.5, sp)
            for sx in (-1, 1)
            for sy in (-1, 1)
        ]
        return [box([0, 0, top + 0.03], [w, d, 0.06], sp), *legs]
    if family == "snowman":
        parts, z = [], -0.5
        for r in (u(0.28, 0.36), u(0.19, 0.25), u(0.12, 0.17)):
            parts.append(sphere([0, 0, z + 0.9 * r], r, sp))
            z += 1.7 * r
        return parts
    if family == "tower":
        parts, z, size = [], -0.5, u(0.5, 0.7)
        for _ in range(int(rng.integers(3, 6))):
            h = u(0.15, 0.25)
            parts.append(box([0, 0, z + h / 2], [size, size * u(0.8, 1.0), h], sp))
            z += h
            size *= u(0.65, 0.8)
        return parts
    if family == "mug":
        r, h = u(0.25, 0.35), u(0.5, 0.75)
        handle = box([r + 0.08, 0, -0.5 + h * 0.55], [0.16, 0.07, h * 0.5], sp)
        return [cylinder([0, 0, -0.5], r, h, sp), handle]
    if family == "lamp":
        base_r, pole_h, shade_r = u(0.22, 0.3), u(0.45, 0.65), u(0.25, 0.35)
        return [
            cylinder([0, 0, -0.5], base_r, 0.06, sp),
            cylinder([0, 0, -0.44], 0.03, pole_h, sp),
            cylinder([0, 0, -0.44 + pole_h], shade_r, u(0.2, 0.3), sp),
        ]
    raise ValueError(f"unknown family {family!r}")


def _environment(rng: np.random.Generator) -> list:
    """A dome of radius 9 (waves of colour, about 1.5 m period) around the
    origin and four pillars between it and the object, at random angles."""
    dome_mat = Material(tuple(float(c) for c in rng.uniform(0.35, 0.8, 3)), "waves", 1.6, (0.6, 0.8, 0.0), 0.45)
    parts = [WorldObject("dome", nyu40_id("wall"), sphere([0, 0, 0], 9.0, 0.6), dome_mat)]
    for k in range(4):
        a = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(5.5, 7.5)
        mat = random_material(rng)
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
