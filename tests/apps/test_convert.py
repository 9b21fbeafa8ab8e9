"""apps/convert.py both ways, and the released PeRFception datasets opened
by the training programs (converted into a cache, never in place)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from perfception.dataset.index import open_dataset
from perfception.geometry.normalization import Normalization
from perfception.geometry.ply import read_ply
from perfception.radiance.formats.perfception_release import write_perfception_checkpoint
from perfception.radiance.formats.scene_file import SceneFile, load_scene, save_scene
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from tests.conftest import run_app


def _strip_ours(ckpt):
    """The checkpoint as the authors' tools write it: no perfception_* keys."""
    raw = torch.load(ckpt, weights_only=False)
    torch.save({k: v for k, v in raw.items() if not k.startswith("perfception_")}, ckpt)


def _scene_on_points(points: np.ndarray, r: int = 40, seed: int = 0) -> SceneFile:
    """A scene whose voxels are those holding ``points`` (world metres): what
    a fit of the surface they sample would occupy."""
    norm = Normalization.fit(points, 0.1)
    g = norm.world_to_grid(r)
    idx = np.unique(np.floor(points @ g[:3, :3].T + g[:3, 3] + 0.5).astype(np.int64), axis=0)
    idx = idx[np.all((idx >= 0) & (idx < r), axis=1)]
    gen = torch.Generator().manual_seed(seed)
    grid = PlenoxelGrid.from_coords(
        r, idx, norm, dens=torch.full((len(idx),), 30.0), sh=torch.randn(len(idx), 27, generator=gen) * 0.3
    )
    return SceneFile(grid, {"type": "constant", "color": [1.0, 1.0, 1.0]})


@pytest.fixture(scope="module")
def room_release(room_scene, tmp_path_factory):
    """A PeRFception-ScanNet-style release of the generated room (data.ckpt,
    args.txt, trans_info.npz, in a chunk folder) and a ScanNet root holding
    its label mesh."""
    root = tmp_path_factory.mktemp("release")
    ply = next(room_scene.glob("*_vh_clean_2.labels.ply"))
    scene = _scene_on_points(read_ply(ply).points)
    folder = root / "PeRFception-ScanNet" / "chunk_0" / "plenoxel_scannet_scene0000_00"
    folder.mkdir(parents=True)
    _strip_ours(write_perfception_checkpoint(scene, folder, "scannet"))
    scans = root / "scannet" / "scans" / "scene0000_00"
    scans.mkdir(parents=True)
    shutil.copy(ply, scans / "scene0000_00_vh_clean_2.labels.ply")
    return root / "PeRFception-ScanNet", root / "scannet", scene, ply


def _listing(root):
    return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


@pytest.mark.slow
def test_segment_trains_on_a_released_scannet_dataset_with_the_scannet_meshes(room_release, tmp_path):
    release, scannet, scene, _ = room_release
    before = _listing(release)
    cache = tmp_path / "cache"
    ds = open_dataset(release, scannet=scannet, cache=cache)
    assert [s.id for s in ds.scenes] == ["scene0000_00"] and ds.scenes[0].kind == "scannet"
    assert not cache.exists()  # nothing converted until a scene file is read
    run = tmp_path / "run"
    out = run_app(
        "segment.py",
        "train",
        release,
        "--scannet",
        scannet,
        "--cache",
        cache,
        "--out",
        run,
        *"--steps 2 --batch-size 1 --split all --quiet".split(),
        check=True,
    )
    assert "1 scenes of the all split" in out.stdout and (run / "model.pt").is_file()
    assert _listing(release) == before  # never written in place
    converted = next(cache.glob("releases/*/scene0000_00"))
    back = load_scene(converted / "scene.npz")
    # the scan's own world frame came back through trans_info.npz alone
    assert np.allclose(back.grid.normalization.world_to_unit, scene.grid.normalization.world_to_unit, atol=1e-9)
    labels = np.load(converted / "labels.npz")["labels"]
    assert len(labels) == back.grid.num_voxels and (labels != 255).mean() > 0.5
    stamp = (converted / "scene.npz").stat().st_mtime_ns
    every = "--split all --allow-training-scenes --quiet".split()
    run_app("segment.py", "eval", run, release, "--scannet", scannet, "--cache", cache, *every, check=True)
    assert (converted / "scene.npz").stat().st_mtime_ns == stamp  # converted once, reused


