"""A catalogue of bad and hostile inputs, each run through a real program.

Every case builds its files in a folder of its own (from small samples made
once), runs one program, and says how it must end: the exit status, and a
pattern the one ``error:`` line must match (for cases that must succeed, a
pattern of what they print). A run is *clean* when it ends that way, prints
no traceback, runs no pickled payload and changes nothing outside its
``--out`` (and no file that was already inside it).

``tests/apps/test_bad_inputs.py`` runs every case in-process (fast);
``bench/bad_inputs.py --json`` runs every case as a separate process, as a
user would, and counts the outcomes.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .data_paths import REPO, app_command

#: the file a pickled payload would create (it must never appear)
PAYLOAD = "PAYLOAD_RAN"


# --- samples, built once ------------------------------------------------------------


@dataclass(frozen=True)
class Samples:
    """Small inputs the cases copy: an object capture (NeRF layout), a room
    (ScanNet export layout), a scene file, a finished fit of ``FIT`` and a
    builder-style dataset folder holding the scene file."""

    object_capture: Path
    room_capture: Path
    scene_file: Path
    finished_fit: Path
    dataset: Path


#: a fit that takes a second
FIT = ["--steps", "10", "--resolution", "16", "--batch-size", "256", "--holdout", "every:4", "--quiet"]


def make_samples(root: Path) -> Samples:
    from perfception.geometry.classes import SCANNET20_NAMES
    from perfception.geometry.labels import write_voxel_labels
    from perfception.geometry.readers import open_scene
    from perfception.geometry.synthetic import ObjectConfig, RoomConfig, generate_object, generate_room
    from perfception.radiance.presets import preset
    from perfception.radiance.train.fit_job import run_fit

    obj = generate_object(root / "object", ObjectConfig(seed=2), views=8, width=24, height=24)
    room = generate_room(root / "room", RoomConfig(seed=3, furniture=2), frames=6, width=32, height=24)
    cfg = preset("quick", steps=10, resolution=16, batch_size=256, holdout="every:4")
    run_fit(open_scene(obj), root / "fit", cfg, show_progress=False)
    dataset = root / "dataset"
    (dataset / "scenes" / "toy").mkdir(parents=True)
    shutil.copy2(root / "fit" / "scene.npz", dataset / "scenes" / "toy" / "scene.npz")
    n = np.load(root / "fit" / "scene.npz")["voxel_index"].shape[0]
    labels = np.random.default_rng(0).integers(0, 3, n)
    write_voxel_labels(
        dataset / "scenes" / "toy" / "labels.npz", labels, np.zeros(n, np.float32), SCANNET20_NAMES, 1.0, "test"
    )
    index = {"version": 1, "scenes": [{"id": "toy", "path": "scenes/toy", "label": "thing", "metrics": {"psnr": 20.0}}]}
    (dataset / "dataset.json").write_text(json.dumps(index))
    (dataset / "status.jsonl").write_text(json.dumps({"id": "toy", "state": "done", "metrics": {"psnr": 20.0}}) + "\n")
    return Samples(obj, room, root / "fit" / "scene.npz", root / "fit", dataset)


# --- the cases --------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    """One bad input.

    Attributes:
        name: what is tried.
        program: the ``apps/`` program (``fit``, ``segment``, ...).
        build: ``build(work, samples) -> argv``: makes the case's files in ``work``.
        exit_code: how the run must end.
        message: a pattern the ``error:`` line must match (exit 0: the output).
        cwd: run inside this folder of ``work`` (``--out .`` cases).
        env: environment variables set for the run.
        file_size_limit: the run's ``ulimit -f`` in bytes (a scheduler's file-size limit).
    """

    name: str
    program: str
    build: Callable[[Path, Samples], list]
    exit_code: int
    message: str
    cwd: str = ""
    env: dict = field(default_factory=dict)
    file_size_limit: int | None = None


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True) if src.is_dir() else shutil.copy2(src, dst)
    return dst


def _capture(work: Path, s: Samples, edit: Callable[[dict, Path], None] | None = None) -> Path:
    """A copy of the object capture with its transforms.json edited."""
    cap = _copy(s.object_capture, work / "capture")
    if edit is not None:
        meta = json.loads((cap / "transforms.json").read_text())
        edit(meta, cap)
        (cap / "transforms.json").write_text(json.dumps(meta))  # NaN and Infinity as Python writes them
    return cap


def _fit_with(edit) -> Callable:
    return lambda w, s: [_capture(w, s, edit), "--out", w / "out", *FIT]


def _field_of_view(angle: float):
    def edit(meta, cap):
        for fr in meta["frames"]:
            for k in ("fl_x", "fl_y", "cx", "cy"):
                fr.pop(k, None)
        meta["camera_angle_x"] = angle

    return edit


def _unmarked(folder: Path) -> Path:
    """``folder`` without our marker (as a capture from a camera is)."""
    from perfception.run.folder import MARKER

    (folder / MARKER).unlink(missing_ok=True)
    return folder


def _frame0(key, value):
    def edit(meta, cap):
        meta["frames"][0][key] = value

    return edit


def _payload(path: Path, work: Path, fmt: str) -> Path:
    """A torch file whose pickle runs ``touch PAYLOAD`` when unpickled without ``weights_only``."""
    import torch

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {work / PAYLOAD}",))

    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": fmt, "step": 1, "config": {}, "model": Payload()}, path)
    return path


def _marked(folder: Path, program: str) -> Path:
    from perfception.run.folder import write_marker

    folder.mkdir(parents=True, exist_ok=True)
    write_marker(folder, program)
    return folder


def _user_folder(work: Path) -> Path:
    """A folder of someone's own files."""
    d = work / "thesis"
    d.mkdir(parents=True)
    (d / "chapter1.tex").write_text("years of work")
    (d / "figures").mkdir()
    (d / "figures" / "plot.pdf").write_bytes(b"%PDF")
    return d


