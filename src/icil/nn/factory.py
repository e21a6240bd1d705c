"""The network factory: every network of every method, from its description in params.yaml.

A network maps inputs of a shape to outputs of a shape for M members (C copies each):

- vector -> vector: an MLP (:class:`icil.nn.batched.BatchedMLP`) of the description's hidden
  widths and activation, the last layer linear;
- frame [C, H, W] -> vector: the task's convolutional encoder (``envs.<task>.encoder``), then the MLP;
- vector -> frame: the MLP to the decoder's start size, then the task's transposed convolutions
  (``envs.<task>.decoder``) back to the frame.

Extra vector inputs (an action's one-hot beside an observation) join after the encoder. A
description that does not fit the shapes raises :class:`icil.config.ConfigError` naming the key.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from icil.config import ConfigError, DecoderConfig, EncoderConfig, NetworkConfig
from icil.nn.batched import BatchedMLP
from icil.nn.conv import ConvEncoder, DeconvDecoder, conv_output_size, deconv_output_size

Shape = tuple[int, ...]


def is_frame(shape: Sequence[int]) -> bool:
    """A frame [C, H, W] (else a vector [D])."""
    return len(shape) == 3


def check_encoder(frame: Shape, encoder: EncoderConfig | None, key: str) -> None:
    """The encoder ``key`` can read frames of shape ``frame`` (or raise ConfigError naming it)."""
    if encoder is None:
        raise ConfigError(f"params.yaml key '{key}': the observations are frames {list(frame)}; "
                          "describe their convolutional encoder there")
    lengths = {len(encoder.channels), len(encoder.kernels), len(encoder.strides)}
    if len(lengths) != 1 or not encoder.channels:
        raise ConfigError(f"params.yaml key '{key}': channels, kernels and strides need one entry per layer")
    h, w = frame[1:]
    for i, (k, s) in enumerate(zip(encoder.kernels, encoder.strides)):
        if k < 1 or s < 1 or k > min(h, w):
            raise ConfigError(f"params.yaml key '{key}.kernels[{i}]': kernel {k} (stride {s}) does not fit "
                              f"a {h}x{w} map at layer {i} of frames {list(frame)}")
        h, w = conv_output_size(h, k, s), conv_output_size(w, k, s)


def decoder_output(decoder: DecoderConfig) -> tuple[int, int]:
    """Height and width a decoder reaches."""
    h, w = decoder.start[1:]
    for k, s in zip(decoder.kernels, decoder.strides):
        h, w = deconv_output_size(h, k, s), deconv_output_size(w, k, s)
    return h, w


def check_decoder(frame: Shape, decoder: DecoderConfig | None, key: str) -> None:
    """The decoder ``key`` reaches frames of shape ``frame`` (or raise ConfigError naming it)."""
    if decoder is None:
        raise ConfigError(f"params.yaml key '{key}': a network predicts frames {list(frame)}; "
                          "describe its transposed-convolution decoder there")
    if len(decoder.start) != 3 or min(decoder.start) < 1:
        raise ConfigError(f"params.yaml key '{key}.start': need [channels, height, width], got {decoder.start}")
    if len(decoder.kernels) != len(decoder.channels) + 1 or len(decoder.strides) != len(decoder.kernels):
        raise ConfigError(f"params.yaml key '{key}': need one kernel and stride per transposed convolution "
                          "(len(channels) + 1, the last to the frame's channels)")
    reached = decoder_output(decoder)
    if reached != tuple(frame[1:]):
        raise ConfigError(f"params.yaml key '{key}': the decoder reaches {reached[0]}x{reached[1]}, "
                          f"not the frame's {frame[1]}x{frame[2]}")


class MemberNetwork(nn.Module):
    """M members' (C copies each) networks ``in_shape -> out_shape``, see the module doc.

    forward(x [G, B, *in_shape], extra [G, B, extra_in] or None) -> [G, B, *out_shape], G = M * C.
    """

    def __init__(self, in_shape: Shape, out_shape: Shape, spec: NetworkConfig, generators: Sequence[torch.Generator],
                 *, copies: int = 1, extra_in: int = 0, encoder: EncoderConfig | None = None,
                 decoder: DecoderConfig | None = None, encoder_key: str = "encoder", decoder_key: str = "decoder"):
        super().__init__()
        self.in_shape, self.out_shape, self.extra_in = tuple(in_shape), tuple(out_shape), extra_in
        copy_generators = [g for g in generators for _ in range(copies)]
        self.encoder: ConvEncoder | None = None
        self.decoder: DeconvDecoder | None = None
        if is_frame(in_shape):
            check_encoder(self.in_shape, encoder, encoder_key)
            self.encoder = ConvEncoder(in_shape, encoder.channels, encoder.kernels, encoder.strides, encoder.features,
                                       encoder.activation, copy_generators, copies)
            mlp_in = encoder.features
        else:
            mlp_in = math.prod(in_shape)
        if is_frame(out_shape):
            check_decoder(self.out_shape, decoder, decoder_key)
            mlp_out = math.prod(decoder.start)
        else:
            mlp_out = math.prod(out_shape)
        self.mlp = BatchedMLP(mlp_in + extra_in, mlp_out, spec.hidden, spec.activation, generators, copies)
        if is_frame(out_shape):
            self.decoder = DeconvDecoder(decoder.start, decoder.channels, decoder.kernels, decoder.strides,
                                         out_shape[0], decoder.activation, copy_generators, copies)

    def forward(self, x: torch.Tensor, extra: torch.Tensor | None = None, frozen: bool = False,
                twice_differentiable: bool = False) -> torch.Tensor:
        """``frozen``: the parameters as constants (gradients reach the inputs only), for a loss term that
        must not update this network; it then skips their gradients' arithmetic. ``twice_differentiable``:
        a gradient of the output will be differentiated again (:func:`icil.nn.accel.member_mlp`)."""
        g, b = x.shape[:2]
        convolutional = self.encoder is not None or self.decoder is not None
        with _frozen(self) if frozen and convolutional else contextlib.nullcontext():
            v = self.encoder(x) if self.encoder is not None else x.reshape(g, b, -1)
            if extra is not None:
                v = torch.cat([v, extra], -1)
            v = self.mlp(v, frozen, twice_differentiable)
            if self.decoder is not None:
                return self.decoder(v)
        return v.reshape(g, b, *self.out_shape)


@contextlib.contextmanager
def _frozen(net: MemberNetwork) -> Iterator[None]:
    """The convolutional parts' parameters as constants inside (the MLP takes ``frozen`` itself)."""
    convs = [p for part in (net.encoder, net.decoder) if part is not None for p in part.parameters()]
    before = [p.requires_grad for p in convs]
    for p in convs:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(convs, before):
            p.requires_grad_(flag)
