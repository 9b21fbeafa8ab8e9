"""Exact views of a synthetic :class:`~.world.World` by Open3D ray casting."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from ..camera import Camera
from .world import World


@dataclass(frozen=True)
class View:
    """One rendered view.

    Attributes:
        color: (H, W, 3) uint8 RGB (supersampled; background where nothing is hit).
        depth: (H, W) float32 z-depth in metres along the camera axis, 0 where nothing is hit.
        labels: (H, W) int32 NYU40 id of the surface seen, 0 where nothing is hit.
        instance: (H, W) int32 object index, -1 where nothing is hit.
        coverage: (H, W) float32 share of sub-pixel rays that hit an object
            other than the excluded ones (the alpha of object renders).
    """

    color: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    instance: np.ndarray
    coverage: np.ndarray


class Raycaster:
    """Casts camera rays into a world with Open3D's ``RaycastingScene`` (Embree)."""

    def __init__(self, world: World):
        self.world = world
        mesh = world.mesh
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.triangles.astype(np.uint32)),
        )

    def cast(self, origins: np.ndarray, directions: np.ndarray):
        """First hits of rays: ``(t, object, point, normal)``; t = inf and object = -1 on a miss."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        normal = ans["primitive_normals"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        obj = np.full(len(t), -1, dtype=np.int64)
        obj[hit] = self.world.triangle_object[prim[hit]]
        point = origins + directions * np.where(hit, t, 0.0)[:, None]
        # Shade the side that faces the viewer.
        flip = (normal * directions).sum(1) > 0
        normal[flip] *= -1
        return t, obj, point, normal

    def render(
        self,
        camera: Camera,
        supersample: int = 2,
        background=(0, 0, 0),
        exclude_from_coverage: tuple = (),
    ) -> View:
        """Render colour (averaged over ``supersample``^2 sub-pixel rays), exact
        depth, labels and instances (from the pixel-centre ray)."""
        h, w = camera.height, camera.width
        centre = camera.rays()
        t, obj, _, _ = self.cast(centre.origins.astype(np.float64), centre.directions.astype(np.float64))
        hit = obj >= 0
        zdir = centre.directions.astype(np.float64) @ camera.forward
        depth = np.where(hit, t * zdir, 0.0).astype(np.float32).reshape(h, w)
        labels = np.where(hit, self.world.object_labels[np.maximum(obj, 0)], 0).astype(np.int32).reshape(h, w)
        instance = obj.astype(np.int32).reshape(h, w)

        s = max(1, int(supersample))
        offsets = (np.arange(s) + 0.5) / s - 0.5
        pix = camera.pixel_grid()
        color = np.zeros((h * w, 3))
        cover = np.zeros(h * w)
        bg = np.asarray(background, dtype=np.float64) / 255.0
        excluded = np.asarray(exclude_from_coverage, dtype=np.int64)
        for dy in offsets:
            for dx in offsets:
                rays = camera.rays(pix + [dx, dy])
                o, d = rays.origins.astype(np.float64), rays.directions.astype(np.float64)
                _, ob, p, n = self.cast(o, d)
                sub_hit = ob >= 0
                c = np.tile(bg, (len(ob), 1))
                if sub_hit.any():
                    c[sub_hit] = self.world.surface_color(p[sub_hit], n[sub_hit], ob[sub_hit])
                color += c
                cover += sub_hit & ~np.isin(ob, excluded)
        color /= s * s
        cover /= s * s
        return View(
            color=np.round(color * 255).astype(np.uint8).reshape(h, w, 3),
            depth=depth,
            labels=labels,
            instance=instance,
            coverage=cover.astype(np.float32).reshape(h, w),
        )

    def closest_object(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (N,) from points to the nearest surface, and that surface's object index."""
        ans = self._scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
        q = ans["points"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        return np.linalg.norm(q - points, axis=1), self.world.triangle_object[prim]

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) in metres from points to the nearest surface."""
        return self.closest_object(points)[0]
