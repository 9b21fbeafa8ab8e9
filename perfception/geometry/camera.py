"""Pinhole cameras in one convention, and the rays through their pixels.

Conventions (the whole package uses these; readers convert into them once):

* Camera axes are OpenCV's: x right, y down, z forward (the viewing direction).
* ``c2w`` is camera-to-world, a 4x4 rigid matrix; a camera-space point ``p``
  maps to ``c2w[:3, :3] @ p + c2w[:3, 3]`` in world space. World units are the
  data set's (metres for RGB-D scans).
* Pixel coordinates ``(u, v)``: u to the right, v down, the *centre* of pixel
  ``(0, 0)`` at ``(0, 0)`` (OpenCV). An image of width W spans
  ``[-0.5, W - 0.5]``. Formats that put the origin at the corner of the image
  (nerfstudio, instant-ngp) are shifted by half a pixel in their reader.
* Distortion is OpenCV's ``(k1, k2, p1, p2, k3)`` model.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class Distortion:
    """OpenCV radial-tangential distortion coefficients (k1, k2, p1, p2, k3)."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def as_array(self) -> np.ndarray:
        """The coefficients in OpenCV's order, float64 (5,)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)

    @property
    def is_zero(self) -> bool:
        return not np.any(self.as_array())

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Distort normalised image coordinates (N, 2) -> (N, 2) (OpenCV's
        ``projectPoints`` of the points ``(x, y, 1)`` with an identity camera)."""
        pts = np.concatenate([np.asarray(xy, np.float64), np.ones((len(xy), 1))], axis=1).reshape(-1, 1, 3)
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.eye(3), self.as_array())
        return out.reshape(-1, 2)

    def undistort(self, xy_d: np.ndarray, iterations: int = 40) -> np.ndarray:
        """Invert :meth:`apply` (N, 2) -> (N, 2): OpenCV's ``undistortPoints``
        with an identity camera, iterated to convergence (its default stops
        after 5 fixed-point steps, visibly short of it in the corners of a
        real lens; 40 reach float64 precision)."""
        src = np.ascontiguousarray(np.asarray(xy_d, np.float64).reshape(-1, 1, 2))
        criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, iterations, 1e-15)
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x spells the iterated form apart
            out = cv2.undistortPointsIter(src, np.eye(3), self.as_array(), np.eye(3), np.eye(3), criteria)
        else:
            out = cv2.undistortPoints(src, np.eye(3), self.as_array(), criteria=criteria)
        return out.reshape(-1, 2)


@dataclass(frozen=True)
class Rays:
    """Rays in world space: ``origins`` (N, 3) and unit ``directions`` (N, 3), float32."""

    origins: np.ndarray
    directions: np.ndarray

    def __len__(self) -> int:
        return len(self.origins)


