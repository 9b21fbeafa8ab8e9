"""A scene at a glance: what ``apps/scene_info.py`` prints."""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from .scene import Scene


@dataclass(frozen=True)
class DepthStats:
    """Depth over the sampled frames: share of valid pixels, median and range (metres)."""

    frames_sampled: int
    valid_fraction: float
    median_m: float
    min_m: float
    max_m: float


@dataclass(frozen=True)
class SceneSummary:
    format: str
    path: str
    num_frames: int
    width: int
    height: int
    intrinsics: dict
    has_depth: bool
    depth: DepthStats | None
    skipped: dict
    skipped_reasons: dict
    pose_convention: str
    depth_units: str | None
    metadata: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = asdict(self)
        return d


def summarize(scene: Scene, depth_samples: int = 8) -> SceneSummary:
    """Summarise a scene, reading depth of up to ``depth_samples`` evenly spaced frames."""
    cam = scene.cameras[0]
    intr = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
    if cam.distortion is not None:
        intr["distortion"] = cam.distortion.as_array().tolist()
    depth = None
    if scene.has_depth and depth_samples > 0:
        idx = np.unique(np.linspace(0, len(scene) - 1, min(depth_samples, len(scene))).round().astype(int))
        vals, valid, total = [], 0, 0
        for i in idx:
            d = scene[int(i)].depth
            if d is None:
                continue
            ok = d > 0
            valid += int(ok.sum())
            total += d.size
            vals.append(d[ok])
        if vals:
            v = np.concatenate(vals)
            depth = DepthStats(len(vals), valid / max(total, 1), float(np.median(v)), float(v.min()), float(v.max()))
    kinds = Counter(s.kind for s in scene.skipped)
    reasons = Counter(s.reason for s in scene.skipped)
    meta = {k: v for k, v in scene.metadata.items() if k not in ("pose_convention", "depth_units", "splits")}
    return SceneSummary(
        format=scene.format,
        path=str(scene.root),
        num_frames=len(scene),
        width=cam.width,
        height=cam.height,
        intrinsics=intr,
        has_depth=scene.has_depth,
        depth=depth,
        skipped=dict(kinds),
        skipped_reasons=dict(reasons),
        pose_convention=scene.metadata.get("pose_convention", ""),
        depth_units=scene.metadata.get("depth_units"),
        metadata=meta,
    )


def format_summary(s: SceneSummary) -> str:
    """Human-readable lines."""
    lines = [
        f"path:        {s.path}",
        f"format:      {s.format}",
        f"frames:      {s.num_frames} usable, {sum(s.skipped.values())} skipped",
        f"resolution:  {s.width}x{s.height}",
        "intrinsics:  fx {fx:.3f}  fy {fy:.3f}  cx {cx:.3f}  cy {cy:.3f} (pixels, centre of pixel (0,0) at 0)".format(
            **s.intrinsics
        ),
    ]
    if "distortion" in s.intrinsics:
        lines.append(f"distortion:  k1 k2 p1 p2 k3 = {s.intrinsics['distortion']}")
    lines.append(f"poses:       {s.pose_convention}")
    if s.depth is not None:
        d = s.depth
        lines.append(f"depth:       {s.depth_units}")
        lines.append(
            f"             {d.valid_fraction * 100:.1f}% valid, median {d.median_m:.3f} m, range "
            f"{d.min_m:.3f}-{d.max_m:.3f} m (over {d.frames_sampled} frames)"
        )
    else:
        lines.append("depth:       none")
    for reason, n in s.skipped_reasons.items():
        lines.append(f"skipped:     {n} x {reason}")
    return "\n".join(lines)
