"""Our coordinate hashing against Open3D's hash map (the structure behind VoxelBlockGrid)."""

import numpy as np
import open3d as o3d
import pytest
import torch

from perfception.learn.sparse import CoordinateSet, pack, unique_coordinates, unpack
from perfception.learn.sparse.kernel_map import kernel_offsets, submanifold_map


def open3d_hashmap(coords: np.ndarray):
    hm = o3d.core.HashMap(
        max(len(coords), 1),
        key_dtype=o3d.core.int32,
        key_element_shape=(4,),
        value_dtypes=[o3d.core.int64],
        value_element_shapes=[(1,)],
    )
    hm.insert(
        o3d.core.Tensor(coords.astype(np.int32)), [o3d.core.Tensor(np.arange(len(coords), dtype=np.int64)[:, None])]
    )
    return hm


def test_pack_round_trip_and_order():
    rng = np.random.default_rng(0)
    c = torch.from_numpy(np.concatenate([rng.integers(0, 50, (500, 1)), rng.integers(-30000, 30000, (500, 3))], 1))
    torch.testing.assert_close(unpack(pack(c)), c.int())
    # Keys sort like (batch, x, y, z) tuples.
    order = torch.argsort(pack(c))
    as_tuples = sorted(map(tuple, c.tolist()))
    assert [tuple(r) for r in c[order].tolist()] == as_tuples
    with pytest.raises(ValueError, match="must lie in"):
        pack(torch.tensor([[0, 40000, 0, 0]]))


def test_unique_set_matches_open3d():
    rng = np.random.default_rng(1)
    c = np.concatenate([rng.integers(0, 3, (3000, 1)), rng.integers(-20, 20, (3000, 3))], 1)  # many repeats
    ours, inverse = unique_coordinates(torch.from_numpy(c))
    hm = open3d_hashmap(c)
    theirs = hm.key_tensor().numpy()[hm.active_buf_indices().numpy()]
    assert hm.size() == len(ours)
    assert set(map(tuple, theirs.tolist())) == set(map(tuple, ours.tolist()))
    np.testing.assert_array_equal(ours.numpy()[inverse.numpy()], c)


def test_neighbour_lookups_match_open3d():
    rng = np.random.default_rng(2)
    c = np.unique(np.concatenate([rng.integers(0, 2, (4000, 1)), rng.integers(0, 24, (4000, 3))], 1), axis=0)
    cs = CoordinateSet.build(torch.from_numpy(c))
    hm = open3d_hashmap(c)
    kmap = submanifold_map(cs)
    offs = kernel_offsets(3).numpy()
    for k, d in enumerate(offs):
        q = c.copy()
        q[:, 1:] += d
        buf, found = hm.find(o3d.core.Tensor(q.astype(np.int32)))
        found = found.numpy()
        rows = hm.value_tensor().numpy()[buf.numpy()[found], 0]
        ours = cs.lookup(torch.from_numpy(q)).numpy()
        np.testing.assert_array_equal(ours >= 0, found)
        np.testing.assert_array_equal(ours[found], rows)
        if k != kmap.identity:
            # The kernel map's pairs for this offset are exactly these hits.
            out_rows = np.nonzero(found)[0]
            np.testing.assert_array_equal(kmap.out_idx[k].numpy(), out_rows)
            np.testing.assert_array_equal(kmap.in_idx[k].numpy(), rows)


def test_repeated_coordinates_are_refused():
    with pytest.raises(ValueError, match="repeat"):
        CoordinateSet.build(torch.tensor([[0, 1, 2, 3], [0, 1, 2, 3]]))