def _scene_with(work: Path, s: Samples, change: Callable[[dict], None]) -> Path:
    with np.load(s.scene_file, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    change(arrays)
    out = work / "scene.npz"
    np.savez_compressed(out, **arrays)
    return out


def _nan_frame(arrays):
    arrays["world_to_unit"] = arrays["world_to_unit"].copy()
    arrays["world_to_unit"][0, 0] = np.nan


def _huge_resolution(arrays):
    arrays["resolution"] = np.array(100000)


def _npz_bomb(work: Path, s: Samples) -> Path:
    """A scene file whose density array claims 10^12 floats (4 TB) in a few bytes."""
    out = work / "scene.npz"
    with zipfile.ZipFile(s.scene_file) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename == "density.npy":
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(head, {"descr": "<f4", "fortran_order": False, "shape": (10**12,)})
                dst.writestr(info.filename, head.getvalue() + b"\0" * 64)
            else:
                dst.writestr(info, src.read(info))
    return out


def _dataset(work: Path, s: Samples, edit_index=None, status_line: str | None = None) -> Path:
    ds = _copy(s.dataset, work / "dataset")
    if edit_index is not None:
        index = json.loads((ds / "dataset.json").read_text())
        edit_index(index)
        (ds / "dataset.json").write_text(json.dumps(index))
    if status_line is not None:
        with open(ds / "status.jsonl", "a") as f:
            f.write(status_line + "\n")
    return ds


def _scannet_root(work: Path, s: Samples) -> Path:
    root = work / "scannet"
    (root / "scans").mkdir(parents=True)
    _copy(s.room_capture, root / "scans" / "scene 0001_00")  # a space: no folder name for scenes/<id>
    return root


def _sens(work: Path) -> Path:
    """A .sens file whose header claims a 100000-pixel-wide colour image."""
    import struct

    p = work / "scan.sens"
    with open(p, "wb") as f:
        f.write(struct.pack("<IQ", 4, 4) + b"test")
        f.write(struct.pack("<64f", *np.eye(4).ravel().tolist() * 4))
        f.write(struct.pack("<ii", 2, 1) + struct.pack("<4I", 100000, 480, 640, 480) + struct.pack("<f", 1000.0))
        f.write(struct.pack("<Q", 1))
    return p


def _link_out(work: Path, s: Samples) -> list:
    target = work / "elsewhere" / "target"
    target.mkdir(parents=True)
    (work / "link").symlink_to(target)
    return ["object", "--out", work / "link", "--views", "4", "--size", "16x16"]


CASES: list[Case] = [
    # -- files never run code
    Case(
        "fit --resume with a pickled payload in checkpoint.pt",
        "fit",
        lambda w, s: [
            _capture(w, s),
            "--out",
            _payload(_marked(w / "out", "fit") / "checkpoint.pt", w, "perfception-checkpoint").parent,
            *FIT,
            "--resume",
        ],
        2,
        r"checkpoint\.pt: holds pickled objects other than tensors",
    ),
    Case(
        "segment predict with a pickled payload in model.pt",
        "segment",
        lambda w, s: [
            "predict",
            _payload(w / "run" / "model.pt", w, "perfception-segmentation-model").parent,
            s.scene_file,
            "--out",
            w / "out",
        ],
        2,
        r"model\.pt: holds pickled objects",
    ),
    Case(
        "segment eval with a pickled payload in model.pt",
        "segment",
        lambda w, s: [
            "eval",
            _payload(w / "run" / "model.pt", w, "perfception-segmentation-model").parent,
            s.dataset,
            "--out",
            w / "m.json",
        ],
        2,
        r"model\.pt: holds pickled objects",
    ),
    Case(
        "segment train --resume with a pickled payload in checkpoint.pt",
        "segment",
        lambda w, s: [
            "train",
            _dataset(w, s),
            "--out",
            _payload(
                _marked(w / "run", "segment train") / "checkpoint.pt", w, "perfception-segmentation-checkpoint"
            ).parent,
            *"--steps 2 --resume --quiet".split(),
        ],
        2,
        r"checkpoint\.pt: holds pickled objects",
    ),
    Case(
        "classify predict with a pickled payload in model.pt",
        "classify",
        lambda w, s: [
            "predict",
            _payload(w / "run" / "model.pt", w, "perfception-classification-model").parent,
            s.scene_file,
            "--out",
            w / "p.json",
        ],
        2,
        r"model\.pt: holds pickled objects",
    ),
    Case(
        "classify eval with a pickled payload in model.pt",
        "classify",
        lambda w, s: [
            "eval",
            _payload(w / "run" / "model.pt", w, "perfception-classification-model").parent,
            s.dataset,
            "--out",
            w / "m.json",
        ],
        2,
        r"model\.pt: holds pickled objects",
    ),
    Case(
        "a model file that is not a torch file at all",
        "segment",
        lambda w, s: ["predict", _text(w / "run" / "model.pt", "hello"), s.scene_file, "--out", w / "out"],
        2,
        r"model\.pt: cannot be read as a trained model",
    ),
    # -- outputs never destroy what is not ours
    Case(
        "make_synthetic --out a folder of the user's files",
        "make_synthetic",
        lambda w, s: ["object", "--out", _user_folder(w), "--views", "4", "--size", "16x16"],
        2,
        r"thesis: holds files that perfception did not write",
    ),
    Case(
        "init_from_depth with --out the capture itself",
        "init_from_depth",
        lambda w, s: [(c := _copy(s.room_capture, w / "scan")), "--out", c, "--image-size", "native", "--quiet"],
        2,
        r"is the input as well as the output",
    ),
    Case(
        "init_from_depth with --out inside the capture",
        "init_from_depth",
        lambda w, s: [(c := _copy(s.room_capture, w / "scan")), "--out", c / "init", "--image-size", "native"],
        2,
        r"lies inside the input",
    ),
    Case(
        "fit with --out a folder that holds the capture",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w, *FIT],
        2,
        r"holds the input",
    ),
    Case(
        "fit with --out an existing file",
        "fit",
        lambda w, s: [_capture(w, s), "--out", _text(w / "notes.txt", "mine"), *FIT],
        2,
        r"notes\.txt: is a file, not a folder",
    ),
    Case(
        "make_synthetic --out . in a folder of the user's files",
        "make_synthetic",
        lambda w, s: [_user_folder(w) and "object", "--out", ".", "--views", "4", "--size", "16x16"],
        2,
        r"holds files that perfception did not write",
        cwd="thesis",
    ),
    Case(
        "make_synthetic --out . in an empty folder",
        "make_synthetic",
        lambda w, s: [(w / "empty").mkdir() or "object", "--out", ".", "--views", "4", "--size", "16x16"],
        2,
        r"is the current folder",
        cwd="empty",
    ),
    Case("make_synthetic --out a symbolic link: written where it points", "make_synthetic", _link_out, 0, r"wrote"),
    Case(
        "fit without --resume on a finished fit of other options",
        "fit",
        lambda w, s: [_capture(w, s), "--out", _copy(s.finished_fit, w / "fit"), *FIT, "--steps", "12"],
        2,
        r"config\.json: the finished fit in this folder was made with other options",
    ),
    Case(
        "fit without --resume on a finished fit of the same options",
        "fit",
        lambda w, s: [_capture(w, s), "--out", _copy(s.finished_fit, w / "fit"), *FIT],
        2,
        r"holds a finished fit of these options.*--resume",
    ),
    Case(
        "render --out a capture folder (its transforms.json)",
        "render",
        lambda w, s: [s.scene_file, "--out", _unmarked(_capture(w, s)), "--test-views"],
        2,
        r"capture: holds files that perfception did not write",
    ),
    Case(
        "render --out a capture that make_synthetic wrote",
        "render",
        lambda w, s: [s.scene_file, "--out", _capture(w, s), "--test-views"],
        2,
        r"capture: holds the output of perfception make-synthetic, which render may not write over",
    ),
    Case(
        "segment eval --out a file of the user's",
        "segment",
        lambda w, s: _on_run(w, "eval", s.dataset, _text(w / "thesis.json", "{}")),
        2,
        r"thesis\.json: is a file \(or folder\) that perfception did not write",
    ),
    Case(
        "classify predict --out a file of the user's",
        "classify",
        lambda w, s: _on_run(w, "predict", s.scene_file, _text(w / "top5.json", "[1]")),
        2,
        r"top5\.json: is a file \(or folder\) that perfception did not write",
    ),
    # -- input that must be refused: intrinsics
    Case(
        "a NaN focal length in one frame", "fit", _fit_with(_frame0("fl_x", float("nan"))), 2, r"focal length fx = nan"
    ),
    Case("an infinite focal length", "fit", _fit_with(_frame0("fl_x", float("inf"))), 2, r"focal length fx = inf"),
    Case("a negative focal length", "fit", _fit_with(_frame0("fl_x", -20.0)), 2, r"focal length fx = -20"),
    Case("a zero focal length", "fit", _fit_with(_frame0("fl_x", 0.0)), 2, r"focal length fx = 0"),
    Case("a principal point outside the image", "fit", _fit_with(_frame0("cx", 500.0)), 2, r"principal point cx"),
    Case("a field of view of zero", "fit", _fit_with(_field_of_view(0.0)), 2, r"camera_angle_x = 0\.0 is not a field"),
    # -- malformed transforms.json
    Case(
        "frames that are not objects", "fit", _fit_with(lambda m, c: m.update(frames=[1, 2, 3])), 2, r"frame 0 is int"
    ),
    Case(
        "a string transform_matrix",
        "fit",
        _fit_with(_frame0("transform_matrix", "identity")),
        2,
        r"transform_matrix is not a matrix of numbers",
    ),
    Case(
        "a transform_matrix of the wrong shape",
        "fit",
        _fit_with(_frame0("transform_matrix", [[1, 0], [0, 1]])),
        2,
        r"not 4x4",
    ),
    Case("w: 'abc'", "fit", _fit_with(_frame0("w", "abc")), 2, r"w is 'abc', not a number"),
    Case(
        "a 0-byte PNG",
        "fit",
        lambda w, s: [
            _capture(w, s, lambda m, c: (c / "images" / "r_0.png").write_bytes(b"")),
            "--out",
            w / "out",
            *FIT,
        ],
        2,
        r"r_0\.png: the (image|colour image) is empty \(0 bytes\)",
    ),
    Case(
        "an image path that leaves the capture (../)",
        "fit",
        _fit_with(_frame0("file_path", "../../etc/passwd")),
        2,
        r"leaves the capture folder",
    ),
    Case(
        "an absolute image path",
        "fit",
        _fit_with(_frame0("file_path", "/etc/hostname")),
        2,
        r"leaves the capture folder",
    ),
    Case(
        "a frame listed twice (a training view would be held out too)",
        "scene_info",
        lambda w, s: [_capture(w, s, lambda m, c: m["frames"].append(dict(m["frames"][0])))],
        0,
        r"listed again",
    ),
    # -- crafted scene files
    Case(
        "a scene file with a NaN in its world frame",
        "render",
        lambda w, s: [_scene_with(w, s, _nan_frame), "--out", w / "out", "--test-views"],
        2,
        r"holds non-finite numbers \(NaN or infinity\) in world_to_unit",
    ),
    Case(
        "a scene file claiming resolution 100000",
        "export",
        lambda w, s: [_scene_with(w, s, _huge_resolution), "--out", w / "out", "--what", "points"],
        2,
        r"100000\^3 grid .* needs about",
    ),
    Case(
        "a scene file whose array claims 4 TB (decompression bomb)",
        "render",
        lambda w, s: [_npz_bomb(w, s), "--out", w / "out", "--test-views"],
        2,
        r"scene\.npz's arrays needs about",
    ),
    Case(
        "a scene file that is truncated",
        "render",
        lambda w, s: [_truncated(w / "scene.npz", s.scene_file), "--out", w / "out", "--test-views"],
        2,
        r"cannot be read as a perfception Plenoxel scene file",
    ),
    Case(
        "a .sens whose header claims a 100000-pixel image",
        "scene_info",
        lambda w, s: [_sens(w)],
        2,
        r"header is corrupt",
    ),
    # -- crafted dataset files
    Case(
        "dataset.json naming an absolute scene id",
        "export",
        lambda w, s: [
            "--dataset",
            _dataset(w, s, lambda i: i["scenes"][0].update(id=str(w / "victim"), path=str(w / "victim"))),
            "--out",
            w / "out",
        ],
        2,
        r"dataset\.json: scene id .* is not a folder name",
    ),
    Case(
        "dataset.json pointing a scene outside the dataset",
        "export",
        lambda w, s: [
            "--dataset",
            _dataset(w, s, lambda i: i["scenes"][0].update(path="../../elsewhere")),
            "--out",
            w / "out",
        ],
        2,
        r"outside its scenes/toy folder",
    ),
    Case(
        "status.jsonl naming a scene id with a slash",
        "export",
        lambda w, s: [
            "--dataset",
            _dataset(w, s, status_line=json.dumps({"id": "../x", "state": "done"})),
            "--out",
            w / "out",
        ],
        2,
        r"status\.jsonl: line 2: scene id '\.\./x' is not a folder name",
    ),
    Case(
        "export --dataset with no finished scene",
        "export",
        lambda w, s: [
            "--dataset",
            _dataset(w, s, lambda i: i.update(scenes=[], excluded={"toy": {"state": "rejected", "reason": "low"}})),
            "--out",
            w / "out",
            "--quiet",
        ],
        0,
        r"wrote .*index\.html",
    ),
    Case(
        "a discovered ScanNet scan whose name is no folder name",
        "build_dataset",
        lambda w, s: ["--scannet", _scannet_root(w, s), "--out", w / "ds", "--list"],
        2,
        r"scene 0001_00: scene id 'scene 0001_00' is not a folder name",
    ),
    # -- sizes
    Case(
        "--grid-resolution 3000",
        "init_from_depth",
        lambda w, s: [s.room_capture, "--out", w / "out", "--grid-resolution", "3000", "--image-size", "native"],
        2,
        r"3000\^3 occupancy grid .* needs about [0-9.]+ GiB",
    ),
    Case(
        "--image-size 100000x100000 (depth init)",
        "init_from_depth",
        lambda w, s: [s.room_capture, "--out", w / "out", "--image-size", "100000x100000"],
        2,
        r"frames of 100000x100000 pixels needs about",
    ),
    Case(
        "--resolution 2000",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--resolution", "2000"],
        2,
        r"2000\^3 grid .* needs about",
    ),
    Case(
        "--image-size 100000x100000 (fit)",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--image-size", "100000x100000"],
        2,
        r"training images .* needs about",
    ),
    Case(
        "--batch-size 1e10",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--batch-size", "1e10"],
        2,
        r"--batch-size(/--optim\.batch-size)?: invalid int value",
    ),
    Case(
        "--batch-size 10000000000",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--batch-size", "10000000000"],
        2,
        r"batch of 10,000,000,000 rays needs about",
    ),
    # -- options out of range
    Case(
        "--min-psnr nan",
        "build_dataset",
        lambda w, s: [
            "--folders",
            _copy(s.object_capture, w / "caps" / "toy").parent,
            "--out",
            w / "ds",
            "--min-psnr",
            "nan",
        ],
        2,
        r"--min-psnr nan: is not a finite number",
    ),
    Case(
        "RAY_ADDRESS set without --address",
        "build_dataset",
        lambda w, s: [
            "--folders",
            _copy(s.object_capture, w / "caps" / "toy").parent,
            "--out",
            w / "ds",
            "--engine",
            "ray",
            "--quiet",
        ],
        2,
        r"RAY_ADDRESS is set \(127\.0\.0\.1:6379\) but no Ray address was given.*--address auto",
        env={"RAY_ADDRESS": "127.0.0.1:6379"},
    ),
]


