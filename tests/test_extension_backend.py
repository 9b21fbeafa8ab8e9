"""One backend rule for every fused op: ``backend="torch"`` never builds or
calls a C++ kernel, in the fitter (step, TV, RMSProp, background model), the
renderer and the sparse convolution."""

import pytest
import torch

from perfception.extension import CppKernel
from perfception.geometry.readers import open_scene
from perfception.radiance.evaluate.metrics import render_camera
from perfception.radiance.grid.initialization import initial_grid
from perfception.radiance.presets import preset
from perfception.radiance.train.fitter import Fitter
from perfception.radiance.train.views import ViewSet


@pytest.fixture
def no_kernel_may_run(monkeypatch):
    def refuse(self, verbose=False):
        raise AssertionError(f"the {self.what} was asked for under backend='torch'")

    monkeypatch.setattr(CppKernel, "load", refuse)


def test_a_torch_fit_runs_no_kernel_op(object_scene, no_kernel_may_run):
    cfg = preset(
        "object-quick",
        steps=6,
        resolution=16,
        batch_size=256,
        backend="torch",
        background={"resolution": 8},
        foreground_delay_steps=2,
        upsample_steps=(4,),
    )
    views = ViewSet.from_scene(open_scene(object_scene), list(range(8)), (32, 32))
    fitter = Fitter(cfg, views, initial_grid(views.cameras, cfg.grid.resolution, "dense", None))
    fitter.run(show_progress=False)  # background, foreground, TV, RMSProp and an upsample, all in PyTorch
    assert fitter.step == 6 and fitter.backend == "torch"
    img = render_camera(fitter.grid, views.cameras[0], fitter.background, "torch")
    assert img.rgb.shape == (32, 32, 3)


def test_torch_sparse_convolution_runs_no_kernel_op(no_kernel_may_run):
    from perfception.learn.sparse import SparseTensor
    from perfception.learn.sparse.functional.conv import sparse_conv

    coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 1, 1, 0], [0, 2, 1, 1]])
    x = SparseTensor.from_coords(coords, torch.randn(4, 3))
    kmap = x.manager.submanifold_map(x.coords, 3)
    feats, weight = x.feats.requires_grad_(True), torch.randn(27, 3, 5, requires_grad=True)
    sparse_conv(feats, weight, kmap, backend="torch").sum().backward()
    assert feats.grad is not None and weight.grad is not None


def test_an_unknown_backend_and_a_kernel_on_the_wrong_tensors_are_errors():
    k = CppKernel("x", __file__, "test kernel")
    with pytest.raises(ValueError, match="unknown backend 'gpu'"):
        k.for_backend("gpu")
    with pytest.raises(ValueError, match="takes CPU tensors"):
        k.for_backend("kernel", "cpu", usable=False)
    assert k.for_backend("torch") is None and k.for_backend("auto", "cpu", usable=False) is None