@pytest.mark.slow  # converts, labels and trains (about 60 s)
def test_convert_reads_svox2_and_release_scenes_that_segment_then_labels_and_trains_on(room_release, tmp_path):
    release, _, scene, ply = room_release
    scenes = tmp_path / "converted"
    save_scene(tmp_path / "scene.npz", scene)
    run_app("convert.py", tmp_path / "scene.npz", "--to", "svox2", "--out", tmp_path / "grid.npz", check=True)
    out = run_app("convert.py", tmp_path / "grid.npz", "--out", scenes / "from_svox2", check=True)
    assert out.stdout.startswith("svox2 -> ")
    out = run_app("convert.py", next(release.rglob("plenoxel_scannet_*")), "--out", scenes / "from_ckpt", check=True)
    assert out.stdout.startswith("perfception-ckpt -> ")
    for name in ("from_svox2", "from_ckpt"):
        src = json.loads((scenes / name / "source.json").read_text())
        assert src["voxels"] == scene.grid.num_voxels
        run_app("segment.py", "label", scenes / name / "scene.npz", ply, check=True)
    flags = "--steps 2 --batch-size 2 --split all --quiet".split()
    run_app("segment.py", "train", scenes, "--out", tmp_path / "run", *flags, check=True)
    # a scene that came without cameras renders on a ring about its cube
    run_app(
        "render.py",
        scenes / "from_svox2" / "scene.npz",
        "--out",
        tmp_path / "orbit",
        "--orbit",
        "2",
        "--quiet",
        check=True,
    )
    assert len(list((tmp_path / "orbit").glob("orbit_*.png"))) == 2
    # and the converted scene renders with our renderer, unchanged by the trip through svox2
    a, b = load_scene(scenes / "from_svox2" / "scene.npz").grid, load_scene(tmp_path / "scene.npz").grid
    assert torch.equal(a.coords, b.coords) and torch.allclose(a.density, b.density, atol=1e-4)
    # an output that is not ours is never replaced
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    proc = run_app("convert.py", tmp_path / "grid.npz", "--out", tmp_path / "mine")
    assert proc.returncode == 2 and "mine" in proc.stderr and (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_convert_names_what_it_cannot_read(tmp_path):
    np.savez(tmp_path / "other.npz", weights=np.zeros(3))
    proc = run_app("convert.py", tmp_path / "other.npz", "--out", tmp_path / "o")
    assert proc.returncode == 2 and "other.npz" in proc.stderr and "none of the known layouts" in proc.stderr
    (tmp_path / "empty").mkdir()
    proc = run_app("convert.py", tmp_path / "empty", "--out", tmp_path / "o")
    assert proc.returncode == 2 and "no last.ckpt / data.ckpt" in proc.stderr
    assert not (tmp_path / "o").exists()


def _label_info(folder, n: int = 12, size: int = 24) -> None:
    """The capture's cameras as the authors' loader saves them in ``label_info.npz``:
    a ring at 2.5 looking at the object (OpenCV camera-to-world, the unit frame: T = I, sscale = 1)."""
    from perfception.geometry.conventions import look_at

    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    extr = np.stack([look_at(np.array([2.5 * np.cos(t), 2.5 * np.sin(t), 0.8]), np.zeros(3)) for t in a])
    f = 1.2 * size
    K = np.tile(np.array([[f, 0, size / 2, 0], [0, f, size / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), (n, 1, 1))
    np.savez(
        folder / "label_info.npz",
        T=np.eye(4),
        sscale=1.0,
        extrinsics=extr,
        intrinsics=K,
        image_sizes=np.tile([size, size], (n, 1)),
    )


def _object_release(root, shapes: dict, cameras: bool = False) -> None:
    """A PeRFception-CO3D-style release: one plenoxel_co3d_<sequence> per
    scene (last.ckpt + config.gin) and the authors' co3d_list.json; with
    ``cameras``, each scene's capture cameras in its ``label_info.npz``."""
    table = {}
    for k, (category, fn) in enumerate(shapes.items()):
        for i in range(3):
            seq = f"{100 + k}_{i}_7"
            c = np.stack(np.meshgrid(*[np.arange(16)] * 3, indexing="ij"), -1).reshape(-1, 3)
            u = (c + 0.5) / 16 * 2 - 1 + 0.05 * i
            keep = fn(u)
            gen = torch.Generator().manual_seed(k * 10 + i)
            grid = PlenoxelGrid.from_coords(
                16,
                c[keep],
                Normalization(np.zeros(3), 1.0),
                dens=torch.full((int(keep.sum()),), 40.0),
                sh=torch.randn(int(keep.sum()), 27, generator=gen) * 0.2,
            )
            folder = root / f"plenoxel_co3d_{seq}"
            folder.mkdir(parents=True)
            _strip_ours(write_perfception_checkpoint(SceneFile(grid, {"type": "constant", "color": [1.0] * 3}), folder))
            if cameras:
                _label_info(folder)
            table[seq] = category
    (root / "co3d_list.json").write_text(json.dumps(table))


def test_classify_trains_on_a_released_co3d_dataset_with_its_categories(tmp_path):
    release = tmp_path / "PeRFception-CO3D"
    _object_release(
        release,
        {
            "ball": lambda u: np.linalg.norm(u, axis=1) < 0.6,
            "box": lambda u: np.abs(u).max(1) < 0.5,
            "rod": lambda u: (np.abs(u[:, :2]).max(1) < 0.2) & (np.abs(u[:, 2]) < 0.8),
        },
    )
    before = _listing(release)
    ds = open_dataset(release, cache=tmp_path / "cache")
    assert ds.class_names == ("ball", "box", "rod") and len(ds) == 9 and {s.kind for s in ds.scenes} == {"co3d"}
    run = tmp_path / "run"
    flags = "--task 3d --steps 3 --batch-size 3 --quiet".split()
    run_app("classify.py", "train", release, "--cache", tmp_path / "cache", "--out", run, *flags, check=True)
    m = json.loads((run / "metrics.json").read_text())
    assert m["count"] == 3 and set(m["per_class"]) == {"ball", "box", "rod"}
    assert _listing(release) == before  # the splits and the conversions went to the cache
    # converted lazily: the train and test scenes, not the val split's, which nothing read
    assert len(list((tmp_path / "cache").glob("releases/*/*/scene.npz"))) == 6
    assert next((tmp_path / "cache").glob("releases/*/splits.json")).is_file()


@pytest.mark.slow  # 9 scenes rendered twice over, and a 2D training
def test_prepare_renders_a_releases_random_poses_into_the_cache_once_and_2d_trains_on_them(tmp_path):
    release = tmp_path / "PeRFception-CO3D"
    _object_release(
        release,
        {"ball": lambda u: np.linalg.norm(u, axis=1) < 0.6, "box": lambda u: np.abs(u).max(1) < 0.5},
        cameras=True,
    )
    before = _listing(release)
    cache = tmp_path / "cache"
    prep = ["classify.py", "prepare", release, "--cache", cache, "--views", "4", "--longest-side", "16", "--quiet"]
    proc = run_app(*prep, "--workers", "2", check=True)
    assert "6 scene(s) rendered (24 views)" in proc.stdout and "0 rendered before" in proc.stdout
    poses = sorted(cache.glob("releases/*/*/poses"))
    assert len(poses) == 6 and _listing(release) == before  # into the cache, never the release
    for p in poses:
        assert sorted(f.name for f in p.glob("random_0000*.png")) == [
            "random_0000.png",
            "random_0000_bg.png",
            "random_0000_fg.png",
            "random_0000_mask.png",
        ]
        frames = json.loads((p / "transforms.json").read_text())["frames"]
        assert len(frames) == 4
        # between the capture's cameras (a ring of radius 2.5 at height 0.8), not the cube's ring
        centres = np.array([f["transform_matrix"] for f in frames])[:, :3, 3]
        assert np.allclose(np.linalg.norm(centres, axis=1), np.hypot(2.5, 0.8), rtol=0.1)
    first = {p: p.stat().st_mtime_ns for p in cache.glob("releases/*/*/poses/random_0000.png")}
    shutil.rmtree(poses[0])  # as a run killed before that scene: run again, only it is rendered
    proc = run_app(*prep, check=True)
    assert "1 scene(s) rendered (4 views)" in proc.stdout and "5 rendered before" in proc.stdout
    again = {p: p.stat().st_mtime_ns for p in cache.glob("releases/*/*/poses/random_0000.png")}
    assert {p for p in first if first[p] != again.get(p)} == {poses[0] / "random_0000.png"}
    run = tmp_path / "run"
    flags = "--task 2d --image-size 16 --steps 2 --batch-size 4 --quiet".split()
    run_app("classify.py", "train", release, "--cache", cache, "--out", run, *flags, check=True)
    m = json.loads((run / "metrics.json").read_text())
    assert m["source"] == "renders" and m["count"] == 2 * 4  # the val split's 2 scenes, 4 views each


def test_prepare_refuses_a_release_scene_without_cameras_naming_it(tmp_path):
    release = tmp_path / "rel"
    _object_release(release, {"ball": lambda u: np.linalg.norm(u, axis=1) < 0.6})
    proc = run_app("classify.py", "prepare", release, "--cache", tmp_path / "cache", "--views", "2", "--quiet")
    assert proc.returncode == 3, proc.stderr
    assert "0 scene(s) rendered" in proc.stdout and "plenoxel_co3d_100_0_7" not in proc.stdout
    assert "100_0_7: " in proc.stdout and "records 0 training camera(s)" in proc.stdout
    assert not list((tmp_path / "cache").glob("releases/*/*/poses"))


def test_a_cache_inside_the_release_is_refused(tmp_path):
    release = tmp_path / "rel"
    _object_release(release, {"ball": lambda u: np.linalg.norm(u, axis=1) < 0.6})
    proc = run_app("classify.py", "train", release, "--cache", release / "cache", "--out", tmp_path / "run")
    assert proc.returncode == 2 and "inside the release it would cache" in proc.stderr


def test_convert_reads_a_svox2_box_writes_it_back_and_refuses_it_as_a_release(tmp_path):
    """svox2's per-axis radius through the program: read as a box, written
    back with its radius, and refused by --to perfception-ckpt in one line."""
    from testkit.svox2_oracle import BOX_RADIUS, import_svox2, svox2_grid

    svox2_grid(import_svox2(), 9, radius=BOX_RADIUS).save(str(tmp_path / "box.npz"))
    run_app("convert.py", tmp_path / "box.npz", "--out", tmp_path / "scene", check=True)
    scene = load_scene(tmp_path / "scene" / "scene.npz")
    np.testing.assert_allclose(scene.grid.normalization.radii, BOX_RADIUS, rtol=1e-6)
    scene_file = tmp_path / "scene" / "scene.npz"
    run_app("convert.py", scene_file, "--to", "svox2", "--out", tmp_path / "back.npz", check=True)
    np.testing.assert_allclose(np.load(tmp_path / "back.npz")["radius"], BOX_RADIUS, rtol=1e-6)
    proc = run_app("convert.py", scene_file, "--to", "perfception-ckpt", "--out", tmp_path / "ckpt")
    assert proc.returncode == 2 and "box grid" in proc.stderr and "--to svox2" in proc.stderr
    assert proc.stderr.count("\n") <= 2 and "Traceback" not in proc.stderr
