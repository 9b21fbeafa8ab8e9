"""The networks: the paper's architecture, and that they learn."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from perfception.geometry.classes import IGNORE_LABEL, nyu40_to_scannet20
from perfception.geometry.synthetic import RoomConfig, make_room
from perfception.learn.models import UNET_CONFIGS, parameter_count, res16unet, resnet3d
from perfception.learn.sparse import SparseConv3d, SparseTensor, batch_coordinates, voxelize


def test_res16unet_follows_table_a3():
    for name, (layers, planes) in UNET_CONFIGS.items():
        net = res16unet(name, 28, 20)
        assert [len(l) for l in net.enc] + [len(l) for l in net.dec] == list(layers)
        ups = [m[0] for m in net.up]
        assert all(isinstance(u, SparseConv3d) and u.transposed and u.kernel_size == 2 for u in ups)
        assert [u.out_channels for u in ups] == list(planes[4:])
        downs = [m[0] for m in net.down]
        assert [d.out_channels for d in downs] == [32, 32, 64, 128] and all(
            d.kernel_size == 2 and d.stride == 2 for d in downs
        )
        assert net.conv0[0].kernel_size == 3 and net.final.out_channels == 20 and net.final.bias is not None
        # Decoder stages take the up-sampled features concatenated with the encoder's.
        assert [l[0].conv1.in_channels for l in net.dec] == [
            planes[4] + 128,
            planes[5] + 64,
            planes[6] + 32,
            planes[7] + 32,
        ]
    counts = {n: parameter_count(res16unet(n, 3, 20)) for n in UNET_CONFIGS}
    assert counts["Res16UNet14A"] < counts["Res16UNet18A"] < counts["Res16UNet34C"]
    assert 37e6 < counts["Res16UNet34C"] < 39e6  # MinkowskiEngine's Res16UNet34C has about 38 M


def test_res16unet_keeps_the_input_voxels():
    g = torch.Generator().manual_seed(0)
    coords = torch.nonzero(torch.rand(2, 20, 20, 20, generator=g) < 0.2).int()
    x = SparseTensor.from_coords(coords, torch.randn(len(coords), 4, generator=g))
    net = res16unet("Res16UNet14A", 4, 7)
    y = net(x)
    assert y.coords is x.coords and y.feats.shape == (len(coords), 7)


@pytest.mark.slow
def test_res16unet14a_overfits_a_synthetic_room():
    torch.manual_seed(0)
    world = make_room(RoomConfig(seed=3, furniture=5, spacing=0.05))
    pts = torch.from_numpy(world.mesh.vertices).float()
    labels = torch.from_numpy(nyu40_to_scannet20(world.object_labels[world.vertex_object]))
    v = voxelize(pts, 0.16, labels=labels)
    valid = v.labels != IGNORE_LABEL
    assert len(torch.unique(v.labels[valid])) >= 6
    net = res16unet("Res16UNet14A", 1, 20)
    opt = torch.optim.Adam(net.parameters(), 1e-2)
    losses, accs = [], []
    for _ in range(20):  # today: loss down to 1.0 % of the first, 99.0 % right (40 steps: 0.09 %, 100 %)
        x = SparseTensor.from_coords(v.coords, torch.ones(len(v.coords), 1))
        logits = net(x).feats
        loss = F.cross_entropy(logits, v.labels, ignore_index=IGNORE_LABEL)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
        accs.append((logits.argmax(1) == v.labels)[valid].float().mean().item())
    assert losses[-1] < 0.1 * losses[0]
    assert accs[-1] > 0.97


def shape_points(kind: int, rng) -> torch.Tensor:
    n, r, c = 2000, rng.uniform(4, 7), rng.uniform(-2, 2, 3)
    if kind == 0:  # sphere
        d = rng.normal(size=(n, 3))
        p = d / np.linalg.norm(d, axis=1, keepdims=True) * r
    elif kind == 1:  # cube surface
        p = rng.uniform(-r, r, (n, 3))
        p[np.arange(n), rng.integers(0, 3, n)] = np.sign(rng.uniform(-1, 1, n)) * r
    else:  # open cylinder
        th, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(-r, r, n)
        p = np.stack([0.6 * r * np.cos(th), 0.6 * r * np.sin(th), z], 1)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    return torch.from_numpy(p @ rot.T + c + 20).float()


def shape_batch(n: int, rng):
    coords, feats, ys = [], [], []
    for _ in range(n):
        k = int(rng.integers(3))
        v = voxelize(shape_points(k, rng), 1.0)
        coords.append(v.coords[:, 1:])
        feats.append(torch.ones(len(v.coords), 1))
        ys.append(k)
    c, f = batch_coordinates(coords, feats)
    return SparseTensor.from_coords(c, f), torch.tensor(ys)


@pytest.mark.slow
def test_resnet14_separates_shape_classes():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = resnet3d("ResNet14", 1, 3)
    opt = torch.optim.Adam(net.parameters(), 3e-4)
    for _ in range(70):
        x, y = shape_batch(8, rng)
        loss = F.cross_entropy(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.train(False)
    with torch.no_grad():
        x, y = shape_batch(30, np.random.default_rng(99))  # unseen sizes, poses and positions
        acc = (net(x).argmax(1) == y).float().mean().item()
    assert acc >= 0.7  # chance is 1/3


def _expected_resnet_parameters(name: str, c_in: int, classes: int) -> int:
    """The count the design gives, from the architecture alone: a 3^3 stem to
    64, four stages of a 2^3 stride-2 convolution and residual blocks (basic:
    two 3^3; bottleneck: 1^3, 3^3, 1^3 x4; a 1^3 projection where channels
    change), batch norms (2 per channel), global avg+max pooling, a linear head."""
    bottleneck, layers = {
        "ResNet14": (False, (1, 1, 1, 1)),
        "ResNet18": (False, (2, 2, 2, 2)),
        "ResNet50": (True, (3, 4, 6, 3)),
    }[name]
    total, c = 27 * c_in * 64 + 2 * 64, 64
    for planes, n in zip((64, 128, 256, 512), layers):
        total += 8 * c * c + 2 * c
        for _ in range(n):
            out = planes * (4 if bottleneck else 1)
            if bottleneck:
                total += c * planes + 27 * planes * planes + planes * out + 2 * (2 * planes + out)
            else:
                total += 27 * c * planes + 27 * planes * planes + 2 * (2 * planes)
            if c != out:
                total += c * out + 2 * out
            c = out
    return total + 2 * c * classes + classes


def _dense_forward(m, x):
    """A sparse network's forward on a fully occupied grid, in dense ops: a
    submanifold convolution is ``conv3d`` with zero padding, a 2^3 stride-2
    one ``conv3d`` of stride 2, the batch norm ``F.batch_norm`` over every voxel."""
    from perfception.learn.models.blocks import ResidualBlock
    from perfception.learn.sparse.modules import SparseBatchNorm

    if isinstance(m, torch.nn.Sequential):
        for sub in m:
            x = _dense_forward(sub, x)
        return x
    if isinstance(m, SparseConv3d):
        k = m.kernel_size
        w = m.weight.reshape(k, k, k, m.in_channels, m.out_channels).permute(4, 3, 0, 1, 2)
        if m.stride == 2:  # an odd side's last coarse voxel has one child on each axis: pad with empty sites
            return F.conv3d(F.pad(x, [0, x.shape[-1] % 2] * 3), w, stride=2)
        return F.conv3d(x, w, padding=k // 2)
    if isinstance(m, SparseBatchNorm):
        y = F.batch_norm(x, None, None, m.weight, m.bias, training=True, eps=m.eps)
        return F.relu(y) if m.relu else y
    if isinstance(m, ResidualBlock):
        last = len(m.kernels)
        out = x
        for i in range(1, last):
            out = _dense_forward(m.get_submodule(f"norm{i}"), _dense_forward(m.get_submodule(f"conv{i}"), out))
        res = x if m.downsample is None else _dense_forward(m.downsample, x)
        norm = m.get_submodule(f"norm{last}")
        y = F.batch_norm(
            _dense_forward(m.get_submodule(f"conv{last}"), out), None, None, norm.weight, norm.bias, True, 0.0, norm.eps
        )
        return F.relu(y + res)
    raise TypeError(type(m))


@pytest.mark.parametrize("name", ["ResNet18", "ResNet50"])
def test_the_3d_resnets_have_the_designs_parameters_and_the_output_of_dense_convolutions(name):
    net = resnet3d(name, 4, 5, pool="avg", dropout=0.0).double()
    head = 2 * 512 * (4 if name == "ResNet50" else 1) * 5
    # avg pooling halves the head's inputs against the default avg+max the count is written for
    assert parameter_count(net) == _expected_resnet_parameters(name, 4, 5) - head // 2
    assert parameter_count(resnet3d(name, 28, 10)) == _expected_resnet_parameters(name, 28, 10)
    g = torch.Generator().manual_seed(3)
    for p in net.parameters():  # batch norms away from 1 and 0, so a swapped scale or shift shows
        if p.ndim == 1:
            p.data.uniform_(0.5, 1.5, generator=g)
    side = 24  # four stride-2 stages: 24, 12, 6, 3, 2 (the last batch norm over 16 voxels, not 2: well conditioned)
    coords = (
        torch.stack(torch.meshgrid(torch.arange(2), *[torch.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 4).int()
    )
    feats = torch.randn(len(coords), 4, generator=g, dtype=torch.float64)
    dense = torch.zeros(2, 4, side, side, side, dtype=torch.float64)
    c = coords.long()
    dense[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = feats
    net.train()  # batch statistics, as in training
    ours = net(SparseTensor.from_coords(coords, feats))
    x = _dense_forward(net.stages, _dense_forward(net.stem, dense))
    ref = net.head(x.mean((2, 3, 4)))
    assert ours.shape == (2, 5) and ref.std() > 1e-3
    torch.testing.assert_close(ours, ref, rtol=1e-9, atol=1e-9)


@pytest.mark.slow  # a whole network twice, forward and backward
@pytest.mark.kernel
def test_res16unet_on_the_kernel_matches_its_pytorch_path(monkeypatch):
    """The whole network (every map kind, the mirrored input-gradient tables,
    batch norm and skips) gives the same logits and parameter gradients on the
    fused kernel as on the PyTorch path, to 1e-5 relative. In float64: in
    float32 the two orders of summation differ by rounding that the backward
    pass through 14 batch norms on a few hundred voxels amplifies to 1e-3
    in the first layer's weight gradient (the logits agree to 1e-6)."""
    from perfception.learn.sparse.backend import use_backend

    g = torch.Generator().manual_seed(3)
    occ = torch.rand(2, 24, 24, 24, generator=g) < 0.15
    coords = torch.nonzero(occ).int()
    feats = torch.randn(len(coords), 3, generator=g, dtype=torch.float64)
    torch.manual_seed(0)
    net = res16unet("Res16UNet14A", 3, 7).double()
    target = torch.randint(0, 7, (len(coords),), generator=g)

    def run_on(backend):
        use_backend(net, backend)
        net.zero_grad(set_to_none=True)
        out = net(SparseTensor.from_coords(coords, feats)).feats
        F.cross_entropy(out, target).backward()
        return out.detach(), {n: p.grad.clone() for n, p in net.named_parameters()}

    state = {k: v.clone() for k, v in net.state_dict().items()}
    out_k, grads_k = run_on("kernel")
    net.load_state_dict(state)  # the same running statistics for the second pass
    out_t, grads_t = run_on("torch")
    assert (out_k - out_t).abs().max() <= 1e-5 * out_t.abs().max()
    for name, gt in grads_t.items():
        assert (grads_k[name] - gt).abs().max() <= 1e-5 * gt.abs().max().clamp(min=1e-6), name
