"""The PyTorch paths on a CUDA device, against the CPU references.

Skipped (with the reason) where torch sees no CUDA device; on a GPU machine
``scripts/gpu_check.sh`` runs them with the fit benchmarks.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from perfception.learn.models import res16unet
from perfception.learn.sparse import SparseConv3d, SparseTensor
from perfception.radiance.render.backend import render
from perfception.radiance.render.rays import GridRays
from perfception.radiance.render.reference import reference_loss, render_rays_reference
from perfception.radiance.train.step import TrainStep
from tests.radiance.helpers import as_double, random_grid, random_rays

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device here: the PyTorch paths are tested on CPU"
)
CUDA = torch.device("cuda")


def on(rays: GridRays, device) -> GridRays:
    return GridRays(*(t.to(device) for t in (rays.origins, rays.dirs, rays.tmin, rays.tmax)))


def test_render_on_cuda_matches_the_reference():
    grid = random_grid(seed=31)
    rays, bg = random_rays(grid, seed=32)
    ref = render_rays_reference(grid, rays, bg)
    out = render(grid.to(CUDA), on(rays, CUDA), bg.to(CUDA), "auto")
    torch.testing.assert_close(out.rgb.cpu().double(), ref.rgb, rtol=0, atol=2e-6)


@pytest.mark.parametrize("sparsity,beta", [(0.0, 0.0), (1e-4, 1e-1)])
def test_training_step_on_cuda_matches_the_reference(sparsity, beta):
    grid = random_grid(r=8, fill=0.35, seed=33, density_range=(-100.0, 1e4))
    rays, bg = random_rays(grid, n=48, seed=34, dtype=torch.float64)
    target = torch.rand(48, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(35))
    d = grid.density.double().requires_grad_(True)
    s = grid.sh.double().requires_grad_(True)
    reference_loss(render_rays_reference(grid, rays, bg, d, s), target, sparsity, beta).backward()
    res = TrainStep("auto")(as_double(grid).to(CUDA), on(rays, CUDA), target.to(CUDA), bg.to(CUDA), sparsity, beta)
    torch.testing.assert_close(res.grad_density.cpu(), d.grad, rtol=1e-6, atol=1e-9 * float(d.grad.abs().max()))
    torch.testing.assert_close(res.grad_sh.cpu(), s.grad, rtol=1e-6, atol=1e-9 * float(s.grad.abs().max()))


def test_sparse_conv_on_cuda_matches_dense_conv3d():
    g = torch.Generator().manual_seed(36)
    coords = torch.nonzero(torch.rand(1, 12, 12, 12, generator=g) < 0.3).int()
    feats = torch.randn(len(coords), 5, dtype=torch.float64, generator=g)
    conv = SparseConv3d(5, 7, 3).double()
    out = conv.to(CUDA)(SparseTensor.from_coords(coords.to(CUDA), feats.to(CUDA)))
    dense = torch.zeros(1, 5, 12, 12, 12, dtype=torch.float64)
    c = coords.long()
    dense[0, :, c[:, 1], c[:, 2], c[:, 3]] = feats.t()
    w = conv.weight.detach().cpu().view(3, 3, 3, 5, 7).permute(4, 3, 0, 1, 2)
    ref = F.conv3d(dense, w, padding=1)[0, :, c[:, 1], c[:, 2], c[:, 3]].t()
    got = out.feats.detach().cpu()
    order = np.lexsort(out.C.cpu().numpy()[:, ::-1].T)
    want_order = np.lexsort(coords.numpy()[:, ::-1].T)
    torch.testing.assert_close(got[order], ref[want_order], rtol=1e-10, atol=1e-10)


def test_res16unet_trains_on_cuda():
    g = torch.Generator().manual_seed(37)
    coords = torch.nonzero(torch.rand(2, 16, 16, 16, generator=g) < 0.2).int()
    feats = torch.randn(len(coords), 3, generator=g)
    labels = (coords[:, 1] > 8).long()
    net = res16unet("Res16UNet14A", 3, 2).to(CUDA)
    opt = torch.optim.SGD(net.parameters(), lr=0.05, momentum=0.9)
    losses = []
    for _ in range(8):
        logits = net(SparseTensor.from_coords(coords.to(CUDA), feats.to(CUDA))).feats
        loss = F.cross_entropy(logits, labels.to(CUDA))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert np.isfinite(losses).all() and losses[-1] < losses[0]


def test_segmentation_and_classification_eval_are_device_clean():
    """predict / evaluate / sample_scores build their inputs where the model
    is and bring the outputs back: a CUDA model gives the CPU model's answer."""
    import copy

    from perfception.learn.classification.train import ClassifyConfig, Sample, sample_scores
    from perfception.learn.classification.train import build_model as build_classifier
    from perfception.learn.segmentation.data import voxelize_cloud
    from perfception.learn.segmentation.train import SegmentConfig, evaluate, predict
    from perfception.learn.segmentation.train import build_model as build_segmenter

    rng = np.random.default_rng(38)
    pts = rng.uniform(0, 2, (3000, 3))
    scene = voxelize_cloud("s", pts, (pts[:, 2] > 1).astype(np.int64), None, 0.1)
    cfg = SegmentConfig(features="none", voxel_size=0.1).with_options(steps=1)
    cpu = build_segmenter(cfg).eval()
    gpu = copy.deepcopy(cpu).to(CUDA)
    pred_cpu, prob_cpu = predict(cpu, cfg, scene)
    pred_gpu, prob_gpu = predict(gpu, cfg, scene)
    np.testing.assert_allclose(prob_gpu, prob_cpu, rtol=1e-4, atol=1e-5)
    assert evaluate(gpu, cfg, [scene])["confusion"] == evaluate(cpu, cfg, [scene])["confusion"]
    ccfg = ClassifyConfig(task="3d", features="none", class_names=("a", "b"))
    c_cpu = build_classifier(ccfg).eval()
    c_gpu = copy.deepcopy(c_cpu).to(CUDA)
    sample = Sample("s", 0, voxels=scene)
    np.testing.assert_allclose(
        sample_scores(c_gpu, ccfg, sample), sample_scores(c_cpu, ccfg, sample), rtol=1e-4, atol=1e-5
    )
