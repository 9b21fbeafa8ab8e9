"""Everything :mod:`perfception.export` makes of one scene file (and,
optionally, its voxel labels, segmentation predictions and classification
predictions), or of a whole dataset folder.

Outputs in ``out`` (each file written to a temporary name and renamed):

* ``points.ply`` (x y z, red green blue from the DC term, density, and
  ``label`` / ``prediction`` integers when given), ``points_labels.ply``,
  ``points_predictions.ply``, ``points_errors.ply`` (ScanNet-20 palette
  colours; errors green/red);
* ``mesh.ply`` and ``mesh.glb`` (marching cubes at ``mesh_level``);
* ``background/layer_XX.png`` (+ ``_density``) for a background model;
* ``views/<mode>/<view>.png`` (modes rgb, label, prediction, error);
* ``turntable/frame_XXXX.png`` and ``turntable/turntable.mp4``;
* ``index.html`` (see :mod:`.report`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.ply import write_ply
from ..io import copy_file, make_folder, read_json, read_npz, write_image
from ..options import ConfigError, JsonConfig, nonnegative, positive
from ..progress import Progress
from ..radiance.formats.scene_file import SceneFile, load_scene
from ..run.folder import claim, finish, remove_ours
from .geometry import VoxelPoints, align_predictions, error_colors, extract_mesh, label_colors, voxel_points, write_mesh

WHAT = ("points", "mesh", "background", "views", "turntable", "report")


@dataclass(frozen=True)
class ExportConfig(JsonConfig):
    """What to export, and how.

    Attributes:
        what: any of points, mesh, background, views, turntable, report.
        min_density: voxels below this density are left out of the points files.
        view_min_density: ... and out of the views and the report's 3D view
            (the faint voxels around surfaces hide them; 0 shows all).
        mesh_level: the density the mesh surface is drawn at.
        view_size: size of the geometry views (pixels).
        views_per_kind: training cameras and orbit cameras drawn (each).
        frames: turntable frames.
        turntable_side: longest side of the turntable frames (pixels).
        fps: turntable video frame rate.
    """

    what: tuple[str, ...] = WHAT
    min_density: float = nonnegative(0.0)
    view_min_density: float = nonnegative(10.0)
    mesh_level: float = 10.0
    view_size: tuple[int, int] = (320, 240)
    views_per_kind: int = positive(3)
    frames: int = positive(36)
    turntable_side: int = positive(320)
    fps: int = positive(12)

    def __post_init__(self):
        super().__post_init__()
        bad = [w for w in self.what if w not in WHAT]
        if bad or not self.what:
            raise ConfigError("what", ",".join(self.what), "unknown or no exports", f"choose from {', '.join(WHAT)}")


@dataclass
class ExportResult:
    """The files written, by export."""

    files: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def all(self) -> list[Path]:
        return [p for v in self.files.values() for p in v]


def export_scene(
    scene_file,
    out,
    config: ExportConfig = ExportConfig(),
    labels=None,
    predictions=None,
    classification=None,
    show_progress: bool = True,
) -> ExportResult:
    """Export one scene file into ``out`` (see the module docstring).

    ``labels``: a ``labels.npz`` of ``segment.py label`` (one per voxel);
    ``predictions``: a ``prediction.npz`` of ``segment.py predict``;
    ``classification``: a predictions JSON of ``classify.py predict``.
    """
    scene_file = Path(scene_file)
    scene = load_scene(scene_file)
    out = claim(out, "export", (scene_file, labels, predictions, classification))
    remove_ours(out / "index.html")  # written last: a killed re-export never shows the last run's page
    points, keep = _points(scene, config.min_density)
    colors = {"rgb": points.rgb}
    lab = pred = None
    if labels is not None:
        from ..geometry.labels import read_voxel_labels

        lab = read_voxel_labels(Path(labels), scene.grid.num_voxels)[keep]
        colors["label"] = label_colors(lab)
    if predictions is not None:
        pred = _read_predictions(Path(predictions), points)
        colors["prediction"] = label_colors(pred)
    if lab is not None and pred is not None:
        colors["error"] = error_colors(lab, pred)
    result = ExportResult()
    bar = Progress(len(config.what), "export", enabled=show_progress, log_every=100 / len(config.what))
    for what in config.what:
        if what == "points":
            result.files["points"] = _write_points(out, points, colors, lab, pred)
        elif what == "mesh":
            result.files["mesh"] = _write_mesh(scene, out, config.mesh_level, result)
        elif what == "background":
            result.files["background"] = _write_background(scene, out, result)
        elif what == "views":
            shown, cols = _visible(points, colors, config.view_min_density)
            result.files["views"] = _write_views(scene, shown, cols, out, config)
        elif what == "turntable":
            from .turntable import turntable

            result.files["turntable"] = turntable(
                scene, out / "turntable", config.frames, config.turntable_side, config.fps, show_progress=False
            )
        elif what == "report":
            shown, cols = _visible(points, colors, config.view_min_density)
            result.files["report"] = [_write_report(scene_file, scene, shown, cols, out, result, classification)]
        bar.update()
    bar.close()
    finish(out)
    return result


def _points(scene: SceneFile, min_density: float) -> tuple[VoxelPoints, np.ndarray]:
    keep = scene.grid.density.numpy() >= min_density
    if not keep.any():
        raise InputError(None, f"no voxel has density {min_density:g} or more", "lower ${min_density}")
    return voxel_points(scene.grid, min_density), keep


def _visible(points: VoxelPoints, colors: dict, min_density: float) -> tuple[VoxelPoints, dict]:
    """The voxels at ``min_density`` or more (all of them if none is)."""
    keep = points.density >= min_density
    if not keep.any():
        return points, colors
    shown = VoxelPoints(points.xyz[keep], points.rgb[keep], points.density[keep], points.voxel_size)
    return shown, {k: v[keep] for k, v in colors.items()}


def _read_predictions(path: Path, points: VoxelPoints) -> np.ndarray:
    if not path.is_file():
        raise InputError(
            path, "the predictions file does not exist", "pass prediction.npz from apps/segment.py predict"
        )
    z = read_npz(
        path,
        "segmentation prediction",
        "pass prediction.npz from apps/segment.py predict",
        required=("centers", "labels"),
    )
    return align_predictions(points, z["centers"], z["labels"].astype(np.int64), points.voxel_size)


def _write_points(out: Path, points: VoxelPoints, colors: dict, lab, pred) -> list[Path]:
    props = {"density": points.density}
    if lab is not None:
        props["label"] = lab.astype(np.int32)
    if pred is not None:
        props["prediction"] = pred.astype(np.int32)
    files = [out / "points.ply"]
    write_ply(files[0], points.xyz, points.rgb, props)
    for mode, name in (
        ("label", "points_labels.ply"),
        ("prediction", "points_predictions.ply"),
        ("error", "points_errors.ply"),
    ):
        if mode in colors:
            write_ply(out / name, points.xyz, colors[mode])
            files.append(out / name)
    return files


def _write_mesh(scene: SceneFile, out: Path, level: float, result: ExportResult) -> list[Path]:
    mesh = extract_mesh(scene.grid, level)
    files = [out / "mesh.ply", out / "mesh.glb"]
    for f in files:
        write_mesh(mesh, f)
    import trimesh

    closed = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False).is_watertight
    result.notes.append(f"mesh: {len(mesh.triangles)} triangles at density {level:g}, {'closed' if closed else 'open'}")
    return files


def _write_background(scene: SceneFile, out: Path, result: ExportResult) -> list[Path]:
    from ..radiance.grid.sh import C0

    bg = scene.background_model
    if bg is None:
        result.notes.append("background: the scene has a constant background, no layers to export")
        return []
    files = []
    color = np.clip(C0 * bg.color.numpy() + 0.5, 0, 1)
    density = bg.density.numpy()
    scale = max(float(density.max()), 1e-6)
    for i in range(color.shape[0]):
        for name, img in (
            (f"layer_{i:02d}.png", color[i]),
            (f"layer_{i:02d}_density.png", density[i] / scale),
        ):
            path = out / "background" / name
            make_folder(path.parent)
            files.append(write_image(path, img))
    return files


def _write_views(scene: SceneFile, points: VoxelPoints, colors: dict, out: Path, config: ExportConfig) -> list[Path]:
    from .inspection import inspection_cameras, render_views

    views = inspection_cameras(points, scene.train_cameras, config.view_size, config.views_per_kind)
    files = []
    for mode, col in colors.items():
        for v, img in zip(views, render_views(points, col, views, scene.train_cameras)):
            path = out / "views" / mode / f"{v.name}.png"
            make_folder(path.parent)
            files.append(write_image(path, img))
    return files


def _write_report(
    scene_file: Path, scene: SceneFile, points, colors, out: Path, result: ExportResult, classification
) -> Path:
    from .report import psnr_plot, scene_report, viewer_data

    metrics = dict(scene.metrics)
    folder = scene_file.parent
    full = folder / "metrics.json"
    if full.is_file():  # the fit's metrics.json has the per-view figures the scene file leaves out
        fit_metrics = read_json(full, "fit's metrics", "fit the scene again (the file is damaged), or move it away")
        metrics = {**metrics, **fit_metrics}
    strips = []
    if (folder / "renders").is_dir():
        dest = out / "strips"
        make_folder(dest)
        for f in sorted((folder / "renders").glob("*.png")):
            copy_file(f, dest / f.name)
            strips.append(f"strips/{f.name}")
    psnr_png = None
    if metrics.get("per_view"):
        psnr_plot(out / "psnr.png", metrics["per_view"])
        psnr_png = "psnr.png"
    views = {}
    for p in result.files.get("views", []):
        views.setdefault(p.parent.name, []).append(str(p.relative_to(out)))
    extra = [
        ("voxels shown", str(len(points))),
        ("background", "model" if scene.background_model is not None else "constant"),
    ]
    if classification is not None:
        extra.append(("classified as", _classified_as(Path(classification))))
    extra += [("note", n) for n in result.notes]
    tt = "turntable/turntable.mp4" if result.files.get("turntable") else None
    return scene_report(
        out,
        f"{folder.name}: {scene_file.name}",
        metrics,
        viewer_data(points, colors),
        strips,
        views,
        extra,
        psnr_png,
        tt,
    )


def _classified_as(path: Path) -> str:
    """The top three classes of ``classify.py predict``'s JSON, as one line."""
    fix = "pass the JSON that apps/classify.py predict wrote"
    data = read_json(path, "classification", fix)
    preds = data.get("predictions")
    try:
        top = preds[0]["top5"][:3]
        return ", ".join(f"{t['class']} {float(t['score']):.2f}" for t in top)
    except (TypeError, KeyError, IndexError, ValueError):
        raise InputError(path, "the classification has no predictions[0].top5 list of {class, score}", fix) from None


