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
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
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
    from perfception.radiance.config import preset
    from perfception.radiance.fit_job import run_fit

    obj = generate_object(root / "object", ObjectConfig(seed=2), views=8, width=24, height=24)
    room = generate_room(root / "room", RoomConfig(seed=3, furniture=2), frames=6, width=32, height=24)
    cfg = preset("quick", steps=10, resolution=16, batch_size=256, holdout="every:4")
    run_fit(open_scene(obj), root / "fit", cfg, show_progress=False)
    dataset = root / "dataset"
    (dataset / "scenes" / "toy").mkdir(parents=True)
    shutil.copy2(root / "fit" / "scene.npz", dataset / "scenes" / "toy" / "scene.npz")
    n = np.load(root / "fit" / "scene.npz")["voxel_index"].shape[0]
    labels = np.random.default_rng(0).integers(0, 3, n)
    write_voxel_labels(dataset / "scenes" / "toy" / "labels.npz", labels, np.zeros(n, np.float32), SCANNET20_NAMES, 1.0, "test")  # fmt: skip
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
    """

    name: str
    program: str
    build: Callable[[Path, Samples], list]
    exit_code: int
    message: str
    cwd: str = ""
    env: dict = field(default_factory=dict)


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
        ],  # noqa: E501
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
        ],  # noqa: E501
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
        ],  # noqa: E501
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
            "--iterations",
            "2",
            "--resume",
            "--quiet",
        ],  # noqa: E501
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
        ],  # noqa: E501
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
        ],  # noqa: E501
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
        lambda w, s: [
            "eval",
            _text(w / "run" / "model.pt", "x").parent,
            s.dataset,
            "--out",
            _text(w / "thesis.json", "{}"),
        ],  # noqa: E501
        2,
        r"thesis\.json: is a file \(or folder\) that perfception did not write",
    ),
    Case(
        "classify predict --out a file of the user's",
        "classify",
        lambda w, s: [
            "predict",
            _text(w / "run" / "model.pt", "x").parent,
            s.scene_file,
            "--out",
            _text(w / "top5.json", "[1]"),
        ],  # noqa: E501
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
    ),  # noqa: E501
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
    ),  # noqa: E501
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
        ],  # noqa: E501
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
        ],  # noqa: E501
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
        ],  # noqa: E501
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
        ],  # noqa: E501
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
    ),  # noqa: E501
    Case(
        "--image-size 100000x100000 (fit)",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--image-size", "100000x100000"],
        2,
        r"training images .* needs about",
    ),  # noqa: E501
    Case(
        "--batch-size 1e10",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--batch-size", "1e10"],
        2,
        r"--batch-size: invalid int value",
    ),  # noqa: E501
    Case(
        "--batch-size 10000000000",
        "fit",
        lambda w, s: [_capture(w, s), "--out", w / "out", *FIT, "--batch-size", "10000000000"],
        2,
        r"batch of 10,000,000,000 rays needs about",
    ),  # noqa: E501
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
        ],  # noqa: E501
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
        ],  # noqa: E501
        2,
        r"RAY_ADDRESS is set \(127\.0\.0\.1:6379\) but no Ray address was given.*--address auto",
        env={"RAY_ADDRESS": "127.0.0.1:6379"},
    ),
]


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
    return [k for k in gone_or_changed + new_outside if Path(k).name != PAYLOAD]


def run_case(case: Case, samples: Samples, work: Path, in_process: bool = True) -> Outcome:
    """Build the case in ``work`` (empty) and run it; see :class:`Outcome`."""
    work.mkdir(parents=True, exist_ok=True)
    argv = [str(a) for a in case.build(work, samples)]
    cwd = work / case.cwd if case.cwd else work
    out = _out_of(argv, work, cwd)
    before = snapshot(work)
    run = _in_process if in_process else _subprocess
    code, stdout, stderr, tb = run(case, argv, cwd)
    after = snapshot(work)
    return Outcome(code, stdout, stderr, tb, (work / PAYLOAD).exists(), changed_files(before, after, out))


def _in_process(case: Case, argv: list, cwd: Path):
    from tests.in_process import run_in_process

    run = run_in_process(case.program, argv, cwd, case.env)
    return run.returncode, run.stdout, run.stderr, run.traceback


def _subprocess(case: Case, argv: list, cwd: Path):
    env = {**os.environ, **case.env}
    proc = subprocess.run(
        [sys.executable, str(REPO / "apps" / f"{case.program}.py"), *argv],
        capture_output=True, text=True, cwd=cwd, env=env, timeout=600,
    )  # fmt: skip
    code = proc.returncode if proc.returncode >= 0 else 128 - proc.returncode
    tb = "Traceback (most recent call last)" in proc.stderr or code in (134, 139)
    return code, proc.stdout, proc.stderr, tb
