"""The lazily built C++ kernels: a kernel that cannot be built warns once and
leaves the PyTorch path running."""

import os
import shutil
import time

import pytest
import torch

from perfception.extension import CppKernel
from perfception.learn.sparse import _kernel as sparse_kernel
from perfception.learn.sparse import backend as sparse_backend
from perfception.learn.sparse.functional.conv import conv_forward
from perfception.learn.sparse.kernel_map import submanifold_map
from perfception.learn.sparse.manager import CoordinateManager
from perfception.radiance import _kernel as plenoxel_kernel


@pytest.mark.parametrize("kernel", [plenoxel_kernel.KERNEL, sparse_kernel.KERNEL], ids=["plenoxel", "sparse_conv"])
def test_each_kernel_builds_where_a_compiler_exists(kernel):
    # The product's fast paths: on a machine with g++ and ninja a kernel that
    # fails to build must fail the suite, not skip its tests and stay green.
    if os.environ.get("PERFCEPTION_NO_KERNEL"):
        pytest.skip("PERFCEPTION_NO_KERNEL is set: the PyTorch paths are under test")
    if not (shutil.which("g++") or shutil.which("c++")):
        pytest.skip("no C++ compiler here: the PyTorch paths run instead")
    assert kernel.load() is not None, f"the {kernel.what} did not build: {kernel.status()}"


def test_a_killed_build_s_lock_is_cleared(monkeypatch, tmp_path):
    # torch waits forever on a lock a killed build left; an old one is removed.
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    k = CppKernel("perfception_test_lock", tmp_path / "x.cpp", "test kernel")
    lock = tmp_path / k.build_name / "lock"
    lock.parent.mkdir()
    lock.write_text("")
    k._clear_stale_lock()
    assert lock.exists()  # fresh: maybe a live build
    os.utime(lock, (time.time() - 3600, time.time() - 3600))
    with pytest.warns(RuntimeWarning, match="stale build lock"):
        k._clear_stale_lock()
    assert not lock.exists()


def test_checkouts_and_environments_build_apart(tmp_path, monkeypatch):
    # Two trees (or two torch installs) must not share one build folder: ninja
    # would rebuild the other's kernel at every switch.
    a = CppKernel("perfception_test", tmp_path / "a" / "x.cpp", "test kernel")
    b = CppKernel("perfception_test", tmp_path / "b" / "x.cpp", "test kernel")
    assert a.build_name != b.build_name and a.build_name.startswith("perfception_test_")
    assert a.build_name == CppKernel("perfception_test", tmp_path / "a" / "x.cpp", "other").build_name
    before = a.build_name
    monkeypatch.setattr(torch, "__version__", "0.0.0")
    assert a.build_name != before  # another torch: another build


def test_disabled_by_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PERFCEPTION_NO_KERNEL", "1")
    k = CppKernel("perfception_test_disabled", tmp_path / "missing.cpp", "test kernel")
    assert k.load() is None
    assert "PERFCEPTION_NO_KERNEL" in k.status()


def test_a_kernel_that_does_not_compile_warns_and_returns_none(monkeypatch, tmp_path):
    monkeypatch.delenv("PERFCEPTION_NO_KERNEL", raising=False)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "build"))
    src = tmp_path / "broken.cpp"
    src.write_text("this is not C++;\n")
    k = CppKernel("perfception_test_broken", src, "test kernel")
    with pytest.warns(RuntimeWarning, match="test kernel could not be built"):
        assert k.load() is None
    assert k.status() != "ready" and k.load() is None  # tried once, remembered


def test_sparse_conv_falls_back_to_torch_without_the_kernel(monkeypatch, tmp_path):
    monkeypatch.setenv("PERFCEPTION_NO_KERNEL", "1")
    off = CppKernel("perfception_test_off", tmp_path / "x.cpp", "test kernel")
    monkeypatch.setattr(sparse_kernel, "KERNEL", off)
    monkeypatch.setattr(sparse_backend, "KERNEL", off)
    coords = torch.nonzero(torch.rand(1, 6, 6, 6, generator=torch.Generator().manual_seed(0)) < 0.4).int()
    kmap = submanifold_map(CoordinateManager().add(coords))
    x, w = torch.randn(kmap.n_in, 3, dtype=torch.float64), torch.randn(27, 3, 4, dtype=torch.float64)
    torch.testing.assert_close(conv_forward(x, w, kmap, "auto"), conv_forward(x, w, kmap, "torch"))
    with pytest.raises(RuntimeError, match="unavailable"):
        conv_forward(x, w, kmap, "kernel")