def export_dataset(
    dataset, out, config: ExportConfig = ExportConfig(), show_progress: bool = True, scannet=None, cache=None
) -> Path:
    """A page of a builder's dataset (every scene with its gate state) or of
    a released PeRFception dataset (its scenes converted into ``cache``,
    ScanNet's labelled from the meshes under ``scannet``), and a report per
    done scene under ``out/scenes/<id>/``. Returns the page. The dataset is
    read through :func:`perfception.dataset.index.open_dataset` (every id
    checked, every path under the dataset); ``out`` is claimed
    (:func:`perfception.run.folder.claim`) and never the dataset."""
    from ..dataset.index import open_dataset
    from ..dataset.layout import DatasetLayout
    from ..dataset.manifest import id_problem
    from ..dataset.release import release_folders
    from ..dataset.status import StatusLog
    from .report import dataset_report

    layout = DatasetLayout(dataset)
    built = layout.index.is_file()
    if not built and not release_folders(layout.root):
        raise InputError(
            layout.index,
            "no dataset index here (and no released scenes)",
            "point ${dataset} at a folder built by apps/build_dataset.py or a released PeRFception dataset",
        )
    data = open_dataset(layout.root, scannet=scannet, cache=cache)
    excluded = data.info.get("excluded", {})
    bad = [i for i in excluded if id_problem(i) is not None] if isinstance(excluded, dict) else ["(not a table)"]
    if bad:
        raise InputError(
            layout.index,
            f"names an excluded scene {bad[0]!r} that is not a scene id",
            "re-run the builder to rewrite the index",
        )
    out = claim(out, "export", (layout.root,))
    remove_ours(out / "index.html")
    latest = StatusLog(layout.status).latest() if built else {}
    rows = []
    done = {s.id: s for s in data.scenes}
    ids = list(done) + [i for i in excluded if i not in done]
    bar = Progress(len(done), "scene reports", enabled=show_progress)
    per_scene = ExportConfig(
        **{
            **config.__dict__,
            "what": tuple(w for w in config.what if w in ("views", "report")) or ("report",),
            "views_per_kind": 1,
        }
    )
    for sid in ids:
        rec = latest.get(sid)
        state = rec.state if rec else ("done" if sid in done else "to do")
        row = {"id": sid, "state": state, "reason": rec.reason if rec else ""}
        if sid in done:
            scene_dir = out / "scenes" / sid
            labels = done[sid].labels_file
            res = export_scene(done[sid].scene_file, scene_dir, per_scene, labels, show_progress=False)
            m = done[sid].metrics
            thumb = next((p for p in res.files.get("views", []) if p.parent.name == "rgb"), None)
            strips = sorted((scene_dir / "strips").glob("*.png")) if (scene_dir / "strips").is_dir() else []
            thumb = thumb or (strips[0] if strips else None)
            row.update(
                psnr=m.get("psnr"),
                ssim=m.get("ssim"),
                lpips=m.get("lpips"),
                voxels=m.get("voxels"),
                link=f"scenes/{sid}/index.html",
                thumbnail=str(thumb.relative_to(out)) if thumb else None,
            )
            bar.update()
        elif rec is not None:
            row.update(psnr=rec.metrics.get("psnr"), ssim=rec.metrics.get("ssim"), lpips=rec.metrics.get("lpips"))
        rows.append(row)
    bar.close()
    report = dataset_report(out, f"dataset {layout.root.name}", rows)
    finish(out)
    return report


__all__ = ["WHAT", "ExportConfig", "ExportResult", "export_dataset", "export_scene"]
