"""Sparse convolution as gather - GEMM - scatter, with a hand-written backward.

For each kernel offset k the pairs (in_k, out_k) of the kernel map select
rows: ``out[out_k] += feats[in_k] @ W[k]``. Within one offset every input and
every output row appears at most once, so the scatter never collides; the
submanifold centre offset is the identity and is a plain matmul.

The backward re-walks the same pairs: ``grad_in[in_k] += grad_out[out_k] @
W[k]^T`` and ``grad_W[k] = feats[in_k]^T @ grad_out[out_k]``. Autograd
through the gathers would store every gathered block; this stores only the
inputs and the weight.

Two implementations of the same sums, chosen by ``backend``:

* ``"torch"``: ``index_select`` - ``mm`` - ``index_add_`` per offset; runs on
  any device (CUDA included).
* ``"kernel"``: the fused C++/OpenMP kernel (``csrc/sparse_conv_cpu.cpp``):
  from a cached (n_out, K) neighbour table (:meth:`KernelMap.table`), each
  thread computes whole blocks of output rows over all offsets, with no
  gathered blocks and no scatter pass; CPU, float32/float64.
* ``"auto"`` (default): ``"kernel"`` for CPU float tensors when the kernel
  builds (see :mod:`perfception.extension`), ``"torch"`` otherwise.

The two agree to floating-point rounding (only the order of sums differs).
"""

from __future__ import annotations

from pathlib import Path

import torch

from ...extension import CppKernel
from ...shapes import check_shape
from .kernel_map import KernelMap

_KERNEL = CppKernel(
    "perfception_sparse_conv_cpu",
    Path(__file__).with_name("csrc") / "sparse_conv_cpu.cpp",
    "fused CPU sparse-convolution kernel",
    headers=tuple(sorted((Path(__file__).with_name("csrc") / "sparse").glob("*.h"))),
)


def load_kernel(verbose: bool = False):
    """The compiled sparse-convolution module, or None if it cannot be built."""
    return _KERNEL.load(verbose)


def _kernel_for(t: torch.Tensor, backend: str):
    """The C++ module to use for tensor ``t`` under ``backend``, or None for
    the PyTorch path (:meth:`perfception.extension.CppKernel.for_backend`)."""
    usable = t.dtype in (torch.float32, torch.float64)
    return _KERNEL.for_backend(backend, t.device, usable, needs=f"CPU float32/float64 tensors ({t.dtype} given)")


def _start(x: torch.Tensor, w_centre: torch.Tensor | None, n_rows: int, width: int) -> torch.Tensor:
    """The PyTorch path's running sum: the identity offset's product ``x @
    w_centre`` (a plain matmul), or zeros (n_rows, width) when the map has none."""
    if w_centre is not None:
        return x @ w_centre
    return x.new_zeros(n_rows, width)


def conv_forward(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, backend: str = "auto") -> torch.Tensor:
    """(n_in, C_in) features, (K, C_in, C_out) weight -> (n_out, C_out)."""
    c_out = weight.shape[2]
    mod = _kernel_for(feats, backend)
    if mod is not None:
        out = feats.new_empty(kmap.n_out, c_out)
        mod.conv(out, feats.contiguous(), weight.contiguous(), kmap.table(mod))
        return out
    out = _start(feats, weight[kmap.identity] if kmap.identity >= 0 else None, kmap.n_out, c_out)
    for k in range(kmap.volume):
        if k == kmap.identity:
            continue
        i, o = kmap.in_idx[k], kmap.out_idx[k]
        if len(i) == 0:
            continue
        block = feats.index_select(0, i) @ weight[k]
        if kmap.outputs_disjoint:
            out.index_copy_(0, o, block)
        else:
            out.index_add_(0, o, block)
    return out


def conv_backward(
    feats: torch.Tensor,
    weight: torch.Tensor,
    kmap: KernelMap,
    grad_out: torch.Tensor,
    need_input: bool,
    need_weight: bool,
    backend: str = "auto",
):
    """Gradients of :func:`conv_forward` w.r.t. features and weight (None where not needed)."""
    grad_out = grad_out.contiguous()
    mod = _kernel_for(grad_out, backend)
    if mod is not None:
        grad_in = grad_w = None
        if need_input:
            # The transposed map's table: for each input row, the output rows it fed.
            grad_in = grad_out.new_empty(kmap.n_in, weight.shape[1])
            mod.conv(grad_in, grad_out, weight.transpose(1, 2).contiguous(), kmap.transposed().table(mod))
        if need_weight:
            grad_w = torch.zeros_like(weight)
            mod.weight_grad(grad_w, feats.contiguous(), grad_out, kmap.table(mod))
        return grad_in, grad_w
    centre = kmap.identity
    grad_in = (
        _start(grad_out, weight[centre].t() if centre >= 0 else None, kmap.n_in, weight.shape[1])
        if need_input
        else None
    )
    grad_w = torch.zeros_like(weight) if need_weight else None
    if need_weight and centre >= 0:
        grad_w[centre] = feats.t() @ grad_out
    for k in range(kmap.volume):
        if k == centre:
            continue
        i, o = kmap.in_idx[k], kmap.out_idx[k]
        if len(i) == 0:
            continue
        g = grad_out.index_select(0, o)
        if need_input:
            block = g @ weight[k].t()
            if kmap.inputs_disjoint:
                grad_in.index_copy_(0, i, block)
            else:
                grad_in.index_add_(0, i, block)
        if need_weight:
            torch.mm(feats.index_select(0, i).t(), g, out=grad_w[k])
    return grad_in, grad_w


class SparseConvFunction(torch.autograd.Function):
    """Autograd wrapper of :func:`conv_forward` / :func:`conv_backward`."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, backend: str = "auto") -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap, ctx.backend = kmap, backend
        return conv_forward(feats, weight, kmap, backend)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        gi, gw = conv_backward(
            feats, weight, ctx.kmap, grad_out, ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.backend
        )
        return gi, gw, None, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, backend: str = "auto") -> torch.Tensor:
    """Differentiable sparse convolution of ``feats`` through ``kmap`` (see the
    module docstring for ``backend``).

    Args:
        feats: (n_in, C_in) features of the map's input rows.
        weight: (K, C_in, C_out), K = the map's kernel volume (27 for 3^3).
        kmap: the (input row, output row) pairs per offset.
    Returns:
        (n_out, C_out) features of the map's output rows.

    On a 3^3 kernel with all weight on the centre offset, a submanifold
    convolution is a plain matrix product:

    >>> import torch
    >>> from perfception.learn.sparse.coords import CoordinateSet
    >>> from perfception.learn.sparse.kernel_map import submanifold_map
    >>> cs = CoordinateSet.build(torch.tensor([[0, 0, 0, 0], [0, 0, 0, 1], [0, 2, 2, 2]], dtype=torch.int32))
    >>> kmap = submanifold_map(cs, kernel_size=3)
    >>> w = torch.zeros(27, 2, 1); w[13] = torch.tensor([[1.0], [2.0]])
    >>> sparse_conv(torch.tensor([[1.0, 1], [2, 0], [0, 3]]), w, kmap, backend="torch").tolist()
    [[3.0], [2.0], [6.0]]
    """
    sizes = check_shape("sparse_conv", "feats", feats, (kmap.n_in, "C_in"))
    check_shape("sparse_conv", "weight", weight, (kmap.volume, "C_in", None), sizes)
    return SparseConvFunction.apply(feats, weight, kmap, backend)