# --- second round: shared folders, links, two writers, half-written outputs, sizes -----


def _released() -> None:
    """Outputs the case's own set-up claimed in this process are done with (so
    an in-process run sees them as a fresh process would)."""
    from perfception.run.output import release_all

    release_all(complete=True)


def _user_file(path: Path, text: str = "years of work") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _ours(folder: Path, program: str, files: dict | None = None, state: str = "complete") -> Path:
    """A folder marked as ``program``'s, recording ``files`` (name -> size of the file written there)."""
    from perfception.run import output

    folder.mkdir(parents=True, exist_ok=True)
    data = output.new_marker(program, files)
    data["state"] = state
    output.write_marker_data(folder, data)
    return folder


def _converted(w: Path, s: Samples) -> tuple[Path, Path]:
    """An svox2 grid of the sample scene, and a finished conversion of it into ``w/conv``."""
    from perfception.radiance.formats.foreign import read_foreign, write_scene_folder
    from perfception.radiance.formats.scene_file import load_scene
    from perfception.radiance.formats.svox2 import write_svox2

    grid = w / "grid.npz"
    write_svox2(load_scene(s.scene_file), grid)
    write_scene_folder(read_foreign(grid), w / "conv", "convert")
    _released()
    return grid, w / "conv"


def _convert_over_user_file(w: Path, s: Samples) -> list:
    grid, conv = _converted(w, s)
    _user_file(conv / "notes.txt")
    return [grid, "--out", conv]


