"""Member-batched convolutional encoder and transposed-convolution decoder (frames [C, H, W]).

The member axis rides on grouped convolutions: M members' frames of one batch row sit side by side
as M * C channels, and a convolution with ``groups=M`` applies member m's filters to member m's
channels only. This is the conventional way to batch many small CNNs in one call (on CPU oneDNN and
on CUDA cuDNN run grouped convolutions as one kernel); ``torch.func.vmap`` over ``conv2d`` lowers to
the same grouped convolution, with more machinery around it, and ``torch.compile`` would add minutes
of compilation to every stage start for networks this small. Layout inside: [B, M*C, H, W].
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from icil.nn.batched import uniform_members

ACTIVATION_FUNCTIONS = {"elu": F.elu, "relu": F.relu, "tanh": torch.tanh}


def conv_output_size(size: int, kernel: int, stride: int) -> int:
    """Height or width after a convolution without padding."""
    return (size - kernel) // stride + 1


def deconv_output_size(size: int, kernel: int, stride: int) -> int:
    """Height or width after a transposed convolution without padding."""
    return (size - 1) * stride + kernel


class MemberConv(nn.Module):
    """G independent conv layers (or transposed conv layers): weight [G, out, in, k, k] (transposed:
    [G, in, out, k, k]), bias [G, out]; initialised like torch's layers, layer g from ``generators[g]``.
    With ``copies`` = C > 1 the G = M * C layers are stored [M, C, ...], so that every parameter carries
    the member axis first (a member's weights are row m, as in :class:`icil.nn.batched.BatchedLinear`)."""

    def __init__(self, in_channels: int, out_channels: int, kernel: int, stride: int,
                 generators: Sequence[torch.Generator], transposed: bool = False, copies: int = 1):
        super().__init__()
        self.in_channels, self.out_channels, self.kernel, self.stride = in_channels, out_channels, kernel, stride
        self.transposed = transposed
        shape = (in_channels, out_channels, kernel, kernel) if transposed else (out_channels, in_channels, kernel, kernel)
        bound = 1.0 / math.sqrt(shape[1] * kernel * kernel)  # torch's fan_in: weight.size(1) * k * k
        weights, biases = [], []
        for g in generators:
            weights.append(uniform_members(shape, bound, [g])[0])
            biases.append(uniform_members((out_channels,), bound, [g])[0])
        self.groups, self.shape = len(generators), shape
        self.weight = nn.Parameter(member_major(torch.stack(weights), copies))
        self.bias = nn.Parameter(member_major(torch.stack(biases), copies))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B, G*in, H, W] -> [B, G*out, H', W']."""
        m = self.groups
        weight = self.weight.reshape(-1, *self.shape[1:])
        bias = self.bias.reshape(-1)
        if self.transposed:
            return F.conv_transpose2d(x, weight, bias, stride=self.stride, groups=m)
        return F.conv2d(x, weight, bias, stride=self.stride, groups=m)


def member_major(stacked: torch.Tensor, copies: int) -> torch.Tensor:
    """[M*C, ...] -> [M, C, ...] (unchanged for C = 1)."""
    return stacked if copies == 1 else stacked.reshape(-1, copies, *stacked.shape[1:])


def _to_channels(x: torch.Tensor) -> torch.Tensor:
    """[M, B, C, H, W] -> [B, M*C, H, W]."""
    m, b, c, h, w = x.shape
    return x.permute(1, 0, 2, 3, 4).reshape(b, m * c, h, w)


def _from_channels(x: torch.Tensor, m: int) -> torch.Tensor:
    """[B, M*C, H, W] -> [M, B, C, H, W]."""
    b, mc, h, w = x.shape
    return x.reshape(b, m, mc // m, h, w).permute(1, 0, 2, 3, 4)


class ConvEncoder(nn.Module):
    """Frames [G, B, C, H, W] -> features [G, B, F]: conv layers with an activation after each, then one
    dense layer of F units with the activation (appendix E.2's image encoder); G = M * ``copies``."""

    def __init__(self, frame: Sequence[int], channels: Sequence[int], kernels: Sequence[int], strides: Sequence[int],
                 features: int, activation: str, generators: Sequence[torch.Generator], copies: int = 1):
        super().__init__()
        c, h, w = frame
        layers = []
        for out, k, s in zip(channels, kernels, strides):
            layers.append(MemberConv(c, out, k, s, generators, copies=copies))
            c, h, w = out, conv_output_size(h, k, s), conv_output_size(w, k, s)
        self.convs = nn.ModuleList(layers)
        self.flat_size = c * h * w
        bound = 1.0 / math.sqrt(self.flat_size)
        self.dense_weight = nn.Parameter(member_major(uniform_members((self.flat_size, features), bound, generators),
                                                      copies))
        self.dense_bias = nn.Parameter(member_major(uniform_members((1, features), bound, generators), copies))
        self.act = ACTIVATION_FUNCTIONS[activation]
        self.features = features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        m, b = x.shape[:2]
        z = _to_channels(x)
        for conv in self.convs:
            z = self.act(conv(z))
        flat = _from_channels(z, m).reshape(m, b, self.flat_size)
        weight = self.dense_weight.reshape(m, self.flat_size, self.features)
        return self.act(torch.baddbmm(self.dense_bias.reshape(m, 1, self.features), flat, weight))


class DeconvDecoder(nn.Module):
    """Vectors [G, B, F] -> frames [G, B, C, H, W]: the vector reshaped to ``start`` = [C0, H0, W0], then
    transposed convolutions with the activation before each, the last linear with the frame's channels;
    G = M * ``copies``."""

    def __init__(self, start: Sequence[int], channels: Sequence[int], kernels: Sequence[int], strides: Sequence[int],
                 frame_channels: int, activation: str, generators: Sequence[torch.Generator], copies: int = 1):
        super().__init__()
        self.start = tuple(start)
        sizes = [start[0], *channels, frame_channels]
        self.deconvs = nn.ModuleList(MemberConv(i, o, k, s, generators, transposed=True, copies=copies)
                                     for i, o, k, s in zip(sizes[:-1], sizes[1:], kernels, strides))
        self.act = ACTIVATION_FUNCTIONS[activation]

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        m, b = v.shape[:2]
        z = self.act(_to_channels(v.reshape(m, b, *self.start)))
        for i, deconv in enumerate(self.deconvs):
            z = deconv(z)
            if i < len(self.deconvs) - 1:
                z = self.act(z)
        return _from_channels(z, m)
