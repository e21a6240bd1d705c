"""Our C++ operators for member-batched layers, compiled on first use.

- ``bias_elu(z, bias)`` (``dense_layers.cpp``) = ``elu(z + bias)`` for z [M, N, H] and bias [M, 1, H],
  with its own autograd node: the forward and the backward are one memory pass each, where
  torch's ``baddbmm`` + ``elu`` take four and evaluate expm1 twice.
- ``dense_elu(x, weight, bias)`` (``dense_layers.cpp``) = ``bias_elu(bmm(x, weight), bias)``, bit for bit,
  for a whole hidden layer: member by member, so that the pre-activations and the gradients stay in
  the cache between the matrix products and the activation (forward and backward one op each).
- ``dense_relu(x, weight, bias)`` (``dense_layers.cpp``) = ``relu(baddbmm(bias, x, weight))``, bit for
  bit, the same for a ReLU layer (the energy models).
- ``dense_linear(x, weight, bias)`` (``dense_layers.cpp``) = ``baddbmm(bias, x, weight)``, bit for bit,
  for a last layer wider than ``NARROW_MAX``, with the same loops.
- ``narrow_linear(x, weight, bias)`` (``narrow_linear.cpp``) = ``baddbmm(bias, x, weight)`` for
  x [M, N, K], weight [M, K, O <= 4], bias [M, 1, O]: a network's last layer, whose narrow
  matrix products (forward and backward) MKL runs slowly; same bits as MKL.
- ``mlp_elu`` / ``mlp_relu(x, w1, b1, w2, b2, w3, b3)`` (``dense_mlp.cpp``): a whole network of two
  hidden layers, the composition of the layer operators above bit for bit, member by member, so that
  a member's activations and gradients stay in cache from one layer to the next (forward and backward).
  The per-member loops of all these operators are in ``member_kernels.h``.
- ``cross_entropy_rows(logits, target)`` (``cross_entropy.cpp``) = ``F.cross_entropy(logits, target,
  reduction="none")`` bit for bit for fewer than 16 classes, with the rows in the lanes of a vector
  (torch's kernels use 2 of 16 lanes on two classes), forward and backward one pass each.

All float32. The build (torch's C++ extension loader, g++ and ninja) happens once per machine and
source version, in torch's extension cache (``TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions``); later processes only load it.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

SOURCES = [Path(__file__).with_name(name) for name in ("dense_layers.cpp", "narrow_linear.cpp", "dense_mlp.cpp", "cross_entropy.cpp")]
HEADERS = [Path(__file__).with_name("member_kernels.h")]
EXTENSION = f"icil_fused_{torch.backends.cpu.get_cpu_capability().lower()}"
"""Named by the CPU's vector capability: a cache shared by machines of different CPUs keeps one
-march=native build for each."""
CFLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-ffp-contract=off", "-fno-fast-math"]
"""-ffp-contract=off keeps every multiply and add separately rounded (fused multiply-adds only where
the source asks for one with std::fma, which rounds once on any CPU), so the vector width that
-march=native picks does not change results."""


def _headers_flag() -> str:
    """A define naming the headers' content: torch's loader rebuilds when sources or flags change,
    and does not read the headers the sources include."""
    digest = hashlib.sha256(b"".join(p.read_bytes() for p in HEADERS)).hexdigest()[:16]
    return f"-DICIL_HEADERS_{digest}"


NARROW_MAX = 4
"""Widest output ``narrow_linear`` takes."""

TORCH_KERNELS_AVX512 = torch.backends.cpu.get_cpu_capability() == "AVX512"
"""Whether torch runs its AVX-512 kernels, whose exp and log (SLEEF's 16-lane ones) ``cross_entropy_rows``
calls; with others, ``cross_entropy`` is torch's."""

_loaded = False


def _ensure_ninja_on_path() -> None:
    """torch's loader runs ``ninja`` from PATH; the one pip installed sits beside this Python."""
    if shutil.which("ninja") is None:
        os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")


def load() -> None:
    """Build (first time only) and load the operators ``torch.ops.icil.bias_elu``, ``dense_elu``,
    ``dense_relu``, ``dense_linear``, ``narrow_linear``, ``mlp_elu``, ``mlp_relu`` and
    ``cross_entropy_rows``."""
    global _loaded
    if _loaded:
        return
    from torch.utils.cpp_extension import load as load_extension

    _ensure_ninja_on_path()
    try:
        load_extension(name=EXTENSION, sources=[str(p) for p in SOURCES], extra_cflags=[*CFLAGS, _headers_flag()],
                       is_python_module=False, verbose=False)
    except (RuntimeError, OSError) as err:
        names = ", ".join(str(p) for p in SOURCES)
        raise RuntimeError(f"could not build the fused kernels {names} (needs g++ and ninja): {err}") from err
    _loaded = True


def bias_elu(z: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """elu(z + bias): z [M, N, H], bias [M, 1, H] -> [M, N, H] (float32)."""
    load()
    return torch.ops.icil.bias_elu(z, bias)


DENSE_ACTIVATIONS = ("elu", "relu", "linear")
"""Activations of the dense layer operators ("linear": none)."""


def dense_op(activation: str):
    """The dense layer operator ``torch.ops.icil.dense_<activation>``, loaded: (x [M, N, K],
    weight [M, K, H], bias [M, 1, H]) -> activation(x @ weight + bias) [M, N, H] (float32)."""
    if activation not in DENSE_ACTIVATIONS:
        raise ValueError(f"no dense operator for {activation!r}; choose from {DENSE_ACTIVATIONS}")
    load()
    return getattr(torch.ops.icil, f"dense_{activation}")


def narrow_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """x @ weight + bias: x [M, N, K], weight [M, K, O <= NARROW_MAX], bias [M, 1, O] -> [M, N, O] (float32)."""
    load()
    return torch.ops.icil.narrow_linear(x, weight, bias)


NETWORK_ACTIVATIONS = ("elu", "relu")
"""Hidden activations of the whole-network operators."""


def network_op(activation: str):
    """The whole-network operator ``torch.ops.icil.mlp_<activation>`` for two hidden layers, loaded, or
    None for an activation without one: (x [M, N, K], w1 [M, K, H1], b1 [M, 1, H1], w2 [M, H1, H2],
    b2 [M, 1, H2], w3 [M, H2, O], b3 [M, 1, O]) -> [M, N, O] (float32)."""
    if activation not in NETWORK_ACTIVATIONS:
        return None
    load()
    return getattr(torch.ops.icil, f"mlp_{activation}")


def cross_entropy(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-row cross entropy ``F.cross_entropy(logits, target, reduction="none")``: logits [R, C] (float32),
    target int64 [R] -> [R], with torch's results bit for bit (``cross_entropy_rows``; torch's op on CPUs
    whose torch kernels are not AVX-512). First derivatives are torch's bits too; a graph that
    differentiates through it twice (IRMv1's penalty) calls ``F.cross_entropy``, since the two
    gradients would be summed in another order than torch sums them."""
    if not TORCH_KERNELS_AVX512:
        return F.cross_entropy(logits, target, reduction="none")
    load()
    return torch.ops.icil.cross_entropy_rows(logits, target)