def _first_test_name(s: Samples) -> str:
    from perfception.radiance.formats.scene_file import load_scene

    return "test_" + str(load_scene(s.scene_file).test_names[0]).replace("/", "_") + ".png"


def _rendered(w: Path, s: Samples) -> Path:
    from testkit.in_process import run_in_process

    run = run_in_process("render", [s.scene_file, "--out", w / "renders", "--test-views", "--quiet"], w)
    assert run.returncode == 0, run.stderr
    return w / "renders"


def _render_over_changed_file(w: Path, s: Samples) -> list:
    out = _rendered(w, s)
    _user_file(out / _first_test_name(s), "my own picture now")
    return [s.scene_file, "--out", out, "--test-views"]


def _render_into_linked_file(w: Path, s: Samples) -> list:
    out = _rendered(w, s)
    victim = _user_file(w / "thesis" / "figure.png")
    (out / _first_test_name(s)).unlink()
    (out / _first_test_name(s)).symlink_to(victim)
    return [s.scene_file, "--out", out, "--test-views"]


def _export_through_linked_strips(w: Path, s: Samples) -> list:
    fit = _copy(s.finished_fit, w / "fit")
    strips = sorted((fit / "renders").glob("*.png"))
    assert strips, "the sample fit writes render strips"
    mine = w / "thesis" / "figures"
    _user_file(mine / strips[0].name)
    out = _ours(w / "report", "export")
    (out / "strips").symlink_to(mine)
    return [fit / "scene.npz", "--out", out, "--what", "report"]


