"""Which foreign file is which, and NeRF-Downstream's data.npz."""

from __future__ import annotations

import numpy as np
import pytest

from perfception.errors import InputError
from perfception.geometry.classes import IGNORE_LABEL, SCANNET20_IDS
from perfception.geometry.voxel_index import linear_index
from perfception.radiance.formats.foreign import detect_kind, read_downstream_npz, read_foreign
from perfception.radiance.formats.perfception_release import write_perfception_checkpoint
from perfception.radiance.formats.scene_file import save_scene
from perfception.radiance.formats.svox2 import write_svox2
from testkit.svox2_oracle import our_scene


def _quantized(n, rng):
    sh = rng.normal(0, 0.3, (n, 27)).astype(np.float32)
    lo, scale = sh.min(0, keepdims=True), (sh.max(0, keepdims=True) - sh.min(0, keepdims=True)) / 255
    return np.round((sh - lo) / scale).astype(np.uint8), lo, scale


def test_the_stride_2_co3d_variant_keeps_the_even_voxels_at_half_resolution(tmp_path):
    rng = np.random.default_rng(0)
    fine = np.unique(rng.integers(0, 16, (400, 3)), axis=0)
    even = fine[(fine % 2 == 0).all(1)]  # what the authors' preprocess keeps, indexed at 8^3
    links = even[:, 0] // 2 * 64 + even[:, 1] // 2 * 8 + even[:, 2] // 2
    q, lo, scale = _quantized(len(links), rng)
    density = rng.uniform(0, 40, (len(links), 1)).astype(np.float32)
    np.savez(
        tmp_path / "data.npz",
        links=links,
        density=density,
        sh=q,
        sh_min=lo,
        sh_scale=scale,
        reso=[[8, 8, 8], [16, 16, 16]],
    )
    assert detect_kind(tmp_path) == "downstream-npz"
    f = read_foreign(tmp_path)
    g = f.scene.grid
    assert g.resolution == 8 and g.num_voxels == len(links) and f.labels is None
    order = np.argsort(links)
    assert np.array_equal(g.coords.numpy().astype(np.int64), even[order] // 2)
    assert np.allclose(g.density.numpy(), density[order, 0])
    assert np.allclose(g.sh.numpy(), (q * scale + lo)[order], atol=1e-5)


def test_scannet_data_npz_labels_map_to_scannet20_and_far_ones_are_ignored(tmp_path):
    rng = np.random.default_rng(1)
    links = rng.choice(16**3, 50, replace=False)
    q, lo, scale = _quantized(50, rng)
    nyu = np.array(SCANNET20_IDS)[rng.integers(0, 20, 50)]
    dists = rng.uniform(0, 0.1, 50).astype(np.float16)
    np.savez(
        tmp_path / "data.npz",
        links=links,
        density=np.ones((50, 1), np.float32),
        sh=q,
        sh_min=lo,
        sh_scale=scale,
        reso=[16, 16, 16],
        labels=nyu,
        dists=dists,
    )
    f = read_downstream_npz(tmp_path / "data.npz")
    order = np.argsort(links)
    expect = np.array([SCANNET20_IDS.index(i) for i in nyu[order]])
    expect[dists[order] > 0.05] = IGNORE_LABEL
    assert np.array_equal(f.labels, expect)


def test_every_kind_is_told_apart_and_the_rest_refused(tmp_path):
    scene = our_scene(False)
    write_svox2(scene, tmp_path / "grid.npz")
    write_perfception_checkpoint(scene, tmp_path / "ck")
    save_scene(tmp_path / "scene.npz", scene)
    assert detect_kind(tmp_path / "grid.npz") == "svox2"
    assert detect_kind(tmp_path / "ck") == "perfception-ckpt" == detect_kind(tmp_path / "ck" / "last.ckpt")
    with pytest.raises(InputError, match=r"scene.npz.*already a perfception scene file"):
        detect_kind(tmp_path / "scene.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match=r"junk.npz.*neither an .npz grid nor a Lightning checkpoint"):
        detect_kind(tmp_path / "junk.npz")
    np.savez(
        tmp_path / "d.npz",
        links=np.arange(3),
        density=np.ones((2, 1)),
        sh=np.zeros((3, 27), np.float32),
        reso=[4, 4, 4],
    )
    with pytest.raises(InputError, match=r"d.npz.*densities and .* SH for 3 links"):
        read_foreign(tmp_path / "d.npz")


def test_a_scannet_release_keeps_the_voxels_its_fit_started_from(tmp_path):
    scene = our_scene(False)
    folder = tmp_path / "plenoxel_scannet_scene0001_00"
    write_perfception_checkpoint(scene, folder, "scannet")
    rng = np.random.default_rng(2)
    start = np.unique(rng.integers(0, 16, (40, 3)), axis=0)
    np.save(folder / "thick.npy", start)
    f = read_foreign(folder)
    assert f.init_grid is not None and f.init_grid.resolution == 16
    got = np.sort(linear_index(f.init_grid.indices.astype(np.int64), 16))
    assert np.array_equal(got, np.sort(linear_index(start, 16)))
    np.save(folder / "thick.npy", np.array([[0, 0, 99]]))
    with pytest.raises(InputError, match=r"thick.npy.*not a list of voxel coordinates in a 16\^3 grid"):
        read_foreign(folder)
