"""A synthetic world: labelled, textured meshes and a light.

Colour is a deterministic function of the surface point (procedural
pattern times albedo, Lambertian shading from a point light, no view
dependence), so every view of the world is consistent and a radiance field
can fit it exactly in principle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ...io import to_uint8
from .shapes import Mesh, concat

PATTERNS = ("plain", "checker", "stripes", "waves")


@dataclass(frozen=True)
class Material:
    """Procedural surface colour.

    Attributes:
        albedo: RGB base colour in [0, 1].
        pattern: one of :data:`PATTERNS`.
        period: pattern period in metres.
        direction: unit vector the stripes/waves run along.
        contrast: pattern amplitude relative to the albedo (0 = plain).
    """

    albedo: tuple
    pattern: str = "plain"
    period: float = 0.25
    direction: tuple = (1.0, 0.0, 0.0)
    contrast: float = 0.3


@dataclass(frozen=True)
class WorldObject:
    """One labelled object: its mesh, NYU40 class id and material."""

    name: str
    nyu40: int
    mesh: Mesh
    material: Material


@dataclass(frozen=True, eq=False)
class World:
    """Objects in world coordinates (metres, z up) and a point light."""

    objects: Sequence[WorldObject]
    light: tuple = (0.0, 0.0, 3.0)
    ambient: float = 0.55

    @cached_property
    def mesh(self) -> Mesh:
        return concat([o.mesh for o in self.objects])

    @cached_property
    def triangle_object(self) -> np.ndarray:
        """(T,) index of the object each triangle of :attr:`mesh` belongs to."""
        return np.concatenate([np.full(o.mesh.num_triangles, i, dtype=np.int64) for i, o in enumerate(self.objects)])

    @cached_property
    def vertex_object(self) -> np.ndarray:
        return np.concatenate([np.full(len(o.mesh.vertices), i, dtype=np.int64) for i, o in enumerate(self.objects)])

    @cached_property
    def object_labels(self) -> np.ndarray:
        return np.array([o.nyu40 for o in self.objects], dtype=np.int64)

    def surface_color(self, points: np.ndarray, normals: np.ndarray, obj: np.ndarray) -> np.ndarray:
        """Shaded colour in [0, 1] (N, 3) of surface points of objects ``obj`` (N,).

        ``normals`` must face the viewer (or any consistent side).
        """
        mats = [o.material for o in self.objects]
        albedo = np.array([m.albedo for m in mats], dtype=np.float64)[obj]
        kind = np.array([PATTERNS.index(m.pattern) for m in mats])[obj]
        period = np.array([m.period for m in mats])[obj]
        direction = np.array([m.direction for m in mats], dtype=np.float64)[obj]
        contrast = np.array([m.contrast for m in mats])[obj]
        p = points + np.array([0.137, 0.271, 0.193]) * period[:, None]  # keep faces off pattern edges
        cell = np.floor(p / period[:, None]).astype(np.int64).sum(1) % 2
        checker = 2.0 * cell - 1.0
        along = (p * direction).sum(1) / period
        stripes = np.sin(2 * np.pi * along)
        cross = (p * np.roll(direction, 1, axis=1)).sum(1) / (period * 0.73)
        waves = 0.5 * (np.sin(2 * np.pi * along) + np.sin(2 * np.pi * cross + 1.3))
        pattern = np.select([kind == 1, kind == 2, kind == 3], [checker, stripes, waves], 0.0)
        color = albedo * (1.0 + contrast[:, None] * pattern[:, None])
        to_light = np.asarray(self.light, dtype=np.float64) - points
        to_light /= np.linalg.norm(to_light, axis=1, keepdims=True) + 1e-12
        lambert = np.clip((normals * to_light).sum(1), 0.0, 1.0)
        shade = self.ambient + (1.0 - self.ambient) * lambert
        return np.clip(color * shade[:, None], 0.0, 1.0)

    def vertex_colors(self) -> np.ndarray:
        """Unshaded albedo-with-pattern colour of every mesh vertex, uint8 (V, 3)."""
        verts = self.mesh.vertices
        up = np.tile([0.0, 0.0, 1.0], (len(verts), 1))
        unshaded = World(self.objects, self.light, ambient=1.0)
        c = unshaded.surface_color(verts, up, self.vertex_object)
        return to_uint8(c)