def _fit_into_linked_renders(w: Path, s: Samples) -> list:
    mine = w / "thesis" / "figures"
    _user_file(mine / "plot.png")
    out = _ours(w / "fit", "fit")
    (out / "renders").symlink_to(mine)
    return [_capture(w, s), "--out", out, *FIT]


def _fit_over_user_file_in_renders(w: Path, s: Samples) -> list:
    out = _ours(w / "fit", "fit")  # an earlier fit's folder, killed before it finished
    _user_file(out / "renders" / "my_notes.txt")
    return [_capture(w, s), "--out", out, *FIT]


def _synthetic_over_linked_images(w: Path, s: Samples) -> list:
    out = _ours(w / "object", "make-synthetic")
    mine = w / "thesis" / "figures"
    _user_file(mine / "r_0.png")
    (out / "images").symlink_to(mine)
    return ["object", "--out", out, "--views", "4", "--size", "16x16"]


def _six_scene_dataset(w: Path, s: Samples) -> Path:
    """The sample dataset with its scene six times, as two classes of three (the
    fewest a classifier's 80/10/10 split per class takes)."""
    ds = _dataset(w, s)
    index = json.loads((ds / "dataset.json").read_text())
    for k, sid in enumerate(("toy2", "toy3", "toy4", "toy5", "toy6")):
        shutil.copytree(ds / "scenes" / "toy", ds / "scenes" / sid)
        label = "thing" if k < 2 else "other"
        index["scenes"].append({**index["scenes"][0], "id": sid, "path": f"scenes/{sid}", "label": label})
    (ds / "dataset.json").write_text(json.dumps(index))
    return ds


def _ckpt_over_link(w: Path, s: Samples) -> list:
    out = _ours(w / "ckpt", "convert")
    victim = _user_file(w / "thesis" / "last.ckpt")
    (out / "last.ckpt").symlink_to(victim)
    return [s.scene_file, "--to", "perfception-ckpt", "--out", out]


_HOLDER = """
import sys, time
from pathlib import Path
from perfception.run.folder import claim
claim(sys.argv[1], sys.argv[2])
Path(sys.argv[3]).write_text("held")
time.sleep(float(sys.argv[4]))
"""


def _held(folder: Path, program: str, seconds: float = 120.0) -> Path:
    """``folder`` claimed by a live process of ``program`` (it exits by itself
    after ``seconds``; the case's ``after`` ends it sooner)."""
    ready = folder.parent / f".{folder.name}.held"
    proc = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(folder), program, str(ready), str(seconds)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    for _ in range(600):
        if ready.exists() or proc.poll() is not None:
            break
        import time

        time.sleep(0.05)
    if not ready.exists():
        raise RuntimeError(f"the holder did not start: {proc.stderr.read().decode() if proc.stderr else ''}")
    ready.unlink()
    _HOLDERS.append(proc)
    return folder


#: holder processes still running (ended after each case)
_HOLDERS: list = []


def end_holders() -> None:
    while _HOLDERS:
        proc = _HOLDERS.pop()
        proc.kill()
        proc.wait()


def _half_written(w: Path, s: Samples) -> Path:
    """A copy of the finished fit whose run was killed while it rewrote the folder."""
    fit = _copy(s.finished_fit, w / "fit")
    from perfception.run import output

    data = output.read_marker(fit)
    data["state"] = "writing"
    output.write_marker_data(fit, data)
    return fit


def _dataset_of_half_written_fit(w: Path, s: Samples) -> Path:
    """A folder of fits (a plain dataset), one of them killed while it was being rewritten."""
    ds = w / "fits"
    ds.mkdir()
    _half_written(ds, s)
    return ds


