"""Random-pose renders of a dataset's object scenes: what the 2D classifiers
train on.

The builder renders them as it builds an object scene (``poses/`` in the
scene's folder). A released dataset ships scenes, not images, so
:func:`prepare_renders` renders them afterwards, once, into each scene's
folder of the cache (``<cache>/releases/<root>-<hash>/<id>/poses/``; a
builder dataset's ``scenes/<id>/poses/``):

* the poses are the paper's Algorithm 1 (:func:`perfception.geometry.poses.random_poses`)
  between the scene's own training cameras (a CO3D release's are what its
  ``label_info.npz`` records; OpenCV axes, camera-to-world, world units);
* each pose writes ``random_XXXX.png`` with its ``_fg`` (RGBA), ``_bg`` and
  ``_mask`` layers (:data:`POSE_LAYERS`) and ``transforms.json``;
* a scene's ``poses/`` is assembled beside its place and renamed in, so it
  is complete or absent: a killed run, run again, renders only the scenes
  still missing;
* the scenes run on the builder's engines (:mod:`.engine`: a process per
  scene on this machine, or Ray tasks), each with its log in
  ``<root>/logs/<id>.log``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..geometry.poses import RandomPoseConfig
from ..io import write_json_atomic
from .engine import EngineConfig, run_jobs
from .index import DatasetScene
from .job import SceneOutcome

#: the renders written per random pose of an object scene
POSE_LAYERS = ("rgb", "fg", "bg", "mask")
PROGRAM = "classify prepare"
#: the poses folder is render's output (render_cameras claims it as its own)
FOLDER_PROGRAM = "render"
#: what a prepared poses folder records of how it was made
STAMP = "poses.json"


def render_random_poses(scene_file: Path, out: Path, poses: RandomPoseConfig = RandomPoseConfig()) -> int:
    """Render ``poses.count`` random poses of a scene file into the folder ``out``
    (see the module docstring); the number rendered. A scene whose cameras
    give no pair to draw between is refused (:class:`InputError`)."""
    from ..geometry.poses import pose_unit, random_poses
    from ..radiance.evaluate.render_job import RenderConfig, render_cameras
    from ..radiance.formats.scene_file import load_scene

    scene = load_scene(scene_file)
    if len(scene.train_cameras) < 2:
        raise InputError(
            scene_file,
            f"the scene records {len(scene.train_cameras)} training camera(s); random poses are drawn between two",
            "use a scene that keeps its capture's cameras (a CO3D release's label_info.npz, a builder scene)",
        )
    unit = pose_unit(scene.train_cameras, scene.grid.normalization.center)
    try:
        cams = random_poses(scene.train_cameras, poses, unit)
    except InputError as e:
        raise InputError(scene_file, e.problem, e.fix) from None
    names = [f"random_{i:04d}" for i in range(len(cams))]
    render_cameras(scene, cams, names, out, RenderConfig(layers=POSE_LAYERS), show_progress=False)
    return len(cams)


def is_prepared(scene: DatasetScene) -> bool:
    """Whether the scene has its random-pose renders already (without converting it)."""
    return (scene.path.parent / "poses").is_dir()


def render_scene_poses(
    scene: DatasetScene, root, config: RandomPoseConfig, show_progress: bool = False
) -> SceneOutcome:
    """One scene's ``poses/`` (an engine's work function, :data:`.engine.Work`):
    ``done`` with the number of views, or ``defective`` with the reason."""
    from ..run.folder import atomic_folder

    start = time.perf_counter()
    if is_prepared(scene):
        return SceneOutcome(scene.id, "done", "rendered before", 0.0, {"views": 0})
    try:
        scene_file = scene.scene_file  # a released scene is converted here
        with atomic_folder(scene_file.parent / "poses", FOLDER_PROGRAM, (scene.source,)) as tmp:
            n = render_random_poses(scene_file, tmp, config)
            write_json_atomic(tmp / STAMP, {"program": PROGRAM, **config.to_json()})
    except InputError as e:
        return SceneOutcome(scene.id, "defective", " ".join(str(e).split()), time.perf_counter() - start)
    seconds = time.perf_counter() - start
    print(f"scene {scene.id}: {n} random poses in {seconds:.1f} s", flush=True)
    return SceneOutcome(scene.id, "done", "", seconds, {"views": n})


@dataclass(frozen=True)
class PrepareSummary:
    """What a prepare run did: scenes rendered now, found rendered, and refused (id -> reason)."""

    rendered: tuple[str, ...]
    found: tuple[str, ...]
    refused: dict
    views: int
    seconds: float


def prepare_renders(
    scenes: Sequence[DatasetScene],
    root: Path,
    config: RandomPoseConfig = RandomPoseConfig(),
    engine: EngineConfig = EngineConfig(),
    on_scene: Callable[[str, SceneOutcome], None] | None = None,
) -> PrepareSummary:
    """Render every scene's random poses that are not rendered yet (see the
    module docstring), on ``engine``; logs under ``root/logs``. ``on_scene``
    is told of each finished scene (in this process)."""
    start = time.perf_counter()
    found = tuple(s.id for s in scenes if is_prepared(s))
    todo = [s for s in scenes if not is_prepared(s)]  # a scene is its own job: the engines need only its id
    rendered, refused, views = [], {}, 0

    def finished(scene: DatasetScene, outcome: SceneOutcome) -> None:
        nonlocal views
        if outcome.state == "done":
            rendered.append(scene.id)
            views += int(outcome.metrics.get("views", 0))
        else:
            refused[scene.id] = outcome.reason
        if on_scene is not None:
            on_scene(scene.id, outcome)

    if todo:
        run_jobs(todo, root, config, engine, finished, work=render_scene_poses)
    return PrepareSummary(tuple(rendered), found, refused, views, time.perf_counter() - start)


__all__ = [
    "POSE_LAYERS",
    "PrepareSummary",
    "is_prepared",
    "prepare_renders",
    "render_random_poses",
    "render_scene_poses",
]
