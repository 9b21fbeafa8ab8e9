"""Triangle-mesh primitives with a bounded vertex spacing.

The labelled meshes the generator writes stand in for ScanNet's scanned
meshes, whose vertices lie about 1-2 cm apart; label transfer looks for the
nearest *vertex*, so every primitive here is gridded to at most ``spacing``
metres between neighbouring vertices. Triangles wind counter-clockwise seen
from outside (normals point out).

Spheres are Open3D's (``TriangleMesh.create_sphere`` at a resolution that
meets the spacing). Boxes and cylinders are gridded patches here: Open3D's
box has 8 vertices and its cylinder's caps are fans from the centre, and
midpoint subdivision refines every face alike, so bringing a 5 m wall's long
faces to 4 cm would give its thin faces as many triangles (about 20x the
patches' count for a room).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Mesh:
    """Vertices (V, 3) float64 and triangles (T, 3) int64."""

    vertices: np.ndarray
    triangles: np.ndarray

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> Mesh:
        return Mesh(self.vertices @ np.asarray(rotation).T + np.asarray(translation), self.triangles)

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)


def concat(meshes: Sequence[Mesh]) -> Mesh:
    verts, tris, off = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        tris.append(m.triangles + off)
        off += len(m.vertices)
    return Mesh(np.concatenate(verts), np.concatenate(tris))


def param_grid(fn: Callable[[np.ndarray, np.ndarray], np.ndarray], nu: int, nv: int) -> Mesh:
    """A mesh over a parametric patch ``fn(s, t)``, s and t in [0, 1].

    ``fn`` takes two (K,) arrays and returns (K, 3) points; the normal is
    along d/ds x d/dt.
    """
    nu, nv = max(1, int(nu)), max(1, int(nv))
    s, t = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    verts = fn(s.ravel(), t.ravel())
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b = a + (nv + 1)
    c = b + 1
    d = a + 1
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return Mesh(verts.astype(np.float64), tris.astype(np.int64))


def quad(origin, u, v, spacing: float) -> Mesh:
    """The rectangle ``origin + s u + t v``; normal along u x v."""
    o, u, v = (np.asarray(x, dtype=np.float64) for x in (origin, u, v))
    nu = math.ceil(np.linalg.norm(u) / spacing)
    nv = math.ceil(np.linalg.norm(v) / spacing)
    return param_grid(lambda s, t: o + s[:, None] * u + t[:, None] * v, nu, nv)


def box(center, size, spacing: float) -> Mesh:
    """An axis-aligned box of full extents ``size`` centred at ``center``."""
    c = np.asarray(center, dtype=np.float64)
    hx, hy, hz = (np.asarray(size, dtype=np.float64) / 2).tolist()
    X, Y, Z = np.array([2 * hx, 0, 0]), np.array([0, 2 * hy, 0]), np.array([0, 0, 2 * hz])
    lo = c - [hx, hy, hz]
    faces = [
        quad(lo + [2 * hx, 0, 0], Y, Z, spacing),  # +x
        quad(lo, Z, Y, spacing),  # -x
        quad(lo + [0, 2 * hy, 0], Z, X, spacing),  # +y
        quad(lo, X, Z, spacing),  # -y
        quad(lo + [0, 0, 2 * hz], X, Y, spacing),  # +z
        quad(lo, Y, X, spacing),  # -z
    ]
    return concat(faces)


def cylinder(base_center, radius: float, height: float, spacing: float, caps: bool = True) -> Mesh:
    """A z-aligned cylinder standing on ``base_center``."""
    b = np.asarray(base_center, dtype=np.float64)
    n_theta = max(12, math.ceil(2 * math.pi * radius / spacing))
    nz = math.ceil(height / spacing)
    nr = math.ceil(radius / spacing)

    def side(s, t):
        th = 2 * math.pi * s
        return b + np.stack([radius * np.cos(th), radius * np.sin(th), height * t], 1)

    parts = [param_grid(side, n_theta, nz)]
    if caps:

        def top(s, t):
            th = 2 * math.pi * t
            return b + np.stack([radius * s * np.cos(th), radius * s * np.sin(th), np.full_like(s, height)], 1)

        def bottom(s, t):
            th = 2 * math.pi * s
            return b + np.stack([radius * t * np.cos(th), radius * t * np.sin(th), np.zeros_like(s)], 1)

        parts += [param_grid(top, nr, n_theta), param_grid(bottom, n_theta, nr)]
    return concat(parts)


def sphere(center, radius: float, spacing: float) -> Mesh:
    """Open3D's sphere (watertight, outward normals) at the lowest resolution
    whose longest edge is at most ``spacing``."""
    import open3d as o3d

    c = np.asarray(center, dtype=np.float64)
    res = max(6, math.ceil(math.pi * radius / spacing))
    while True:
        m = o3d.geometry.TriangleMesh.create_sphere(radius=float(radius), resolution=res)
        v, t = np.asarray(m.vertices), np.asarray(m.triangles, dtype=np.int64)
        edges = np.linalg.norm(v[t] - v[np.roll(t, 1, axis=1)], axis=2)
        if edges.max() <= spacing or res > 4096:
            return Mesh(v + c, t)
        res = math.ceil(res * edges.max() / spacing)


def rotation_z(angle: float) -> np.ndarray:
    ca, sa = math.cos(angle), math.sin(angle)
    return np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
