"""Seeded indoor rooms with NYU40-labelled furniture, and an outward-looking
handheld-style camera path inside them.

World frame: metres, z up, the floor at z = 0, the room interior spanning
``[0, Lx] x [0, Ly] x [0, H]``. Walls, floor and ceiling are boxes outside
that interior; one wall has a door, another a window (recessed panels with
their own labels); furniture stands against the walls, leaving the middle
free for the camera.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np

from ...options import JsonConfig, nonnegative, positive
from ..camera import Camera
from ..classes import nyu40_id
from ..conventions import look_at
from .shapes import Mesh, box, concat, cylinder, rotation_z, sphere
from .world import PATTERNS, Material, World, WorldObject

WALL_THICKNESS = 0.1

#: Furniture kinds the generator can place, with their NYU40 class.
FURNITURE = (
    "cabinet",
    "table",
    "chair",
    "sofa",
    "bed",
    "bookshelf",
    "desk",
    "refrigerator",
    "otherfurniture",
    "counter",
)


@dataclass(frozen=True)
class RoomConfig(JsonConfig):
    """What room to generate (every field has a sensible default).

    Attributes:
        seed: everything random derives from it.
        size: (Lx, Ly, H) metres, or None to draw 4.0-5.5 x 3.5-4.5 x 2.6-2.9.
        furniture: number of furniture pieces to try to place.
        ceiling: add a ceiling (NYU40 'ceiling', ignored by ScanNet-20).
        spacing: largest vertex spacing of the meshes (m).
    """

    seed: int = 0
    size: tuple[float, float, float] | None = None
    furniture: int = nonnegative(6)
    ceiling: bool = True
    spacing: float = positive(0.04)


def random_material(rng: np.random.Generator, sat=(0.35, 0.8), val=(0.45, 0.9), patterns=PATTERNS[1:]) -> Material:
    h = rng.uniform()
    rgb = colorsys.hsv_to_rgb(h, rng.uniform(*sat), rng.uniform(*val))
    d = rng.normal(size=3)
    return Material(
        albedo=tuple(float(c) for c in rgb),
        pattern=str(rng.choice(patterns)),
        period=float(rng.uniform(0.15, 0.45)),
        direction=tuple((d / np.linalg.norm(d)).tolist()),
        contrast=float(rng.uniform(0.2, 0.45)),
    )


def _wall_with_openings(length: float, height: float, openings, spacing: float) -> list[Mesh]:
    """Boxes covering a wall in its own frame (x along the wall, y into the
    wall, z up), leaving holes for ``openings`` = [(x0, x1, z0, z1), ...]."""
    # The wall overhangs both ends by its thickness so neighbouring walls close the corners.
    cuts = sorted({-WALL_THICKNESS, length + WALL_THICKNESS, *[v for o in openings for v in o[:2]]})
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (a + b)
        holes = [o for o in openings if o[0] <= mid <= o[1]]
        spans = [(0.0, height)]
        for _, _, z0, z1 in holes:
            spans = [
                s for sp in spans for s in ((sp[0], min(sp[1], z0)), (max(sp[0], z1), sp[1])) if s[1] - s[0] > 1e-6
            ]
        for z0, z1 in spans:
            parts.append(box([mid, WALL_THICKNESS / 2, (z0 + z1) / 2], [b - a, WALL_THICKNESS, z1 - z0], spacing))
    return parts


def _wall_frame(wall: int, L: np.ndarray):
    """Rotation and origin that put wall ``wall`` (0: y=0, 1: x=Lx, 2: y=Ly, 3: x=0) in place."""
    lx, ly = L[0], L[1]
    if wall == 0:
        return rotation_z(math.pi), np.array([lx, 0.0, 0.0]), lx
    if wall == 1:
        return rotation_z(-math.pi / 2), np.array([lx, ly, 0.0]), ly
    if wall == 2:
        return rotation_z(0.0), np.array([0.0, ly, 0.0]), lx
    return rotation_z(math.pi / 2), np.array([0.0, 0.0, 0.0]), ly


def _furniture_parts(kind: str, rng: np.random.Generator, spacing: float):
    """Meshes of one piece in its own frame (footprint centred at the origin,
    standing on z = 0, its back towards -y) and its footprint (width, depth)."""
    if kind == "cabinet":
        w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.4, 0.6), rng.uniform(0.7, 1.1)
        return [box([0, 0, h / 2], [w, d, h], spacing)], (w, d)
    if kind == "bookshelf":
        w, d, h = rng.uniform(0.7, 1.1), rng.uniform(0.3, 0.4), rng.uniform(1.5, 2.0)
        parts = [box([0, -d / 2 + 0.02, h / 2], [w, 0.04, h], spacing)]
        parts += [box([s * (w / 2 - 0.02), 0, h / 2], [0.04, d, h], spacing) for s in (-1, 1)]
        parts += [box([0, 0, z], [w, d, 0.03], spacing) for z in np.linspace(0.015, h - 0.015, 5)]
        return parts, (w, d)
    if kind in ("table", "desk"):
        w, d, h = rng.uniform(0.9, 1.4), rng.uniform(0.6, 0.8), rng.uniform(0.7, 0.78)
        parts = [box([0, 0, h - 0.02], [w, d, 0.04], spacing)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    box([sx * (w / 2 - 0.05), sy * (d / 2 - 0.05), (h - 0.04) / 2], [0.05, 0.05, h - 0.04], spacing)
                )
        return parts, (w, d)
    if kind == "chair":
        w = d = rng.uniform(0.42, 0.5)
        seat = 0.45
        parts = [
            box([0, 0, seat], [w, d, 0.05], spacing),
            box([0, -d / 2 + 0.025, seat + 0.25], [w, 0.05, 0.45], spacing),
        ]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(box([sx * (w / 2 - 0.03), sy * (d / 2 - 0.03), seat / 2], [0.04, 0.04, seat], spacing))
        return parts, (w, d)
    if kind == "sofa":
        w, d = rng.uniform(1.5, 2.0), rng.uniform(0.8, 0.95)
        parts = [
            box([0, 0.05, 0.22], [w - 0.3, d - 0.1, 0.44], spacing),
            box([0, -d / 2 + 0.1, 0.45], [w, 0.2, 0.9], spacing),
            box([-w / 2 + 0.075, 0.05, 0.3], [0.15, d - 0.1, 0.6], spacing),
            box([w / 2 - 0.075, 0.05, 0.3], [0.15, d - 0.1, 0.6], spacing),
        ]
        return parts, (w, d)
    if kind == "bed":
        w, d = rng.uniform(1.2, 1.6), rng.uniform(1.9, 2.1)
        parts = [
            box([0, 0, 0.2], [w, d, 0.4], spacing),
            box([0, 0.05, 0.475], [w - 0.05, d - 0.15, 0.15], spacing),
            box([0, -d / 2 + 0.04, 0.5], [w, 0.08, 1.0], spacing),
        ]
        return parts, (w, d)
    if kind == "refrigerator":
        w, d, h = rng.uniform(0.6, 0.75), rng.uniform(0.6, 0.7), rng.uniform(1.6, 1.85)
        return [box([0, 0, h / 2], [w, d, h], spacing)], (w, d)
    if kind == "counter":
        w, d, h = rng.uniform(1.2, 2.0), 0.6, 0.9
        return [
            box([0, 0, h / 2 - 0.02], [w - 0.04, d - 0.04, h - 0.04], spacing),
            box([0, 0, h - 0.02], [w, d, 0.04], spacing),
        ], (w, d)
    # otherfurniture: a floor lamp / round side table made of cylinders and a sphere
    r = rng.uniform(0.18, 0.28)
    h = rng.uniform(0.9, 1.4)
    parts = [
        cylinder([0, 0, 0], r, 0.04, spacing),
        cylinder([0, 0, 0.04], 0.03, h, spacing),
        sphere([0, 0, h + r * 0.8], r * 0.9, spacing),
    ]
    return parts, (2 * r, 2 * r)


def _overlaps(a, b, margin=0.08) -> bool:
    return not (a[1] + margin <= b[0] or b[1] + margin <= a[0] or a[3] + margin <= b[2] or b[3] + margin <= a[2])


def make_room(config: RoomConfig = RoomConfig()) -> World:
    """Build a seeded room world (see the module docstring for its frame)."""
    rng = np.random.default_rng(config.seed)
    sp = config.spacing
    L = np.array(
        config.size
        if config.size is not None
        else (rng.uniform(4.0, 5.5), rng.uniform(3.5, 4.5), rng.uniform(2.6, 2.9))
    )
    lx, ly, hz = L
    T = WALL_THICKNESS
    objects: list[WorldObject] = []
    wall_mat = random_material(rng, sat=(0.05, 0.25), val=(0.7, 0.9), patterns=("waves", "stripes"))
    floor_mat = Material(
        tuple(colorsys.hsv_to_rgb(rng.uniform(0.05, 0.12), 0.55, 0.55)), "stripes", 0.18, (1.0, 0.0, 0.0), 0.35
    )
    objects.append(
        WorldObject(
            "floor", nyu40_id("floor"), box([lx / 2, ly / 2, -T / 2], [lx + 2 * T, ly + 2 * T, T], sp), floor_mat
        )
    )
    if config.ceiling:
        ceil_mat = Material((0.88, 0.88, 0.85), "waves", 0.6, (0.0, 1.0, 0.0), 0.12)
        objects.append(
            WorldObject(
                "ceiling",
                nyu40_id("ceiling"),
                box([lx / 2, ly / 2, hz + T / 2], [lx + 2 * T, ly + 2 * T, T], sp),
                ceil_mat,
            )
        )

    door_wall, window_wall = rng.choice(4, size=2, replace=False)
    reserved = {w: [] for w in range(4)}  # spans along each wall kept free of furniture
    for wall in range(4):
        R, origin, length = _wall_frame(wall, L)
        openings = []
        if wall == door_wall:
            x0 = rng.uniform(0.3, length - 1.2)
            openings.append((x0, x0 + 0.9, 0.0, 2.05))
            panel = box([x0 + 0.45, T / 2, 1.025], [0.9, 0.04, 2.05], sp)
            objects.append(
                WorldObject(
                    "door", nyu40_id("door"), panel.transformed(R, origin), random_material(rng, val=(0.35, 0.6))
                )
            )
            reserved[wall].append((x0 - 0.2, x0 + 1.1))
        if wall == window_wall:
            x0 = rng.uniform(0.3, length - 1.5)
            openings.append((x0, x0 + 1.2, 0.9, 1.9))
            glass = Material((0.55, 0.7, 0.85), "waves", 0.5, (0.0, 0.0, 1.0), 0.25)
            objects.append(
                WorldObject(
                    "window",
                    nyu40_id("window"),
                    box([x0 + 0.6, T / 2, 1.4], [1.2, 0.04, 1.0], sp).transformed(R, origin),
                    glass,
                )
            )
            curtain = box([x0 - 0.15, -0.04, 1.3], [0.25, 0.06, 2.2], sp)
            objects.append(
                WorldObject(
                    "curtain",
                    nyu40_id("curtain"),
                    curtain.transformed(R, origin),
                    random_material(rng, patterns=("stripes",)),
                )
            )
            reserved[wall].append((x0 - 0.35, x0 + 1.3))
        parts = _wall_with_openings(length, hz, openings, sp)
        objects.append(WorldObject(f"wall_{wall}", nyu40_id("wall"), concat(parts).transformed(R, origin), wall_mat))
        if wall not in (door_wall, window_wall) and rng.uniform() < 0.7:
            px = rng.uniform(0.6, length - 0.6)
            pic = box([px, -0.01, 1.6], [rng.uniform(0.4, 0.8), 0.02, rng.uniform(0.3, 0.6)], sp)
            objects.append(
                WorldObject(
                    "picture",
                    nyu40_id("picture"),
                    pic.transformed(R, origin),
                    random_material(rng, patterns=("checker", "waves")),
                )
            )

    # Furniture against the walls, leaving a free disc for the cameras.
    placed: list[tuple] = []
    clear = min(lx, ly) * 0.3
    kinds = list(rng.choice(FURNITURE, size=config.furniture, replace=config.furniture > len(FURNITURE)))
    for i, kind in enumerate(kinds):
        for _ in range(40):
            parts, (w, d) = _furniture_parts(kind, rng, sp)
            wall = int(rng.integers(4))
            R, origin, length = _wall_frame(wall, L)
            if length < w + 0.2:
                continue
            s = rng.uniform(w / 2 + 0.05, length - w / 2 - 0.05)
            if any(a - w / 2 < s < b + w / 2 for a, b in reserved[wall]):
                continue
            # Local frame: along the wall x, into the room -y; the piece's back (-y) to the wall.
            local = np.array([s, -(d / 2 + 0.02), 0.0])
            centre = R @ local + origin
            rot = R @ rotation_z(math.pi)
            corners = np.array([[sx * w / 2, sy * d / 2, 0] for sx in (-1, 1) for sy in (-1, 1)]) @ rot.T + centre
            fp = (corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max())
            if any(_overlaps(fp, q) for q in placed):
                continue
            near = np.clip([lx / 2, ly / 2], [fp[0], fp[2]], [fp[1], fp[3]])
            if np.hypot(near[0] - lx / 2, near[1] - ly / 2) < clear:
                continue
            placed.append(fp)
            mesh = concat(parts).transformed(rot, centre)
            objects.append(WorldObject(f"{kind}_{i}", nyu40_id(kind), mesh, random_material(rng)))
            break
    light = (lx / 2 + rng.uniform(-0.5, 0.5), ly / 2 + rng.uniform(-0.5, 0.5), hz - 0.3)
    return World(objects, light=light)


def room_size(world: World) -> np.ndarray:
    """(Lx, Ly, H) of a room made by :func:`make_room` (from its floor and walls)."""
    floor = next(o for o in world.objects if o.name == "floor").mesh.vertices
    walls = np.concatenate([o.mesh.vertices for o in world.objects if o.name.startswith("wall")])
    return np.array([floor[:, 0].max() - WALL_THICKNESS, floor[:, 1].max() - WALL_THICKNESS, walls[:, 2].max()])


def room_trajectory(
    world: World, frames: int, width: int, height: int, seed: int = 0, fov_x_deg: float = 70.0
) -> list[Camera]:
    """An outward-looking camera path in the middle of a room.

    The camera circles the room centre (radius 0.35 m) at 1.2-1.5 m height,
    turning once around while looking outward with a gentle up-down nod, as
    a handheld scan would. Returns OpenCV camera-to-world cameras.
    """
    rng = np.random.default_rng(seed + 1000)
    lx, ly, hz = room_size(world)
    fx = 0.5 * width / math.tan(math.radians(fov_x_deg) / 2)
    cams = []
    phase = rng.uniform(0, 2 * math.pi)
    for i in range(frames):
        a = 2 * math.pi * i / frames
        eye = np.array(
            [lx / 2 + 0.35 * math.cos(a + phase), ly / 2 + 0.35 * math.sin(a + phase), 1.35 + 0.15 * math.sin(2 * a)]
        )
        yaw = a + phase + rng.normal(0, 0.03)
        pitch = math.radians(-12 + 10 * math.sin(3 * a))
        direction = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
        c2w = look_at(eye, eye + direction, up=np.array([0.0, 0.0, 1.0]))
        cams.append(Camera(width, height, fx, fx, (width - 1) / 2, (height - 1) / 2, c2w))
    return cams
