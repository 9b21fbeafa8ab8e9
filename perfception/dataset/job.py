"""One scene's conversion: a pure function of its capture and the build
config, writing one folder ``DATASET/scenes/<id>/``.

read -> depth init (RGB-D kinds) -> fit (the kind's preset with the build's
overrides) -> held-out evaluation -> quality gate -> voxel labels (captures
with a labelled ScanNet mesh) -> random-pose renders with fg/bg/mask layers
(object-centric kinds) -> ``scenes/<id>/``.

Intermediate results live in ``DATASET/work/<id>/`` (the init grid, the
fit's checkpoint), so a killed attempt continues where its last checkpoint
left it. The scene folder is assembled beside its final place and renamed
into it: it is either complete or absent. A per-scene ``flock`` on the work
folder keeps two builders (shards, a re-run while an orphan still works)
off the same scene.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from ..errors import DefectiveSceneError, InputError
from ..geometry.depth_init import InitConfig
from ..geometry.poses import RandomPoseConfig
from ..io import make_folder, write_json_atomic
from ..options import ConfigError, JsonConfig, nonnegative, positive
from ..run.folder import atomic_folder, claim, is_ours, remove_ours, stale_temporaries
from .layout import DatasetLayout
from .manifest import SceneEntry


@dataclass(frozen=True)
class BuildConfig(JsonConfig):
    """How every scene of a dataset is converted.

    Attributes:
        min_psnr: held-out PSNR (dB) below which a fitted scene is rejected
            (15 dB is the paper's lowest bar).
        max_lpips: held-out LPIPS-VGG above which a fitted scene is rejected
            (None: no LPIPS gate; a scene without an LPIPS figure passes it).
        min_frames: usable frames (after the reader's and the object filter's
            skips) below which a scene is defective.
        scannet_preset: fit preset of ScanNet scans.
        rgbd_preset: fit preset of other RGB-D captures (7-Scenes, TUM).
        co3d_preset: fit preset of CO3D sequences.
        nerf_preset: fit preset of transforms.json captures.
        init: the depth-init stage's options (RGB-D kinds).
        random_poses: random-pose renders per object scene (0: none).
        poses: how the random poses are drawn and sized.
        label_distance: metres to the nearest labelled mesh vertex for a voxel
            label (captures with a ``*_vh_clean_2.labels.ply``).
        keep_work: keep ``work/<id>/`` (init outputs, checkpoint) after a
            scene is finished.
        fit_overrides: fit options applied on top of every preset (the
            ``--fit.*`` options); a new steps rescales the preset's schedule.
    """

    min_psnr: float = 15.0
    max_lpips: float | None = None
    min_frames: int = nonnegative(10)
    scannet_preset: str = "scannet"
    rgbd_preset: str = "scannet"
    co3d_preset: str = "co3d"
    nerf_preset: str = "object-quick"
    init: InitConfig = field(default_factory=InitConfig)
    random_poses: int = nonnegative(50)
    poses: RandomPoseConfig = field(default_factory=RandomPoseConfig)
    label_distance: float = positive(0.05)
    keep_work: bool = False
    fit_overrides: dict = field(default_factory=dict)

    def __post_init__(self):
        super().__post_init__()
        from ..radiance.presets import PRESETS

        for kind in ("scannet", "rgbd", "co3d", "nerf"):
            name = getattr(self, f"{kind}_preset")
            if name not in PRESETS:
                raise ConfigError(f"{kind}_preset", name, "unknown preset", f"use one of {', '.join(sorted(PRESETS))}")

    def fit_config(self, entry: SceneEntry):
        """The fit options of ``entry``: its preset, then the overrides."""
        from ..radiance.presets import PRESETS, with_overrides

        name = entry.preset or getattr(self, f"{entry.kind}_preset")
        return with_overrides(PRESETS[name], self.fit_overrides)

    def to_json(self) -> dict:
        from dataclasses import asdict

        return json.loads(json.dumps(asdict(self), default=str))


@dataclass(frozen=True)
class SceneOutcome:
    """What one attempt at a scene ended as (see :mod:`.status`).

    Attributes:
        id: the scene id.
        state: done, rejected, defective or failed.
        reason: one line (empty when done).
        seconds: wall time of the attempt.
        metrics: PSNR, SSIM, frames, bytes, fit steps, resumed_from, ...
    """

    id: str
    state: str
    reason: str = ""
    seconds: float = 0.0
    metrics: dict = field(default_factory=dict)


class SceneBusy(RuntimeError):
    """Another live builder holds the scene's lock."""


def build_scene(entry: SceneEntry, dataset, config: BuildConfig, show_progress: bool = False) -> SceneOutcome:
    """Convert one capture into ``DATASET/scenes/<id>/`` (see the module
    docstring). Bad input and unusable scenes end as ``defective``, a fit
    below the gate as ``rejected``; other errors propagate (the engine
    records them as ``failed``). Raises :class:`SceneBusy` when another
    builder is working on the scene."""
    # a worker is another process: it takes its own (shared) hold of the dataset, when the folder is one
    layout = DatasetLayout(claim(dataset, "build-dataset", shared=True) if is_ours(dataset) else Path(dataset))
    work = make_folder(layout.work(entry.id))
    start = time.perf_counter()
    with _scene_lock(work / ".lock", entry.id):
        _log(f"scene {entry.id}: {entry.kind} capture {entry.path}")
        try:
            state, reason, metrics = _convert(entry, layout, config, show_progress)
        except (InputError, DefectiveSceneError, ConfigError) as e:
            state, reason, metrics = "defective", _one_line(e), {}
        seconds = time.perf_counter() - start
        if state != "done" or not config.keep_work:
            remove_ours(work / "renders", leave_others=True)
        if state == "done" and not config.keep_work:
            remove_ours(work, leave_others=True)
        _log(f"scene {entry.id}: {state}{': ' + reason if reason else ''} ({seconds:.1f} s)")
        return SceneOutcome(entry.id, state, reason, seconds, metrics)


def _convert(entry: SceneEntry, layout: DatasetLayout, config: BuildConfig, show_progress: bool):
    from ..geometry.poses import object_frames
    from ..geometry.readers import open_source
    from ..radiance.train.fit_job import run_fit

    work = layout.work(entry.id)
    scene = open_source(entry.source)
    fit_cfg = config.fit_config(entry)
    usable = len(object_frames(scene)) if fit_cfg.views.object_frames else len(scene)
    frames = {"frames_total": len(scene) + len(scene.skipped), "frames_usable": usable}
    if usable < config.min_frames:
        skipped = ", ".join(f"{k} {v}" for k, v in _skip_counts(scene).items())
        return (
            "defective",
            f"{usable} usable frames, fewer than {config.min_frames}" + (f" (skipped: {skipped})" if skipped else ""),
            frames,
        )
    init_grid = _depth_init(scene, work / "init", config.init) if entry.spec.depth_init else None
    checkpoint = work / "fit" / "checkpoint.pt"
    if checkpoint.exists():
        _log(f"scene {entry.id}: continuing the fit from {checkpoint}")
    else:
        _log(f"scene {entry.id}: fitting from step 0")
    result = run_fit(scene, work / "fit", fit_cfg, init_grid=init_grid, resume=True, show_progress=show_progress)
    m = result.metrics
    metrics = {
        **frames,
        "psnr": m.get("psnr_mean"),
        "ssim": m.get("ssim_mean"),
        "lpips": m.get("lpips_mean"),
        "lpips_alex": m.get("lpips_alex_mean"),
        "steps": m.get("steps"),
        "resumed_from": m.get("resumed_from"),
        "train_seconds": m.get("train_seconds"),
        "voxels": m.get("num_voxels"),
        "resolution": m.get("resolution"),
        "scene_bytes": m.get("file_bytes"),
        "source_bytes": folder_bytes(entry.path),
        "preset": entry.preset or getattr(config, f"{entry.kind}_preset"),
        "kind": entry.kind,
        "label": entry.label,
    }
    if m.get("psnr_mean") is None:
        return "defective", "no held-out view to judge the fit by (too few frames for a test split)", metrics
    if m["psnr_mean"] < config.min_psnr:
        return "rejected", f"held-out PSNR {m['psnr_mean']:.2f} dB is below the gate's {config.min_psnr:g} dB", metrics
    lp = m.get("lpips_mean")
    if config.max_lpips is not None and lp is not None and lp > config.max_lpips:
        return "rejected", f"held-out LPIPS {lp:.3f} is above the gate's {config.max_lpips:g}", metrics
    folder = _assemble(entry, layout, config, work, metrics)
    metrics["folder_bytes"] = folder_bytes(folder)
    return "done", "", metrics


def _depth_init(scene, out: Path, config: InitConfig) -> Path:
    """The occupancy grid of the depth-init stage, reused when an earlier
    attempt already wrote it with the same options."""
    from ..geometry.depth_init import config_to_json, run_init, write_outputs

    cfg_json = config_to_json(config, scene)
    grid = out / "grid.npz"
    if grid.is_file():
        try:
            if json.loads((out / "config.json").read_text()) == json.loads(json.dumps(cfg_json)):
                return grid
        except (OSError, ValueError):  # unreadable, not JSON, not UTF-8: made again
            pass
    result = run_init(scene, config, show_progress=False)
    write_outputs(out, result, cfg_json)
    s = result.summary
    _log(f"depth init: {s['frames_used']}/{s['frames_total']} frames, {s['occupied_voxels']} occupied voxels")
    return grid


def _assemble(entry: SceneEntry, layout: DatasetLayout, config: BuildConfig, work: Path, metrics: dict) -> Path:
    """Everything of a done scene in a temporary folder beside ``scenes/<id>``,
    then renamed into place (:func:`perfception.run.folder.atomic_folder`:
    a folder a lost status line left is replaced only when it is ours)."""
    fit = work / "fit"
    final = layout.scene(entry.id)
    final.parent.mkdir(parents=True, exist_ok=True)
    for stale in stale_temporaries(final):  # a killed attempt's: exactly this id's, and we hold its lock
        shutil.rmtree(stale, ignore_errors=True)
    with atomic_folder(final, "build-dataset", (entry.path,)) as tmp:
        for name in ("scene.npz", "metrics.json", "config.json"):
            shutil.copy2(fit / name, tmp / name)
        if (fit / "renders").is_dir():
            shutil.copytree(fit / "renders", tmp / "renders")
        if (work / "init" / "summary.json").is_file():
            shutil.copy2(work / "init" / "summary.json", tmp / "init_summary.json")
        labelled = _labelled_mesh(entry)
        if labelled is not None:
            from .labels import label_scene_file

            res = label_scene_file(tmp / "scene.npz", labelled, config.label_distance, tmp / "labels.npz")
            metrics["labelled_share"] = float(res.labels.share_labelled)
        if entry.spec.object_centric and config.random_poses:
            metrics["random_poses"] = _random_pose_renders(tmp / "scene.npz", tmp / "poses", config)
        write_json_atomic(tmp / "build.json", {"entry": entry.to_json(), "metrics": metrics, "build": config.to_json()})
    return final


def _random_pose_renders(scene_path: Path, out: Path, config: BuildConfig) -> int:
    from .renders import render_random_poses

    try:
        return render_random_poses(scene_path, out, replace(config.poses, count=config.random_poses))
    except InputError as e:  # the fit is fine; the scene is kept without renders, and says why
        _log(f"no random-pose renders: {e}")
        return 0


def _labelled_mesh(entry: SceneEntry) -> Path | None:
    """A ScanNet scan's ``<scene>_vh_clean_2.labels.ply``, if it has one."""
    if entry.kind != "scannet":
        return None
    folder = entry.path if entry.path.is_dir() else entry.path.parent
    found = sorted(folder.glob("*_vh_clean_2.labels.ply"))
    return found[0] if found else None


def _skip_counts(scene) -> dict:
    counts: dict = {}
    for s in scene.skipped:
        counts[s.kind] = counts.get(s.kind, 0) + 1
    return counts


def folder_bytes(path: Path) -> int:
    """Bytes of a file, or of every file under a folder."""
    path = Path(path)
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


class _scene_lock:
    """An exclusive, non-blocking ``flock`` (released when its process dies)."""

    def __init__(self, path: Path, sid: str):
        self.path, self.sid, self.fd = path, sid, None

    def __enter__(self):
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise SceneBusy(f"scene {self.sid} is being built by another process") from None
        return self

    def __exit__(self, *exc):
        os.close(self.fd)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _log(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", file=sys.stderr, flush=True)
