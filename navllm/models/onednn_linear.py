"""fp32 linear layers through oneDNN on the CPU: `route_linears(module)`.

PyTorch's CPU `nn.Linear` calls MKL's sgemm, which on AMD CPUs takes a generic code path: at
this project's shapes (a few hundred rows of width 128-512) it reaches ~40% of what oneDNN's
fp32 matmul does on the same core (`python -m navllm.bench linear` prints both). oneDNN is
PyTorch's own CPU kernel library (it already runs every convolution); `_linear_pointwise` is
its linear op, the one torch.compile's CPU backend emits. Both compute in fp32; they differ in
the order of the additions, so outputs differ in the last bits, as between CPU instruction sets.

A routed layer takes oneDNN for float32 CPU inputs of at least `MIN_ROWS` rows and `MIN_WIDTH`
features, outside autocast, forward and backward; anything else (CUDA, bf16, a batch of a few
rows, where the library call costs more than the product) goes to `F.linear` as before. The
IL policy is not routed: its layers are thin, and its update ran slower routed.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

MIN_ROWS = 96   # below this, MKL's call is cheaper (measured at widths 128-512, one thread)
MIN_WIDTH = 64  # inputs this narrow (a 2-d GPS embedding) gain nothing


def _onednn(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """x @ weight.T (+ bias) by oneDNN: x (..., in), weight (out, in)."""
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")


class _OneDNNLinear(torch.autograd.Function):
    """y = x W^T + b, with the backward's two products by oneDNN too."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return _onednn(x, weight, bias)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad2 = grad.reshape(-1, grad.shape[-1])
        grad_x = grad_w = grad_b = None
        # transposed views, not copies: oneDNN reads the strides (a copy costs more than the product)
        if ctx.needs_input_grad[0]:  # grad W = grad @ (W^T)^T
            grad_x = _onednn(grad2, weight.t(), None).view(x.shape)
        if ctx.needs_input_grad[1]:  # grad^T x = grad^T @ (x^T)^T
            grad_w = _onednn(grad2.t(), x.reshape(-1, x.shape[-1]).t(), None)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_b = grad2.sum(0)
        return grad_x, grad_w, grad_b


def available() -> bool:
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """F.linear, by oneDNN where it is the faster (see the module docstring)."""
    if (x.device.type == "cpu" and x.dtype == weight.dtype == torch.float32 and x.dim() >= 2
            and x.shape[-1] >= MIN_WIDTH and x.numel() >= MIN_ROWS * x.shape[-1]
            and not torch.is_autocast_enabled("cpu")):
        if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad
                                        or (bias is not None and bias.requires_grad)):
            return _OneDNNLinear.apply(x, weight, bias)
        return _onednn(x, weight, bias)  # nothing to differentiate: no autograd node's overhead
    return F.linear(x, weight, bias)


class RoutedLinear(nn.Linear):
    """nn.Linear computing through `linear`: the same parameters and state dict."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return linear(x, self.weight, self.bias)


def route_linears(module: nn.Module) -> nn.Module:
    """Every nn.Linear in `module` becomes a RoutedLinear (in place; returns `module`). A no-op
    where this PyTorch build has no oneDNN. Each model class of navllm routes itself when built,
    so a layer computes alike whichever process or code path built it."""
    if available():
        for layer in module.modules():
            if type(layer) is nn.Linear:  # subclasses (LoRA's, quantised ones) keep their own forward
                layer.__class__ = RoutedLinear
    return module
