"""Property-based tests of the radiance stage's readers: a scene file, a
svox2 grid and a state file, mutated arbitrarily (members replaced by
arrays of any dtype and shape, removed, bytes flipped, truncated), are read
or refused in one line, within the memory bound (:mod:`tests.mutations`)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from perfception.geometry.camera import Camera
from perfception.radiance.formats.scene_file import SceneFile, load_scene, save_scene
from tests.mutations import FUZZ, mutated_bytes, mutated_npz, reads_or_refuses, scratch, scratch_copy
from tests.radiance.helpers import random_grid


@pytest.fixture(scope="module")
def scene_path(tmp_path_factory):
    grid = random_grid(r=8, fill=0.3, seed=3, density_range=(0.0, 30.0))
    cam = Camera(16, 12, 14.0, 14.0, 7.5, 5.5, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -3.0], [0, 0, 0, 1]]))
    sf = SceneFile(grid, {"type": "constant", "color": [1.0, 1.0, 1.0]}, [cam], [cam], ["a"], ["b"], {"steps": 3}, {})
    path = tmp_path_factory.mktemp("scene") / "scene.npz"
    save_scene(path, sf)
    return path


@pytest.fixture(scope="module")
def svox2_path(scene_path, tmp_path_factory):
    from perfception.radiance.formats.svox2 import write_svox2

    path = tmp_path_factory.mktemp("svox2") / "grid.npz"
    write_svox2(load_scene(scene_path), path)
    return path


def _check_npz(data: bytes, read) -> None:
    with scratch() as d:
        p = d / "scene.npz"
        p.write_bytes(data)
        reads_or_refuses(lambda: read(p))


@FUZZ
@given(data=st.data())
def test_a_mutated_scene_file_is_read_or_refused_in_one_line(scene_path, data):
    _check_npz(data.draw(mutated_npz(scene_path)), load_scene)


@FUZZ
@given(data=st.data())
def test_a_mutated_svox2_grid_is_read_or_refused_in_one_line(svox2_path, data):
    from perfception.radiance.formats.foreign import read_foreign

    _check_npz(data.draw(mutated_npz(svox2_path)), read_foreign)


@FUZZ
@given(data=st.data())
def test_a_mutated_state_file_is_read_or_refused_in_one_line(tmp_path_factory, data):
    import torch

    from perfception.run.state import load_state, save_state

    with scratch() as d:
        src = d / "checkpoint.pt"
        save_state(
            src, {"step": 3, "grid": torch.arange(12.0).view(3, 4), "config": {"a": 1}}, "perfception-checkpoint"
        )
        src.write_bytes(data.draw(mutated_bytes(src.read_bytes())))
        reads_or_refuses(lambda: load_state(src, "perfception-checkpoint", "fit checkpoint", "delete it"))


@pytest.fixture(scope="module")
def release_folder(tmp_path_factory):
    from testkit.lightning_release import write_release

    folder = tmp_path_factory.mktemp("release") / "plenoxel_co3d_1_2_3"
    write_release(folder, config=None, background_nlayers=2)
    c2w = np.tile(np.eye(4), (3, 1, 1))
    c2w[:, 2, 3] = -3.0
    k = np.tile(np.array([[20.0, 0, 8, 0], [0, 20.0, 6, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), (3, 1, 1))
    np.savez(
        folder / "label_info.npz",
        T=np.eye(4),
        sscale=0.5,
        class_label="chair",
        extrinsics=c2w,
        intrinsics=k,
        image_sizes=np.tile([12, 16], (3, 1)),
    )
    return folder


@FUZZ
@given(data=st.data())
def test_a_release_folder_with_a_mutated_label_info_or_checkpoint_is_read_or_refused_in_one_line(release_folder, data):

    from perfception.radiance.formats.perfception_release import read_perfception_checkpoint

    with scratch_copy(release_folder) as folder:
        if data.draw(st.booleans()):
            (folder / "label_info.npz").write_bytes(data.draw(mutated_npz(folder / "label_info.npz")))
        else:
            (folder / "last.ckpt").write_bytes(data.draw(mutated_bytes((folder / "last.ckpt").read_bytes())))
        reads_or_refuses(lambda: read_perfception_checkpoint(folder))