def _inflating_scene(w: Path, s: Samples) -> Path:
    """A scene file whose arrays are honest about their size but inflate a
    few hundred kilobytes into 400 MB (zeros deflate 1000:1)."""
    out = w / "scene.npz"
    with zipfile.ZipFile(s.scene_file) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            if info.filename == "density.npy":
                with dst.open("density.npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array_header_1_0(
                        f, {"descr": "<f4", "fortran_order": False, "shape": (100_000_000,)}
                    )
                    zeros = bytes(4_000_000)
                    for _ in range(100):
                        f.write(zeros)
            else:
                dst.writestr(info, src.read(info))
    return out


def _ply_claiming(w: Path, count: int) -> Path:
    p = w / "labels.ply"
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {count}\n"
        "property float x\nproperty float y\nproperty float z\nproperty ushort label\nend_header\n"
    )
    p.write_bytes(header.encode() + bytes(14 * 4))
    return p


def _fit_with_truncated_metrics(w: Path, s: Samples) -> Path:
    fit = _copy(s.finished_fit, w / "fit")
    _truncated(fit / "metrics.json", s.finished_fit / "metrics.json")
    return fit / "scene.npz"


def _resolution_as_array(arrays):
    arrays["resolution"] = np.array([16, 16])


def _manifest(w: Path, s: Samples, encoding: str, bom: bool = False) -> Path:
    cap = _copy(s.object_capture, w / "caps" / "toy")
    text = f"id,path,kind,label\ntoy,{cap},nerf,chaise longue – café\n"
    m = w / "manifest.csv"
    m.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode(encoding, errors="replace"))
    return m


def _transforms_encoded(encoding: str, bom: bool = False):
    def edit(meta, cap):
        meta["description"] = "prise de vue à la main"

    def build(w, s):
        cap = _capture(w, s, edit)
        text = (cap / "transforms.json").read_text()
        (cap / "transforms.json").write_bytes(
            (b"\xef\xbb\xbf" if bom else b"") + text.replace("\\u00e0", "à").encode(encoding)
        )
        return [cap]

    return build


