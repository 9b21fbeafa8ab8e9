"""The generator: deterministic, exact depth and labels, ScanNet-style meshes."""

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from perfception.geometry.classes import nyu40_id
from perfception.geometry.ply import read_ply
from perfception.geometry.readers import open_scene
from perfception.geometry.synthetic import Raycaster, RoomConfig, make_room
from perfception.geometry.synthetic.room import FURNITURE


def test_same_seed_same_room_other_seed_other_room():
    a = make_room(RoomConfig(seed=7, spacing=0.1))
    b = make_room(RoomConfig(seed=7, spacing=0.1))
    c = make_room(RoomConfig(seed=8, spacing=0.1))
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert [o.material for o in a.objects] == [o.material for o in b.objects]
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or not np.allclose(a.mesh.vertices, c.mesh.vertices)


def test_room_has_the_required_parts():
    world = make_room(RoomConfig(seed=2, furniture=6, spacing=0.1))
    labels = {o.nyu40 for o in world.objects}
    for name in ("wall", "floor", "ceiling", "door", "window"):
        assert nyu40_id(name) in labels
    furniture = [o for o in world.objects if o.name.split("_")[0] in FURNITURE]
    assert len(furniture) >= 4


def test_rendered_depth_lies_on_the_surfaces_and_labels_match(room_scene):
    scene = open_scene(room_scene)
    import json

    from perfception.geometry.synthetic.room import make_room as mk

    cfg = json.loads((room_scene / "scene_meta.json").read_text())["room_config"]
    world = mk(RoomConfig(**cfg))
    caster = Raycaster(world)
    for i in (0, 9, 17):
        f = scene[i]
        assert (f.depth > 0).mean() > 0.99  # a closed room: every ray hits something
        pts, idx = f.camera.unproject(f.depth)
        dist, obj = caster.closest_object(pts)
        assert np.quantile(dist, 0.99) < 1e-3  # millimetre depth quantisation
        # The nearest surface's class is the pixel's label (away from edges).
        agree = world.object_labels[obj] == f.labels.ravel()[idx]
        assert agree.mean() > 0.97


def test_camera_path_looks_outward_from_inside(room_scene):
    scene = open_scene(room_scene)
    centres = scene.camera_centers()
    mid = centres.mean(0)
    for c in scene.cameras:
        out = c.center - mid
        out[2] = 0
        fwd = c.forward.copy()
        fwd[2] = 0
        assert np.dot(out, fwd) > 0  # looking away from the middle
    yaws = np.unwrap([np.arctan2(c.forward[1], c.forward[0]) for c in scene.cameras])
    assert abs(yaws[-1] - yaws[0]) > np.radians(300)  # turns once around


def test_labelled_mesh_is_scannet_style(room_scene):
    ply = next(room_scene.glob("*_vh_clean_2.labels.ply"))
    data = read_ply(ply)
    assert data.labels is not None and data.faces is not None
    assert data.properties["label"].dtype == np.dtype("<u2")
    assert set(np.unique(data.labels)) >= {1, 2, 8, 9}
    # Vertices are dense enough for 5 cm label transfer.
    rng = np.random.default_rng(0)
    tris = data.faces[rng.choice(len(data.faces), 300)]
    samples = data.points[tris].mean(1)
    gaps, _ = cKDTree(data.points).query(samples)
    assert gaps.max() < 0.05
    # Open3D reads the geometry (not the label) of the same file.
    mesh = o3d.io.read_triangle_mesh(str(ply))
    assert len(mesh.vertices) == len(data.points) and len(mesh.triangles) == len(data.faces)


def test_spheres_are_watertight_on_their_radius_and_within_the_spacing():
    import open3d as o3d

    from perfception.geometry.synthetic.shapes import sphere

    m = sphere([0.5, -1.0, 2.0], 0.3, 0.04)
    np.testing.assert_allclose(np.linalg.norm(m.vertices - [0.5, -1.0, 2.0], axis=1), 0.3, atol=1e-9)
    edges = np.linalg.norm(m.vertices[m.triangles] - m.vertices[np.roll(m.triangles, 1, axis=1)], axis=2)
    assert edges.max() <= 0.04
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(m.vertices), o3d.utility.Vector3iVector(m.triangles))
    assert mesh.is_watertight()
    mesh.compute_triangle_normals()
    centres = m.vertices[m.triangles].mean(1) - [0.5, -1.0, 2.0]
    assert (np.sum(np.asarray(mesh.triangle_normals) * centres, 1) > 0).all()  # outward
