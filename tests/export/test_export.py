"""Exports of a generated sphere scene: each file parses back, views are drawn, the report runs in a real browser."""

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest
import torch

from perfception.export import ExportConfig, export_scene
from perfception.export.geometry import extract_mesh
from perfception.geometry.labels import write_voxel_labels
from perfception.geometry.normalization import Normalization
from perfception.geometry.synthetic import sphere_cameras
from perfception.radiance.formats.scene_file import SceneFile, load_scene, save_scene
from perfception.radiance.grid.plenoxel_grid import PlenoxelGrid
from perfception.radiance.render.background import Background

from ..conftest import run_app

R = 32


def sphere_grid() -> PlenoxelGrid:
    """A ball of radius 0.6 (density 50 inside, a thin shell of 2 around it): red top, blue bottom."""
    g = np.stack(np.meshgrid(*[np.arange(R)] * 3, indexing="ij"), -1).reshape(-1, 3)
    p = (g + 0.5) / R * 2 - 1
    r = np.linalg.norm(p, axis=1)
    keep = r < 0.75
    dens = np.where(r[keep] < 0.6, 50.0, 2.0)
    sh = np.zeros((keep.sum(), 27), np.float32)
    top = p[keep][:, 2] > 0
    sh[top, 0], sh[~top, 18] = 1.5, 1.5  # DC of red / blue
    return PlenoxelGrid.from_coords(
        R, g[keep], Normalization(np.zeros(3), 1.0), dens=torch.tensor(dens), sh=torch.tensor(sh)
    )


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sphere") / "fit"
    folder.mkdir()
    grid = sphere_grid()
    cams = sphere_cameras(8, 64, 48, radius=3.0)
    bg = Background.empty(2, 4)
    bg.color[0, :, :, 0] = 1.0
    scene = SceneFile(
        grid,
        {"type": "model"},
        cams,
        cams[:2],
        [str(i) for i in range(8)],
        ["0", "1"],
        {},
        {"psnr_mean": 30.0, "per_view": [{"name": "0", "psnr": 29.0}, {"name": "1", "psnr": 31.0}]},
        bg,
    )
    save_scene(folder / "scene.npz", scene)
    z = grid.coords.numpy()[:, 2]
    labels = np.where(z >= R // 2, 1, 5).astype(np.int64)  # two ScanNet-20 classes, top and bottom
    write_voxel_labels(
        folder / "labels.npz", labels, np.zeros(len(labels), np.float32), [str(i) for i in range(20)], 1.0, "test"
    )
    return folder / "scene.npz"


@pytest.fixture(scope="module")
def exported(scene_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    cfg = ExportConfig(frames=6, turntable_side=48, view_size=(96, 72), views_per_kind=2)
    res = export_scene(scene_file, out, cfg, labels=scene_file.with_name("labels.npz"), show_progress=False)
    return out, res


def test_points_parse_back_with_their_properties(exported, scene_file):
    import open3d as o3d
    from plyfile import PlyData

    out, _ = exported
    n = load_scene(scene_file).grid.num_voxels
    pc = o3d.io.read_point_cloud(str(out / "points.ply"))
    assert len(pc.points) == n and pc.has_colors()
    v = PlyData.read(str(out / "points.ply"))["vertex"]
    assert {"density", "label"} <= set(v.data.dtype.names)
    assert set(np.unique(v["label"])) == {1, 5} and v["density"].max() == pytest.approx(50.0, rel=1e-2)
    rgb = np.stack([v["red"], v["green"], v["blue"]], 1)
    top = np.asarray(v["z"]) > 0.1
    assert rgb[top, 0].mean() > 200 and rgb[~top & (np.asarray(v["z"]) < -0.1), 2].mean() > 200  # the DC colours
    assert len(o3d.io.read_point_cloud(str(out / "points_labels.ply")).points) == n


def test_the_mesh_of_a_closed_field_is_watertight_in_ply_and_glb(exported):
    import open3d as o3d

    out, _ = exported
    ply = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    glb = o3d.io.read_triangle_mesh(str(out / "mesh.glb"))
    assert len(ply.triangles) > 500 and len(glb.triangles) == len(ply.triangles)
    # closed: every edge has two faces, consistently wound, enclosing the ball's volume (trimesh's test;
    # Open3D's is_watertight also asks for no self-intersection, which it reports for marching-cubes
    # triangles that only share an edge)
    import trimesh

    t = trimesh.Trimesh(np.asarray(ply.vertices), np.asarray(ply.triangles), process=False)
    assert t.is_watertight and t.is_winding_consistent and ply.is_edge_manifold() and ply.has_vertex_colors()
    assert t.volume == pytest.approx(4 / 3 * np.pi * 0.6**3, rel=0.15)
    radius = np.linalg.norm(np.asarray(ply.vertices), axis=1)
    assert abs(np.median(radius) - 0.6) < 0.05  # the level-10 surface lies where 50 falls to 2


def test_background_layers_become_pngs(exported):
    out, _ = exported
    layer0 = cv2.imread(str(out / "background" / "layer_00.png"))
    assert layer0.shape == (4, 8, 3)
    assert (layer0[..., 2] == round(255 * (0.28209479 + 0.5))).all() and (layer0[..., :2] == 128).all()  # C0 c + 0.5
    assert len(list((out / "background").glob("*.png"))) == 4


def test_views_are_not_blank_and_differ_between_colour_modes(exported):
    out, _ = exported
    for mode in ("rgb", "label"):
        img = cv2.imread(str(out / "views" / mode / "orbit_00.png"))
        assert img.shape == (72, 96, 3) and (img < 240).any(axis=2).mean() > 0.05
    a = cv2.imread(str(out / "views" / "rgb" / "top.png")).astype(int)
    b = cv2.imread(str(out / "views" / "label" / "top.png")).astype(int)
    assert np.abs(a - b).mean() > 5


def test_the_turntable_video_has_every_frame(exported):
    out, _ = exported
    cap = cv2.VideoCapture(str(out / "turntable" / "turntable.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 6
    ok, frame = cap.read()
    assert ok and frame.shape[:2] == cv2.imread(str(out / "turntable" / "frame_0000.png")).shape[:2]


def test_the_mesh_level_above_every_density_is_a_clear_error(scene_file):
    from perfception.errors import InputError

    with pytest.raises(InputError, match="lower mesh_level"):  # the field; the apps name its flag
        extract_mesh(load_scene(scene_file).grid, 1e4)


CHROMIUM = shutil.which("chromium-headless-shell") or shutil.which("chromium")


@pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium here (scripts/setup.sh installs Debian's chromium-headless-shell)"
)
def test_the_report_runs_in_a_real_browser_without_errors(exported, tmp_path):
    out, _ = exported
    page = (out / "index.html").as_uri()
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=8000"]
    dom = subprocess.run([*args, "--dump-dom", page], capture_output=True, text=True, timeout=120).stdout
    assert 'data-js-errors="0"' in dom, dom[:500]
    pixels = int(dom.split('data-canvas-pixels="')[1].split('"')[0])
    assert pixels > 2000  # the 3D view drew the ball
    shot = tmp_path / "shot.png"
    subprocess.run([*args, "--window-size=1000,1600", f"--screenshot={shot}", page], capture_output=True, timeout=120)
    img = cv2.imread(str(shot))
    assert img is not None and img.std() > 10
    assert "Held-out views" not in dom and "strips/" not in dom  # no renders/ beside this scene file
    assert "views/label/top.png" in dom and "turntable/turntable.mp4" in dom
    # the turntable plays: the browser decoded its header and first frames (H.264; mp4v fails with MediaError 4)
    assert "data-video-error" not in dom, dom[dom.find("data-video") - 20 : dom.find("data-video") + 120]
    assert int(dom.split('data-video-ready-state="')[1].split('"')[0]) >= 2
    assert float(dom.split('data-video-duration="')[1].split('"')[0]) == pytest.approx(6 / 12, abs=0.1)


def test_the_app_exports_and_says_what_it_wrote(scene_file, tmp_path):
    proc = run_app("export.py", scene_file, "--out", tmp_path / "x", "--what", "points,report", "--quiet", check=True)
    assert "points: points.ply, points_labels.ply" in proc.stdout and "index.html" in proc.stdout
    bad = run_app("export.py", scene_file, "--out", tmp_path / "y", "--what", "points,holograms")
    assert bad.returncode == 2 and "holograms" in bad.stderr


@pytest.mark.slow
def test_a_dataset_gets_a_page_linking_every_scene(tmp_path, room_scene):
    from perfception.dataset import DatasetLayout, SceneEntry, StatusLog, StatusRecord, build_scene
    from perfception.dataset.index import write_index
    from perfception.geometry.readers import SourceConfig

    from ..dataset.conftest import tiny_config

    ds = tmp_path / "ds"
    entries = [
        SceneEntry("room", "scannet", SourceConfig(room_scene)),
        SceneEntry("gone", "scannet", SourceConfig(tmp_path)),
    ]
    layout = DatasetLayout(ds)
    o = build_scene(entries[0], ds, tiny_config())
    log = StatusLog(layout.status)
    log.append(StatusRecord("room", o.state, o.reason, o.seconds, o.metrics))
    log.append(StatusRecord("gone", "defective", "no frames"))
    write_index(layout, entries, {})
    run_app("export.py", "--dataset", ds, "--out", tmp_path / "report", "--quiet", check=True)
    page = (tmp_path / "report" / "index.html").read_text()
    assert 'href="scenes/room/index.html"' in page and "no frames" in page and "defective" in page
    assert (tmp_path / "report" / "scenes" / "room" / "index.html").is_file()
    assert json.loads((ds / "dataset.json").read_text())["excluded"]["gone"]["state"] == "defective"


def test_without_the_offscreen_renderer_views_are_ray_cast_and_it_is_said_once(scene_file, monkeypatch, capsys):
    import perfception.export.inspection as views
    from perfception.export.geometry import voxel_points

    def no_vulkan(*a, **k):
        raise RuntimeError("Failed to load vulkan library!")

    monkeypatch.setattr(views, "_render_filament", no_vulkan)
    monkeypatch.setattr(views, "_WARNED", {})
    points = voxel_points(load_scene(scene_file).grid, 10)
    cams = views.inspection_cameras(points, [], (64, 48), 1)
    imgs = views.render_views(points, points.rgb, cams)
    imgs += views.render_views(points, points.rgb, cams)
    assert capsys.readouterr().err.count("RaycastingScene instead") == 1 and views.renderer_name() == "raycasting"
    top = imgs[-1]
    ball = (top < 250).any(axis=2)
    assert 0.1 < ball.mean() < 0.9  # the ball, on white
    r, g, b = top[ball].mean(0)
    assert r > g + 40 and r > b + 40  # seen from above it is the red half


def test_the_app_exports_everything_and_exits_0(scene_file, tmp_path):
    # Filament once aborted the process at exit (code 134) after writing every file
    flags = "--frames 4 --turntable-side 32 --view-size 64x48 --views-per-kind 1 --quiet".split()
    proc = run_app("export.py", scene_file, "--out", tmp_path / "all", *flags)
    assert proc.returncode == 0, proc.stderr[-1000:]
    assert "Precondition" not in proc.stderr and (tmp_path / "all" / "turntable" / "turntable.mp4").is_file()
    assert len(list((tmp_path / "all" / "views").rglob("*.png"))) >= 6


def test_report_cells_are_text_not_markup(tmp_path):
    from perfception.export.report import dataset_report, scene_report

    rows = [{"id": "a<i>", "state": "done", "reason": "<script>x</script>", "psnr": "<b>x</b>", "ssim": None}]
    page = dataset_report(tmp_path, "t", rows).read_text()
    assert "<b>x</b>" not in page and "&lt;b&gt;x&lt;/b&gt;" in page and "<script>x</script>" not in page
    data = {"xyz": [0.0] * 3, "center": [0.0] * 3, "radius": 1.0, "voxel": 0.1, "colors": {"</script><b>": [1, 2, 3]}}
    page = scene_report(tmp_path, "t", {"psnr_mean": "<b>y</b>"}, data, [], {}).read_text()
    assert "<b>y</b>" not in page and "</script><b>" not in page


def test_plots_take_names_with_dollar_signs(tmp_path):
    from perfception.export.report import psnr_plot
    from perfception.learn.classification.metrics import confusion_png

    # "a$^$b" is broken mathtext (matplotlib raised ValueError at savefig): names are plain text
    psnr_plot(tmp_path / "p.png", [{"name": "a$^$b", "psnr": 20.0}, {"name": "$x", "psnr": 21.0}])
    confusion_png(tmp_path / "c.png", [[1, 0], [0, 1]], ["$^$ bill", "cost$"], "price in $_$")
    assert cv2.imread(str(tmp_path / "p.png")) is not None and cv2.imread(str(tmp_path / "c.png")) is not None
