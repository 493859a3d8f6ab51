"""Float32 linear layers on the CPU through oneDNN instead of torch's default BLAS (`cpu_float32_linear=onednn`).

torch runs float32 matmuls on x86 CPUs through MKL, which takes its AVX2 path on CPUs it does not recognise (AMD EPYC
with AVX-512 among them); oneDNN's float32 linear uses the CPU's widest kernels (1.9-2.0x MKL's rate on a 2-vCPU AMD
EPYC with AVX-512, 2026-12-25: `benchmarks/results/throughput/gemm_epyc_avx512_bf16.json`).

`linear(x, W, b, backend)` computes x W^T + b either way. The oneDNN route covers the forward pass and both gradients
of the backward pass (dx = g W, dW = (x^T g)^T, each again a oneDNN linear), so second derivatives (the gradient
penalty) go through it too. It steps aside, to `torch.nn.functional.linear`, outside float32 CPU matrices (autocast
regions, other dtypes and devices) and for products of fewer than `MIN_MACS` multiply-adds (one observation to act
on, a one-unit head), where a oneDNN call's fixed cost is of the order of the product itself. Float results differ
from MKL's in the last bits (another summation order).

Eager passes use a `torch.autograd.Function`. Inside torch.compile the route is an opaque custom op,
`lerobot_sd2ail::onednn_linear` (registered by `set_backend`): TorchInductor's own lowering of oneDNN's linear expects
a prepacked weight. Modules take the route through their `linear_backend` attribute, which `set_backend` sets.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_sd2ail import internals

LINEAR_BACKENDS = ("aten", "onednn")
MIN_MACS = 2**19  # rows x in x out below this: torch's BLAS


def onednn_available() -> bool:
    """Whether this torch build can run the oneDNN route (a build with oneDNN and its linear op)."""
    return torch.backends.mkldnn.is_available() and internals.has_onednn_linear()


def _grads(op: Callable[[Tensor, Tensor, Tensor | None], Tensor], needs: tuple[bool, ...], x: Tensor, weight: Tensor,
           has_bias: bool, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
    """(dL/dx, dL/dW, dL/db) of y = x W^T + b: g W, (x^T g)^T, sum of g over rows; each product through `op` (x^T g
    rather than g^T x: with a narrow x, e.g. the first layer's 24 inputs, oneDNN runs it faster that way round)."""
    grad_x = op(grad, weight.t(), None) if needs[0] else None
    grad_w = op(x.t(), grad.t(), None).t() if needs[1] else None
    grad_b = grad.sum(0) if has_bias and needs[2] else None
    return grad_x, grad_w, grad_b


class _OneDNNLinear(torch.autograd.Function):
    """y = x W^T + b through oneDNN; its backward is built from this function, so it is differentiable again."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return internals.onednn_linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        return _grads(_OneDNNLinear.apply, ctx.needs_input_grad, x, weight, ctx.has_bias, grad)


@functools.cache
def _register_compiled_op() -> None:
    """The custom op torch.compile sees (`torch.ops.lerobot_sd2ail.onednn_linear`): opaque to TorchInductor, with the
    same backward."""

    @torch.library.custom_op("lerobot_sd2ail::onednn_linear", mutates_args=(),
                             schema="(Tensor x, Tensor weight, Tensor? bias) -> Tensor")
    def onednn_linear(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        return internals.onednn_linear(x, weight, bias)

    @onednn_linear.register_fake
    def _(x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        return x.new_empty((x.shape[0], weight.shape[0]))

    def setup_context(ctx, inputs: tuple, output: Tensor) -> None:
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        return _grads(onednn_linear, ctx.needs_input_grad, x, weight, ctx.has_bias, grad)

    onednn_linear.register_autograd(backward, setup_context=setup_context)


def _routed(x: Tensor, weight: Tensor) -> bool:
    return (x.dim() == 2 and x.shape[0] * x.shape[1] * weight.shape[0] >= MIN_MACS and x.device.type == "cpu"
            and x.dtype == torch.float32 and weight.dtype == torch.float32 and not torch.is_autocast_enabled("cpu"))


def linear(x: Tensor, weight: Tensor, bias: Tensor | None, backend: str = "aten") -> Tensor:
    """x W^T + b for x (rows, in), W (out, in), b (out,) or None; through oneDNN where `backend` is "onednn", x is a
    float32 CPU matrix outside autocast and the product has at least MIN_MACS multiply-adds."""
    if backend != "onednn" or not _routed(x, weight):
        return F.linear(x, weight, bias)
    if torch.compiler.is_compiling():
        return torch.ops.lerobot_sd2ail.onednn_linear(x, weight, bias)
    return _OneDNNLinear.apply(x, weight, bias)


def ensemble_linear(x: Tensor, weight: Tensor, bias: Tensor, backend: str = "aten") -> Tensor:
    """b_e + x_e W_e for each ensemble member e: x (E, rows, in), W (E, in, out), b (E, 1, out); one batched matmul,
    or one `linear` per member on the oneDNN route."""
    if backend != "onednn" or not _routed(x[0], weight[0].t()):
        return torch.baddbmm(bias, x, weight)
    return torch.stack([linear(x[e], weight[e].t(), bias[e, 0], backend) for e in range(x.shape[0])])


class Linear(nn.Linear):
    """nn.Linear (same parameters and state dict) whose product goes through `linear` on its `linear_backend`."""

    linear_backend: str = "aten"

    def forward(self, x: Tensor) -> Tensor:
        return linear(x, self.weight, self.bias, self.linear_backend)


def set_backend(module: nn.Module, backend: str) -> None:
    """Route every submodule of `module` that has a `linear_backend` attribute (this module's Linear, the critics'
    EnsembleLinear, the noise predictor's first layer) through `backend`."""
    if backend not in LINEAR_BACKENDS:
        raise ValueError(f"cpu_float32_linear must be one of {LINEAR_BACKENDS}, got '{backend}'")
    if backend == "onednn":
        _register_compiled_op()
    for sub in module.modules():
        if hasattr(sub, "linear_backend"):
            sub.linear_backend = backend