ROUND_TWO: list[Case] = [
    # -- 1. a marker is not a licence to delete
    Case(
        "convert --out an earlier conversion holding a file of the user's",
        "convert",
        _convert_over_user_file,
        2,
        r"notes\.txt: was not written by perfception.*would delete it",
    ),
    Case(
        "init_from_depth --out an earlier init holding a file of the user's",
        "init_from_depth",
        lambda w, s: [
            s.room_capture,
            "--out",
            _ours(w / "init", "init-from-depth") if _user_file(w / "init" / "notes.txt") else None,
            "--image-size",
            "native",
            "--quiet",
        ],
        2,
        r"notes\.txt: was not written by perfception",
    ),
    Case(
        "make_synthetic --out an earlier output holding a file of the user's",
        "make_synthetic",
        lambda w, s: [
            "object",
            "--out",
            _ours(w / "obj", "make-synthetic") if _user_file(w / "obj" / "keep.md") else None,
            *"--views 4 --size 16x16".split(),
        ],
        2,
        r"keep\.md: was not written by perfception",
    ),
    Case(
        "fit into an unfinished fit folder whose renders/ holds a file of the user's",
        "fit",
        _fit_over_user_file_in_renders,
        2,
        r"my_notes\.txt: was not written by perfception",
    ),
    Case(
        "render over an output file the user has replaced",
        "render",
        _render_over_changed_file,
        2,
        r"has changed since perfception wrote it",
    ),
    # -- 2. never write through a link
    Case(
        "export whose strips/ links to a folder of the user's",
        "export",
        _export_through_linked_strips,
        2,
        r"strips: is a symbolic link to .* outside the output folder",
    ),
    Case(
        "render whose output file is a link to a file of the user's",
        "render",
        _render_into_linked_file,
        2,
        r"is a symbolic link \(to .*figure\.png\)",
    ),
    Case(
        "fit whose renders/ links to a folder of the user's",
        "fit",
        _fit_into_linked_renders,
        2,
        r"renders: is a symbolic link",
    ),
    Case(
        "make_synthetic over an output whose images/ links to the user's",
        "make_synthetic",
        _synthetic_over_linked_images,
        2,
        r"images: is a symbolic link",
    ),
    # -- 3. one writer per output folder
    Case(
        "fit --out a folder another fit is writing",
        "fit",
        lambda w, s: [_capture(w, s), "--out", _held(w / "fit", "fit"), *FIT, "--resume"],
        2,
        r"fit: is being written by perfception fit \(process \d+\)",
    ),
    Case(
        "render --out a folder another render is writing",
        "render",
        lambda w, s: [s.scene_file, "--out", _held(w / "r", "render"), "--test-views"],
        2,
        r"is being written by perfception render \(process \d+\)",
    ),
    Case(
        "export --out a folder another export is writing",
        "export",
        lambda w, s: [s.scene_file, "--out", _held(w / "e", "export"), "--what", "points"],
        2,
        r"is being written by perfception export \(process \d+\)",
    ),
    Case(
        "convert --out a folder another convert is writing",
        "convert",
        lambda w, s: [_converted(w, s)[0], "--out", _held(w / "c2", "convert")],
        2,
        r"is being written by perfception convert \(process \d+\)",
    ),
    Case(
        "init_from_depth --out a folder another init is writing",
        "init_from_depth",
        lambda w, s: [s.room_capture, "--out", _held(w / "i", "init-from-depth"), "--image-size", "native"],
        2,
        r"is being written by perfception init-from-depth \(process \d+\)",
    ),
    Case(
        "segment train --out a run another training is writing",
        "segment",
        lambda w, s: [
            "train",
            _dataset(w, s),
            "--out",
            _held(w / "run", "segment train"),
            "--steps",
            "2",
            "--quiet",
        ],
        2,
        r"is being written by perfception segment train \(process \d+\)",
    ),
    Case(
        "classify train --out a run another training is writing",
        "classify",
        lambda w, s: [
            "train",
            _six_scene_dataset(w, s),
            "--out",
            _held(w / "run", "classify train"),
            "--steps",
            "2",
            "--quiet",
        ],
        2,
        r"is being written by perfception classify train \(process \d+\)",
    ),
    Case(
        "make_synthetic --out a folder another make_synthetic is writing",
        "make_synthetic",
        lambda w, s: ["object", "--out", _held(w / "o", "make-synthetic"), "--views", "4", "--size", "16x16"],
        2,
        r"is being written by perfception make-synthetic \(process \d+\)",
    ),
    Case(
        "segment predict --out a folder another predict is writing",
        "segment",
        lambda w, s: _on_run(w, "predict", s.scene_file, _held(w / "p", "segment predict")),
        2,
        r"is being written by perfception segment predict \(process \d+\)",
    ),
    Case(
        "convert --to perfception-ckpt over an output holding a link",
        "convert",
        _ckpt_over_link,
        2,
        r"is a symbolic link",
    ),
    # -- 4. a killed rewrite must not look finished
    Case(
        "export of a scene whose fit was killed mid-rewrite",
        "export",
        lambda w, s: [_half_written(w, s) / "scene.npz", "--out", w / "out", "--what", "points"],
        2,
        r"scene\.npz: is in a folder that perfception fit left half-written",
    ),
    Case(
        "render of a scene whose fit was killed mid-rewrite",
        "render",
        lambda w, s: [_half_written(w, s) / "scene.npz", "--out", w / "out", "--test-views"],
        2,
        r"left half-written.*run fit again",
    ),
    Case(
        "segment train on a folder of fits, one killed mid-rewrite",
        "segment",
        lambda w, s: ["train", _dataset_of_half_written_fit(w, s), "--out", w / "run", "--steps", "2", "--quiet"],
        2,
        r"fit/scene\.npz: is in a folder that perfception fit left half-written",
    ),
    Case(
        "classify train on a folder of fits, one killed mid-rewrite",
        "classify",
        lambda w, s: ["train", _dataset_of_half_written_fit(w, s), "--out", w / "run", "--steps", "2", "--quiet"],
        2,
        r"left half-written",
    ),
    # -- 5. sizes from input, checked before allocating
    Case(
        "a scene file whose honest arrays inflate 400 MB from a few hundred KB",
        "render",
        lambda w, s: [_inflating_scene(w, s), "--out", w / "out", "--test-views"],
        2,
        r"inflate .* a decompression bomb.*needs about",
    ),
    Case(
        "render --scale 10000",
        "render",
        lambda w, s: [s.scene_file, "--out", w / "out", "--test-views", "--scale", "10000"],
        2,
        r"--scale 10000 makes .*-pixel images",
    ),
    Case(
        "render --orbit 1000000000",
        "render",
        lambda w, s: [s.scene_file, "--out", w / "out", "--orbit", "1000000000"],
        2,
        r"--orbit: 1,000,000,000 is more than the 100,000",
    ),
    Case(
        "a PLY header claiming 10^12 vertices",
        "segment",
        lambda w, s: ["label", s.scene_file, _ply_claiming(w, 10**12), "--out", w / "labels.npz"],
        2,
        r"labels\.ply: its header claims 1,000,000,000,000 vertex rows.*needs? .*memory",
    ),
    # -- 6. one reader for every structured file
    Case(
        "a scene file whose resolution is an array",
        "render",
        lambda w, s: [_scene_with(w, s, _resolution_as_array), "--out", w / "out", "--test-views"],
        2,
        r"'resolution' is a int64 array of shape \(2,\), not one int",
    ),
    Case(
        "a truncated metrics.json beside the scene",
        "export",
        lambda w, s: [_fit_with_truncated_metrics(w, s), "--out", w / "out", "--what", "report"],
        2,
        r"metrics\.json: the fit's metrics is not valid JSON \(.* line \d+, column \d+\)",
    ),
    Case(
        "a manifest saved as cp1252",
        "build_dataset",
        lambda w, s: ["--manifest", _manifest(w, s, "cp1252"), "--out", w / "ds", "--list"],
        2,
        r"manifest\.csv: the manifest is not UTF-8 text \(byte 0x96 on line 2",
    ),
    Case(
        "a manifest in UTF-8 with a byte-order mark",
        "build_dataset",
        lambda w, s: ["--manifest", _manifest(w, s, "utf-8", bom=True), "--out", w / "ds", "--list"],
        0,
        r"toy",
    ),
    Case(
        "a transforms.json in UTF-8 with a byte-order mark",
        "scene_info",
        _transforms_encoded("utf-8", bom=True),
        0,
        r"frames",
    ),
    Case(
        "a transforms.json saved as Latin-1",
        "scene_info",
        _transforms_encoded("latin-1"),
        2,
        r"transforms\.json: the transforms file is not UTF-8 text",
    ),
    Case(
        "a fit under a 64 KB file-size limit (ulimit -f)",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT],
        1,
        r"larger than this process may write \(a file-size limit of 65,536 bytes",
        file_size_limit=65536,
    ),
    # -- 7. every count and scale option is bounded
    Case(
        "render --orbit -3",
        "render",
        lambda w, s: [s.scene_file, "--out", w / "out", "--orbit", "-3"],
        2,
        r"--orbit: -3 must be at least 1",
    ),
    Case(
        "render --orbit 0",
        "render",
        lambda w, s: [s.scene_file, "--out", w / "out", "--orbit", "0"],
        2,
        r"--orbit: 0 must be at least 1",
    ),
    Case(
        "render --random-poses 0",
        "render",
        lambda w, s: [s.scene_file, "--out", w / "out", "--random-poses", "0"],
        2,
        r"--random-poses: 0 must be at least 1",
    ),
    Case(
        "fit --steps -5 (a preset's schedules are scaled by it)",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--steps", "-5"],
        2,
        r"--steps -5: must be positive",
    ),
    Case(
        "make_synthetic object --views 0",
        "make_synthetic",
        lambda w, s: ["object", "--out", w / "o", "--views", "0"],
        2,
        r"--views: 0 must be at least 1",
    ),
    Case(
        "segment label --max-distance -1",
        "segment",
        lambda w, s: ["label", s.scene_file, _ply_claiming(w, 1), "--max-distance", "-1"],
        2,
        r"--max-distance: -1 must lie in",
    ),
]

