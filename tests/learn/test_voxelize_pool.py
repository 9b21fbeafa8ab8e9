import torch

from perfception.learn.sparse import (
    SparseTensor,
    batch_coordinates,
    devoxelize,
    global_avg_pool,
    global_max_pool,
    majority_label,
    voxelize,
)


def test_voxelize_averages_features_and_votes_labels():
    pts = torch.tensor(
        [[0.01, 0.01, 0.01], [0.04, 0.02, 0.03], [0.03, 0.04, 0.01], [0.06, 0.0, 0.0], [-0.01, 0.0, 0.0]]
    )
    feats = torch.tensor([[1.0], [2.0], [6.0], [5.0], [7.0]])
    labels = torch.tensor([3, 4, 4, 255, 1])
    v = voxelize(pts, 0.05, feats, labels)
    assert len(v.coords) == 3
    row = v.inverse[0]
    assert v.inverse[1] == row and v.inverse[2] == row  # the first three share a voxel
    assert v.feats[row].item() == 3.0 and v.labels[row].item() == 4 and v.counts[row].item() == 3
    assert v.labels[v.inverse[3]].item() == 255  # only ignored points
    assert v.coords[v.inverse[4]].tolist() == [0, -1, 0, 0]  # floor, not truncation
    back = devoxelize(v.feats, v.inverse)
    assert back[:3, 0].tolist() == [3.0, 3.0, 3.0]


def test_majority_vote_breaks_ties_towards_the_smaller_label():
    group = torch.tensor([0, 0, 1, 1, 1, 1])
    labels = torch.tensor([7, 2, 5, 5, 9, 9])
    assert majority_label(group, labels, 3).tolist() == [2, 5, 255]


def test_global_pooling_is_per_batch_element():
    coords, feats = batch_coordinates(
        [torch.tensor([[0, 0, 0], [1, 0, 0]]), torch.tensor([[0, 0, 0], [0, 5, 0], [2, 2, 2]])],
        [torch.tensor([[1.0, -1.0], [3.0, -5.0]]), torch.tensor([[0.0, 4.0], [6.0, 2.0], [3.0, 0.0]])],
    )
    x = SparseTensor.from_coords(coords, feats)
    torch.testing.assert_close(global_avg_pool(x), torch.tensor([[2.0, -3.0], [3.0, 2.0]]))
    torch.testing.assert_close(global_max_pool(x), torch.tensor([[3.0, -1.0], [6.0, 4.0]]))
