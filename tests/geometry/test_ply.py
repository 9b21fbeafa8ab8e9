import numpy as np
import pytest

from perfception.errors import InputError
from perfception.geometry.ply import read_ply, write_labelled_ply


def test_binary_round_trip_keeps_ushort_labels(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    cols = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    labels = rng.integers(0, 60000, 50)
    faces = rng.integers(0, 50, (20, 3))
    write_labelled_ply(tmp_path / "a.ply", pts, cols, labels, faces)
    d = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(d.points, pts.astype(np.float32))
    np.testing.assert_array_equal(d.colors, cols)
    np.testing.assert_array_equal(d.labels, labels)
    np.testing.assert_array_equal(d.faces, faces)


def test_ascii_and_big_endian(tmp_path):
    ascii_ply = (
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        "property ushort label\nend_header\n0 1 2 7\n3 4 5 9\n"
    )
    (tmp_path / "a.ply").write_text(ascii_ply)
    d = read_ply(tmp_path / "a.ply")
    np.testing.assert_allclose(d.points, [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(d.labels, [7, 9])
    header = (
        b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty double x\nproperty double y\n"
        b"property double z\nproperty int label\nend_header\n"
    )
    body = np.array(
        [(1.5, -2.0, 3.25, 70000)], dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("label", ">i4")]
    ).tobytes()
    (tmp_path / "b.ply").write_bytes(header + body)
    d = read_ply(tmp_path / "b.ply")
    np.testing.assert_allclose(d.points, [[1.5, -2.0, 3.25]])
    assert d.labels.tolist() == [70000]


def test_truncated_and_foreign_files_name_the_file(tmp_path):
    write_labelled_ply(tmp_path / "a.ply", np.zeros((10, 3)), np.zeros((10, 3)), np.zeros(10))
    data = (tmp_path / "a.ply").read_bytes()
    (tmp_path / "a.ply").write_bytes(data[:-20])
    with pytest.raises(InputError, match="a.ply.*truncated"):
        read_ply(tmp_path / "a.ply")
    (tmp_path / "b.ply").write_text("OFF\n")
    with pytest.raises(InputError, match="b.ply.*not a PLY"):
        read_ply(tmp_path / "b.ply")


def test_the_written_header_is_scannets_and_open3d_reads_it(tmp_path):
    import open3d as o3d

    pts = np.random.default_rng(1).normal(size=(30, 3))
    write_labelled_ply(tmp_path / "a.ply", pts, np.full((30, 3), 200), np.arange(30), np.array([[0, 1, 2], [2, 3, 4]]))
    header = (tmp_path / "a.ply").read_bytes().split(b"end_header")[0].decode()
    for line in (
        "format binary_little_endian 1.0",
        "element vertex 30",
        "property float x",
        "property uchar red",
        "property uchar alpha",
        "property ushort label",
        "element face 2",
        "property list uchar int vertex_indices",
    ):
        assert line in header, line
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "a.ply"))
    assert len(mesh.vertices) == 30 and len(mesh.triangles) == 2


def test_polygon_faces_are_fan_triangulated(tmp_path):
    text = (
        "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 2 0\n4 0 1 2 3\n3 1 2 4\n"
    )
    (tmp_path / "q.ply").write_text(text)
    assert read_ply(tmp_path / "q.ply").faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]