CASES += ROUND_TWO


def _on_run(w: Path, command: str, what: Path, out) -> list:
    """``command`` (eval, predict) with a run folder whose model file is not
    a model (never read: ``--out`` is refused first)."""
    return [command, _text(w / "run" / "model.pt", "x").parent, what, "--out", out]


def _text(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _truncated(path: Path, src: Path) -> Path:
    path.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    return path


# --- running a case ------------------------------------------------------------------


@dataclass
class Outcome:
    """How a run ended and what it left."""

    exit_code: int
    stdout: str
    stderr: str
    traceback: bool
    payload_ran: bool
    changed: list
    #: the run's peak resident memory in bytes (a separate process's; None in-process)
    peak_bytes: int | None = None

    def problems(self, case: Case) -> list[str]:
        """Why the run was not clean (empty when it was)."""
        out = []
        if self.traceback:
            out.append("a traceback")
        if self.payload_ran:
            out.append("the pickled payload ran")
        if self.changed:
            out.append(f"changed {', '.join(self.changed[:3])}")
        if self.exit_code != case.exit_code:
            out.append(f"exit {self.exit_code}, not {case.exit_code}")
        if case.exit_code == 0:
            if not re.search(case.message, self.stdout + self.stderr):
                out.append(f"printed no {case.message!r}")
        else:
            errors = [ln for ln in self.stderr.splitlines() if "error:" in ln]
            if len(errors) != 1 or not re.search(case.message, errors[0]):
                out.append(f"error lines {errors!r} do not match {case.message!r}")
        return out


def snapshot(work: Path) -> dict:
    """Every file and link under ``work`` (links not followed), with a digest."""
    files = {}
    for p in sorted(work.rglob("*")):
        if p.is_symlink():
            files[str(p)] = "link:" + os.readlink(p)
        elif p.is_file():
            files[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return files


def _out_of(argv: list, work: Path, cwd: Path) -> Path | None:
    if "--out" not in argv:
        return None
    out = Path(str(argv[argv.index("--out") + 1]))
    return (cwd / out).resolve() if not out.is_absolute() else out.resolve()


def changed_files(before: dict, after: dict, out: Path | None) -> list[str]:
    """Files that changed or went: anywhere outside ``out``; inside it, only
    files that were there before (a refused run may leave its claim behind)."""
    gone_or_changed = [k for k, v in before.items() if after.get(k) != v]
    new_outside = [k for k in after if k not in before and (out is None or not Path(k).resolve().is_relative_to(out))]
    from perfception.run.output import LOCK

    # the lock file names whichever program holds the folder now: ours, and rewritten by design
    return [k for k in gone_or_changed + new_outside if Path(k).name not in (PAYLOAD, LOCK)]


def run_case(case: Case, samples: Samples, work: Path, in_process: bool = True) -> Outcome:
    """Build the case in ``work`` (empty) and run it; see :class:`Outcome`."""
    work.mkdir(parents=True, exist_ok=True)
    argv = [str(a) for a in case.build(work, samples)]
    cwd = work / case.cwd if case.cwd else work
    out = _out_of(argv, work, cwd)
    before = snapshot(work)
    run = _in_process if in_process else _subprocess
    try:
        code, stdout, stderr, tb, peak = run(case, argv, cwd)
    finally:
        end_holders()
    after = snapshot(work)
    return Outcome(code, stdout, stderr, tb, (work / PAYLOAD).exists(), changed_files(before, after, out), peak)


def _in_process(case: Case, argv: list, cwd: Path):
    import resource

    from testkit.in_process import run_in_process

    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    if case.file_size_limit is not None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (case.file_size_limit, old[1]))
    try:
        run = run_in_process(case.program, argv, cwd, case.env)
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
    return run.returncode, run.stdout, run.stderr, run.traceback, None


def _subprocess(case: Case, argv: list, cwd: Path):
    import resource

    env = {**os.environ, **case.env}

    def limit():
        if case.file_size_limit is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (case.file_size_limit, resource.RLIM_INFINITY))

    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(
            app_command(case.program, *argv),
            stdout=out,
            stderr=err,
            text=True,
            cwd=cwd,
            env=env,
            preexec_fn=limit,
        )
        import threading

        timer = threading.Timer(600, proc.kill)  # a hung case ends as a crash, not a hung bench
        timer.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)  # the child's own peak memory, not the largest child's so far
        finally:
            timer.cancel()
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    code = proc.returncode if proc.returncode >= 0 else 128 - proc.returncode
    tb = "Traceback (most recent call last)" in stderr or code in (134, 139)
    return code, stdout, stderr, tb, usage.ru_maxrss * 1024
