"""RGB-D scan -> clean initial voxel grid (PeRFception's ScanNet initialisation).

An outward-looking handheld scan leaves most of space seen by few cameras,
and a Plenoxel started from a dense grid fills it with floaters. PeRFception
therefore starts from the voxels the depth maps touch, after removing depth
outliers by connected components. The stages, in order:

1. select at most ``max_frames`` frames uniformly (frames with non-finite
   poses were already skipped by the reader and are counted here);
2. drop blurry frames (variance of the Laplacian below ``blur_threshold``),
   and call the scene defective if fewer than ``min_frames`` remain;
3. resize to ``image_size`` (intrinsics scaled);
4. unproject depth with Open3D, ``points_per_frame`` points per frame;
5. voxel-downsample at ``voxel_size`` (Open3D);
6. keep the largest 26-connected component of those voxels (and any other
   component of at least ``keep_components_min`` voxels);
7. normalise: a similarity transform mapping the kept points into [-1, 1]^3;
8. occupancy: the grid voxels that raw points of kept voxels fall in, dilated.

:func:`run_init` is a pure function of the scene and the config; the
outputs are written into one folder at once (see :func:`write_outputs`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ...errors import DefectiveSceneError, InputError
from ...io import write_json_atomic
from ...options import ConfigError, JsonConfig, fraction, nonnegative, option, positive
from ...progress import Progress
from ...resources import require_memory
from ...run.folder import atomic_folder
from ..normalization import Normalization
from ..occupancy import OccupancyGrid
from ..readers.common import EmptyDepthError
from ..scene import SKIP_BAD_POSE, Scene, evenly_spaced
from .blur import laplacian_variance
from .pointcloud import PointCloud, unproject_frame, write_point_cloud
from .tsdf import SurfaceAgreement, TsdfConfig, TsdfIntegrator, compare_points
from .voxels import connected_components, voxel_downsample


@dataclass(frozen=True)
class InitConfig(JsonConfig):
    """Every option of the stage (defaults follow PeRFception's ScanNet recipe).

    Attributes:
        max_frames: at most this many frames, uniformly sampled.
        blur_threshold: variance-of-Laplacian below which a frame is blurry.
        min_frames: fewer sharp frames than this make the scene defective.
        image_size: (width, height) frames are resized to, or None to keep theirs.
        max_depth, min_depth: depth outside (min, max] metres is ignored.
        points_per_frame: unprojection budget per frame.
        voxel_size: outlier-filter voxel edge in metres.
        keep_components_min: also keep components with at least this many
            voxels (0: the largest component only).
        grid_resolution: R of the R^3 occupancy grid.
        dilate: 26-neighbour dilations of the occupancy.
        margin: extra room around the kept points in the unit cube (fraction).
        seed: seeds the per-frame point sampling.
        tsdf_check: also integrate a VoxelBlockGrid TSDF and compare.
        tsdf: the TSDF's settings.
        agreement_threshold_m: distance for the TSDF precision/recall.
        warn_below: precision or recall under this prints a warning.
        io_workers: threads that read frames ahead (results do not depend on it).
    """

    max_frames: int = positive(1500)
    blur_threshold: float = nonnegative(10.0)
    min_frames: int = nonnegative(10)
    image_size: tuple[int, int] | None = (640, 480)
    max_depth: float = positive(6.0)
    min_depth: float = nonnegative(0.0)
    points_per_frame: int = positive(5000)
    voxel_size: float = positive(0.05)
    keep_components_min: int = nonnegative(0)
    grid_resolution: int = option(256, at_least=2)
    dilate: int = nonnegative(1)
    margin: float = nonnegative(0.05)
    seed: int = nonnegative(0)
    tsdf_check: bool = False
    tsdf: TsdfConfig = field(default_factory=TsdfConfig)
    agreement_threshold_m: float = positive(0.05)
    warn_below: float = fraction(0.8)
    io_workers: int = positive(2)

    def __post_init__(self):
        super().__post_init__()
        if self.min_depth >= self.max_depth:
            raise ConfigError("min_depth", self.min_depth, f"must be below max_depth={self.max_depth}", "lower it")


@dataclass
class InitResult:
    """What the stage produced: the clouds, the grid and the summary counts."""

    kept: PointCloud
    removed: PointCloud
    grid: OccupancyGrid | None
    summary: dict
    warnings: list = field(default_factory=list)


def run_init(scene: Scene, config: InitConfig = InitConfig(), *, show_progress: bool = True) -> InitResult:
    """Run the stage on a scene (see the module docstring).

    Raises:
        InputError: no depth in the scene, or no frame with valid depth.
        DefectiveSceneError: too few sharp frames; ``err.summary`` holds the counts.
    """
    t0 = time.perf_counter()
    if not scene.has_depth:
        raise InputError(scene.root, "the scene has no depth maps", "init from depth needs an RGB-D capture")
    check_init_memory(scene, config)
    chosen = np.asarray(evenly_spaced(len(scene), config.max_frames), dtype=np.int64)
    summary = _frame_counts(scene, chosen)
    tsdf = TsdfIntegrator(replace(config.tsdf, max_depth=config.max_depth)) if config.tsdf_check else None
    raw = _unproject_frames(scene, chosen, config, tsdf, summary, show_progress)
    outliers = remove_outliers(raw, config)
    kept_raw = raw.positions[outliers.raw_kept]
    norm, grid = occupancy_from_points(kept_raw, config)
    summary.update(_outlier_counts(raw, outliers), occupied_voxels=len(grid), grid_resolution=config.grid_resolution)
    summary.update(
        grid_voxel_m=grid.voxel_size_m, normalization={"center": norm.center.tolist(), "radius": norm.radius}
    )
    warnings = []
    if tsdf is not None:
        summary["tsdf_check"], warning = _tsdf_check(tsdf, kept_raw, config)
        warnings += [warning] if warning else []
    summary["seconds"] = time.perf_counter() - t0
    return InitResult(outliers.kept, outliers.removed, grid, summary, warnings)


#: bytes per pixel of a frame being unprojected (colour, depth, their float copies, the points)
FRAME_BYTES_PER_PIXEL = 48


def check_init_memory(scene: Scene, config: InitConfig) -> None:
    """Refuse a stage whose dense occupancy grid (bytes per cell, twice over
    for the dilation) or frames in flight (``io_workers`` read ahead, two at
    work) cannot fit in memory, before anything is read."""
    r = config.grid_resolution
    w, h = config.image_size or scene.records[0].camera.size
    frames = config.io_workers + 2
    require_memory(
        2 * r**3 + frames * w * h * FRAME_BYTES_PER_PIXEL,
        f"a {r}^3 occupancy grid and {frames} frames of {w}x{h} pixels",
        scene.root,
        "give a smaller ${grid_resolution} or ${image_size}",
    )


def _frame_counts(scene: Scene, chosen: np.ndarray) -> dict:
    """Step 1's counts, and the zeroed counters of step 2."""
    return {
        "scene": str(scene.root),
        "format": scene.format,
        "frames_total": len(scene) + len(scene.skipped),
        "frames_selected": int(len(chosen)),
        "frames_bad_pose": scene.skipped_count(SKIP_BAD_POSE),
        "frames_skipped_by_reader": len(scene.skipped),
        "frames_blurry": 0,
        "frames_no_depth": 0,
        "frames_used": 0,
    }


def _unproject_frames(
    scene: Scene, chosen: np.ndarray, config: InitConfig, tsdf, summary: dict, show_progress: bool
) -> PointCloud:
    """Steps 2-4 on every chosen frame: the raw world points (metres), the
    counts in ``summary``; too few usable frames raise (see :func:`_require_frames`)."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(config.seed)
    clouds, blur_scores, first_empty = [], [], None
    bar = Progress(len(chosen), "init: frames", enabled=show_progress)
    for _, frame in scene.iter_frames(chosen, workers=config.io_workers):
        bar.update()
        if isinstance(frame, EmptyDepthError):
            summary["frames_no_depth"] += 1
            first_empty = first_empty or frame
            continue
        if isinstance(frame, Exception):
            raise frame
        blur_scores.append(laplacian_variance(frame.color))
        if blur_scores[-1] < config.blur_threshold:
            summary["frames_blurry"] += 1
            continue
        if config.image_size is not None:
            frame = frame.resized(*config.image_size)
        clouds.append(unproject_frame(frame, config.max_depth, config.points_per_frame, rng, config.min_depth))
        if tsdf is not None:
            tsdf.integrate(frame)
        summary["frames_used"] += 1
    bar.close()
    if blur_scores:
        summary["blur_score_median"] = float(np.median(blur_scores))
    _require_frames(scene, len(chosen), config, summary, first_empty, time.perf_counter() - t0)
    raw = PointCloud.concatenate(clouds)
    if len(raw) == 0:
        raise InputError(
            scene.root,
            f"no depth within {config.min_depth}-{config.max_depth} m in any used frame",
            "check ${max_depth}/${min_depth} and the depth unit",
        )
    return raw


def _require_frames(scene: Scene, selected: int, config: InitConfig, summary: dict, first_empty, seconds: float):
    """No valid depth at all is bad input; fewer than ``min_frames`` usable
    frames is a defective scene (the summary says why)."""
    if summary["frames_used"] == 0 and summary["frames_no_depth"] == selected:
        raise InputError(
            first_empty.path if first_empty else scene.root,
            "no selected frame has valid depth (all depth maps are zero)",
            "check the depth export of this scene",
        )
    if summary["frames_used"] < config.min_frames:
        summary["seconds"] = seconds
        reason = (
            f"only {summary['frames_used']} usable frames of {selected} selected "
            f"({summary['frames_blurry']} blurry below {config.blur_threshold}, {summary['frames_no_depth']} without "
            "depth); "
            f"at least {config.min_frames} are needed"
        )
        summary["defective"] = reason
        err = DefectiveSceneError(scene.root, reason)
        err.summary = summary
        raise err


def _outlier_counts(raw: PointCloud, outliers: OutlierFilter) -> dict:
    return dict(
        points_raw=len(raw),
        voxels=len(outliers.voxels),
        points_kept=len(outliers.kept),
        points_removed=len(outliers.removed),
        raw_points_kept=int(outliers.raw_kept.sum()),
        components=int(len(outliers.sizes)),
        largest_component=int(outliers.sizes[0]),
        components_kept=int(outliers.kept_components.sum()),
    )


def _tsdf_check(tsdf: TsdfIntegrator, kept_raw: np.ndarray, config: InitConfig) -> tuple[dict, str | None]:
    """The TSDF cross-check's figures, and a warning when the two disagree."""
    agree: SurfaceAgreement = compare_points(
        kept_raw, tsdf.surface_points(), config.agreement_threshold_m, seed=config.seed
    )
    check = {
        **asdict(agree),
        "tsdf_seconds": tsdf.seconds,
        "tsdf_frames": tsdf.frames,
        "tsdf_voxel_m": config.tsdf.voxel_size,
        "compared": "raw points of kept voxels vs. TSDF surface points",
    }
    if min(agree.precision, agree.recall) >= config.warn_below:
        return check, None
    chamfer = "none (an empty set)" if agree.chamfer_m is None else f"{agree.chamfer_m * 100:.1f} cm"
    return check, (
        f"warning: the depth points and the TSDF surface disagree (precision {agree.precision:.2f}, "
        f"recall {agree.recall:.2f} at {agree.threshold_m * 100:.0f} cm, Chamfer {chamfer}): "
        "check the poses and the depth unit"
    )


@dataclass
class OutlierFilter:
    """Step 5-6's result: the voxel cloud, its components' ``sizes`` (largest
    first), which components were kept, the kept and removed voxel points, and
    ``raw_kept``, a mask over the raw points in kept voxels."""

    voxels: object
    sizes: np.ndarray
    kept_components: np.ndarray
    kept: PointCloud
    removed: PointCloud
    raw_kept: np.ndarray


def remove_outliers(raw: PointCloud, config: InitConfig) -> OutlierFilter:
    """Steps 5-6: voxel-downsample ``raw`` at ``config.voxel_size`` and keep the
    largest 26-connected component (and those of ``keep_components_min`` voxels)."""
    vox = voxel_downsample(raw, config.voxel_size)
    comp = connected_components(vox.coords)
    sizes = np.bincount(comp)
    keep_comp = np.arange(len(sizes)) == 0
    if config.keep_components_min > 0:
        keep_comp |= sizes >= config.keep_components_min
    keep_vox = keep_comp[comp]
    raw_kept = _rows_in(vox.index_of(raw.positions), vox.coords[keep_vox])
    return OutlierFilter(vox, sizes, keep_comp, vox.points.select(keep_vox), vox.points.select(~keep_vox), raw_kept)


def occupancy_from_points(points: np.ndarray, config: InitConfig) -> tuple[Normalization, OccupancyGrid]:
    """Steps 7-8: the normalisation of the kept (N, 3) world points (metres)
    and the dilated occupancy grid of the voxels they fall in (raw points
    rather than voxel means: denser)."""
    norm = Normalization.fit(points, config.margin)
    return norm, OccupancyGrid.from_points(points, norm, config.grid_resolution, config.voxel_size).dilated(
        config.dilate
    )


def _rows_in(rows: np.ndarray, table: np.ndarray) -> np.ndarray:
    """Which rows of ``rows`` (N, 3) int appear in ``table`` (M, 3) int."""
    if len(table) == 0 or len(rows) == 0:
        return np.zeros(len(rows), bool)
    lo = np.minimum(rows.min(0), table.min(0))
    span = np.maximum(rows.max(0), table.max(0)) - lo + 1

    def key(a):
        a = a - lo
        return (a[:, 0] * span[1] + a[:, 1]) * span[2] + a[:, 2]

    return np.isin(key(rows), key(table))


def config_to_json(config: InitConfig, scene: Scene | None = None) -> dict:
    d = asdict(config)
    if scene is not None:
        d["scene"] = str(scene.root)
        d["format"] = scene.format
    return d


def write_outputs(out: Path, result: InitResult, config_json: dict, inputs=()) -> None:
    """Write ``init.ply``, ``removed.ply``, ``grid.npz``, ``summary.json`` and
    ``config.json`` into ``out`` at once (a previous run there is replaced
    only when everything has been written; see :mod:`perfception.run.folder`
    for which folders may be replaced; ``inputs`` are the capture's)."""
    with atomic_folder(out, "init-from-depth", inputs) as tmp:
        write_point_cloud(tmp / "init.ply", result.kept)
        write_point_cloud(tmp / "removed.ply", result.removed)
        result.grid.save(tmp / "grid.npz")
        write_json_atomic(tmp / "summary.json", result.summary)
        write_json_atomic(tmp / "config.json", config_json)


def write_defective(out: Path, summary: dict, config_json: dict, inputs=()) -> None:
    """A defective scene's folder: ``summary.json`` (with ``defective``: why) and ``config.json``."""
    with atomic_folder(out, "init-from-depth", inputs) as tmp:
        write_json_atomic(tmp / "summary.json", summary)
        write_json_atomic(tmp / "config.json", config_json)