def _as_pose(c2w: np.ndarray) -> np.ndarray:
    m = np.array(c2w, dtype=np.float64)
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise ValueError(f"a camera pose must be 4x4 (or 3x4), got shape {m.shape}")
    m.setflags(write=False)
    return m


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics in pixels, pose camera-to-world (OpenCV axes).

    Attributes:
        width, height: image size in pixels.
        fx, fy, cx, cy: focal lengths and principal point in pixels, with the
            centre of pixel (0, 0) at (0, 0).
        c2w: (4, 4) float64 camera-to-world, OpenCV camera axes.
        distortion: OpenCV distortion, or None for an ideal pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    c2w: np.ndarray = field(default_factory=lambda: np.eye(4))
    distortion: Distortion | None = None

    def __post_init__(self):
        object.__setattr__(self, "c2w", _as_pose(self.c2w))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.distortion is not None and self.distortion.is_zero:
            object.__setattr__(self, "distortion", None)

    # -- intrinsics -----------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    def size_within(self, max_side: int) -> tuple[int, int]:
        """(width, height) in pixels shrunk, aspect kept, so the longest side
        is at most ``max_side`` (never enlarged; at least 1 pixel each)."""
        s = min(1.0, max_side / max(self.width, self.height))
        return max(1, round(self.width * s)), max(1, round(self.height * s))

    def scaled(self, width: int, height: int) -> Camera:
        """The same camera for the image resized to ``width`` x ``height``.

        A resize maps the continuous pixel coordinate u to (u + 0.5) * s - 0.5
        (pixel centres stay centres), so the principal point moves by that map
        and the focal lengths scale by s; distortion, which acts on normalised
        coordinates, is unchanged.
        """
        sx = width / self.width
        sy = height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    # -- pose -------------------------------------------------------------------
    @property
    def w2c(self) -> np.ndarray:
        """World-to-camera 4x4 (the inverse of ``c2w``, computed for a rigid pose)."""
        r = self.c2w[:3, :3]
        t = self.c2w[:3, 3]
        m = np.eye(4)
        m[:3, :3] = r.T
        m[:3, 3] = -r.T @ t
        return m

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates (3,)."""
        return self.c2w[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction (the camera's +z axis) in world coordinates."""
        z = self.c2w[:3, 2]
        return z / np.linalg.norm(z)

    def with_pose(self, c2w: np.ndarray) -> Camera:
        return replace(self, c2w=c2w)

    # -- pixels <-> rays --------------------------------------------------------
    def pixel_grid(self) -> np.ndarray:
        """All pixel centres as (H*W, 2) float64 ``(u, v)``, row-major (v slowest)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)

    def normalized_coordinates(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (x/z, y/z) (N, 2) of pixels (N, 2)."""
        pix = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        xy = np.stack([(pix[:, 0] - self.cx) / self.fx, (pix[:, 1] - self.cy) / self.fy], axis=1)
        return xy if self.distortion is None else self.distortion.undistort(xy)

    def rays(self, pixels: np.ndarray | None = None) -> Rays:
        """World-space rays through pixel centres.

        Args:
            pixels: (N, 2) ``(u, v)`` pixel coordinates (integers are pixel
                centres); None for every pixel in row-major order.
        Returns:
            :class:`Rays` with origins at the camera centre and unit directions,
            distortion accounted for.
        """
        pix = self.pixel_grid() if pixels is None else np.asarray(pixels, dtype=np.float64)
        xy = self.normalized_coordinates(pix)
        d_cam = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        d = d_cam @ self.c2w[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(self.c2w[:3, 3], d.shape)
        return Rays(origins=o.astype(np.float32), directions=d.astype(np.float32))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) to pixels.

        Returns:
            ``(uv, z)``: (N, 2) pixel coordinates (distortion applied) and (N,)
            depth along the camera's z axis; points behind the camera have z <= 0.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pc = p @ self.w2c[:3, :3].T + self.w2c[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[:, :2] / z[:, None]
        if self.distortion is not None:
            xy = self.distortion.apply(xy)
        uv = np.stack([xy[:, 0] * self.fx + self.cx, xy[:, 1] * self.fy + self.cy], axis=1)
        return uv, z

    def unproject(self, depth: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """World points of a z-depth map.

        Args:
            depth: (H, W) float depth along the camera z axis, in world units
                (metres), 0 or non-finite where invalid.
            stride: take every ``stride``-th pixel in both directions.
        Returns:
            ``(points, pixel_index)``: (N, 3) float64 world points of the valid
            pixels and their (N,) flat indices ``v * W + u`` into the image.
        """
        if depth.shape != (self.height, self.width):
            raise ValueError(f"depth is {depth.shape[::-1]} but the camera is {self.width}x{self.height}")
        v, u = np.mgrid[0 : self.height : stride, 0 : self.width : stride]
        z = depth[v, u]
        ok = np.isfinite(z) & (z > 0)
        u, v, z = u[ok], v[ok], z[ok].astype(np.float64)
        xy = self.normalized_coordinates(np.stack([u, v], axis=1))
        pc = np.concatenate([xy * z[:, None], z[:, None]], axis=1)
        pw = pc @ self.c2w[:3, :3].T + self.c2w[:3, 3]
        return pw, (v * self.width + u).astype(np.int64)

    def describe(self) -> dict:
        """JSON-friendly intrinsics and pose."""
        out = {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "c2w": self.c2w.tolist(),
        }
        if self.distortion is not None:
            out["distortion"] = self.distortion.as_array().tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        """Inverse of :meth:`describe`."""
        dist = Distortion(*d["distortion"]) if d.get("distortion") is not None else None
        return cls(d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], np.array(d["c2w"]), dist)
