"""Our CPU operators: an optional accelerator of member-batched MLPs, never a requirement.

``member_mlp`` (``member_mlp.cpp``) runs a whole MLP member by member, forward and backward, so a
member's activations stay in cache between layers; torch's operators (``baddbmm`` and the
activation, layer by layer over all members) compute the same function and are the reference
and the fallback. The two agree to float rounding (tested with a tolerance), not bit for bit.

Which one runs is ``runtime.operators`` (not a DVC parameter: it moves results only by rounding):

- ``torch``: torch's operators everywhere.
- ``ours``: ours where they apply (float32 CPU tensors), or the stage stops if they cannot build.
- ``auto`` (default): ours if they build on this machine and pass a self-check against torch's;
  otherwise torch's, with one warning (a missing compiler, a failed build, a CPU the loops were
  not built for: each falls back).

The choice is made once per stage (:func:`configure`) and handed to worker processes through the
environment variable :data:`ENV_VAR`, so that workers neither build again nor warn again.
The build (torch's C++ extension loader, g++ and ninja) happens once per virtual environment and
source version, in ``<venv>/torch_extensions``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("member_mlp.cpp")
MODES = ("auto", "ours", "torch")
ENV_VAR = "ICIL_OPERATORS"
"""Set to ``ours`` or ``torch`` once the choice is made; a user may set it to any of :data:`MODES`."""
CFLAGS = ["-O3", "-march=native", "-ffp-contract=fast"]
"""-march=native lets the compiler pick the vector instructions of the CPU it builds on (the
loops are written with GCC's portable vector extensions); the build is named by that CPU."""
ACTIVATIONS = {"elu": 0, "relu": 1, "tanh": 2}
SELF_CHECK_TOLERANCE = 1e-4
"""Largest relative difference to torch's operators the self-check accepts (float32 rounding of
sums of 64 terms is ~1e-6)."""

_choice: str | None = None  # "ours" or "torch", once resolved in this process
_reason = ""


class OperatorsUnavailable(RuntimeError):
    """``runtime.operators: ours`` was asked for and our operators cannot run here."""


def _extension_name() -> str:
    """The build's name: the capability, and a digest of the source, the flags and the source's path (two
    clones sharing one virtual environment build once each instead of rebuilding over each other)."""
    key = SOURCE.read_bytes() + " ".join(CFLAGS).encode() + str(SOURCE.resolve()).encode()
    digest = hashlib.sha256(key).hexdigest()[:12]
    return f"icil_accel_{torch.backends.cpu.get_cpu_capability().lower()}_{digest}"


def _build_directory() -> Path:
    """One build folder per virtual environment, so clones of the project do not share locks."""
    folder = Path(sys.prefix) / "torch_extensions"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _build() -> None:
    """Compile and load the operators (raises on any failure)."""
    from torch.utils.cpp_extension import load as load_extension

    if shutil.which("ninja") is None:  # the one pip installed sits beside this Python
        os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")
    if shutil.which(os.environ.get("CXX", "c++")) is None:
        raise RuntimeError(f"no C++ compiler ({os.environ.get('CXX', 'c++')}) on PATH")
    name = _extension_name()
    folder = _build_directory() / name
    folder.mkdir(exist_ok=True)
    with build_guard(folder):
        load_extension(name=name, sources=[str(SOURCE)], extra_cflags=CFLAGS, build_directory=str(folder),
                       is_python_module=False, verbose=False)


@contextlib.contextmanager
def build_guard(folder: Path) -> Iterator[None]:
    """Hold our lock on ``folder`` while torch builds or loads there. torch's own build lock is a plain
    file that waits without end once a killed build left it; ours is an ``flock``, which the kernel
    releases when its holder dies. So while we hold ours no live process builds here, and a torch lock
    that exists was left by a killed build: it is removed at once, with a warning."""
    import fcntl

    with open(folder / "icil.flock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)  # waits for a live build only
        stale = folder / "lock"
        if stale.exists():
            warnings.warn(f"icil: removing a stale build lock {stale} (a build of our operators was killed)",
                          stacklevel=3)
            stale.unlink(missing_ok=True)
        yield


def _self_check() -> None:
    """Our MLP against torch's on random members (forward and every gradient); raises if they differ.
    Runs with gradients on whatever mode the caller is in (a first use under ``inference_mode``)."""
    with torch.inference_mode(False), torch.enable_grad():
        _compare_with_torch()


def _compare_with_torch() -> None:
    gen = torch.Generator().manual_seed(0)
    for act in ACTIVATIONS:
        sizes = [7, 64, 33, 3]
        x = torch.randn(3, 21, sizes[0], generator=gen, requires_grad=True)
        weights = [(torch.randn(3, i, o, generator=gen) / i**0.5).requires_grad_() for i, o in zip(sizes, sizes[1:])]
        biases = [torch.randn(3, 1, o, generator=gen).requires_grad_() for o in sizes[1:]]
        grad = torch.randn(3, 21, sizes[-1], generator=gen)
        ours = _MemberMLP.apply(x, act, len(weights), *weights, *biases)
        ref = reference_mlp(x, weights, biases, act)
        params = [x, *weights, *biases]
        for a, b in zip([ours, *torch.autograd.grad(ours, params, grad)], [ref, *torch.autograd.grad(ref, params, grad)]):
            err = float(((a - b).abs().max() / (b.abs().max() + 1e-12)).detach())
            if not err <= SELF_CHECK_TOLERANCE:
                raise RuntimeError(f"self-check failed for {act}: relative difference {err:.2e} to torch's operators")


def configure(mode: str) -> str:
    """Resolve ``runtime.operators`` for this process and its workers; returns ``ours`` or ``torch``.

    ``auto``: ours if they build and pass the self-check, otherwise torch's with one warning.
    ``ours``: raises :class:`OperatorsUnavailable` if they cannot run. A mode set in
    :data:`ENV_VAR` by a parent process is taken as it is."""
    global _choice, _reason
    if mode not in MODES:
        raise ValueError(f"runtime.operators: {mode!r} is not one of {list(MODES)}")
    if mode == "torch":
        _choice, _reason = "torch", "runtime.operators: torch"
    else:
        try:
            _build()
            _self_check()
            _choice, _reason = "ours", f"built for {torch.backends.cpu.get_cpu_capability()}"
        except Exception as err:  # a failed build raises several types; every one falls back
            _reason = f"{type(err).__name__}: {str(err).strip().splitlines()[-1] if str(err).strip() else ''}"
            if mode == "ours":
                raise OperatorsUnavailable(f"runtime.operators: ours, but our CPU operators cannot run here ({_reason}); "
                                           "set runtime.operators: auto or torch") from None
            warnings.warn(f"icil: our CPU operators are off ({_reason}); running torch's operators "
                          "(results agree to float rounding; runtime.operators: torch silences this)", stacklevel=2)
            _choice = "torch"
    os.environ[ENV_VAR] = _choice
    return _choice


def choice() -> str:
    """``ours`` or ``torch``: the operators this process runs (resolving :data:`ENV_VAR`, default auto)."""
    if _choice is None:
        configure(os.environ.get(ENV_VAR, "auto"))
    return _choice  # type: ignore[return-value]


def reason() -> str:
    """Why :func:`choice` is what it is (for logs and metadata)."""
    choice()
    return _reason


@contextlib.contextmanager
def torch_operators() -> Iterator[None]:
    """Inside, every network runs torch's operators (for torch's FLOP counter, and comparisons)."""
    global _choice
    before = choice()
    _choice = "torch"
    try:
        yield
    finally:
        _choice = before


def reset() -> None:
    """Forget the choice (tests): the next :func:`choice` resolves it again."""
    global _choice, _reason
    _choice, _reason = None, ""
    os.environ.pop(ENV_VAR, None)


def applies(x: torch.Tensor, activation: str) -> bool:
    """Whether ``member_mlp`` runs for input ``x``: our operators chosen, a float32 CPU tensor."""
    return x.device.type == "cpu" and x.dtype == torch.float32 and activation in ACTIVATIONS and choice() == "ours"


def reference_mlp(x: torch.Tensor, weights: list[torch.Tensor], biases: list[torch.Tensor], activation: str) -> torch.Tensor:
    """torch's operators: ``act(x @ W_l + b_l)`` layer by layer, the last linear. x [G, N, K] -> [G, N, H_L]."""
    act = {"elu": torch.nn.functional.elu, "relu": torch.relu, "tanh": torch.tanh}[activation]
    for i, (w, b) in enumerate(zip(weights, biases)):
        x = torch.baddbmm(b, x, w)
        if i < len(weights) - 1:
            x = act(x)
    return x


class _MemberMLP(torch.autograd.Function):
    """``member_mlp`` with its own backward; under ``create_graph`` (a gradient that is differentiated
    again by a caller that did not ask for ``twice_differentiable``) the backward differentiates
    :func:`reference_mlp` instead, so second derivatives stay correct."""

    @staticmethod
    def forward(ctx, x, activation: str, n_layers: int, *tensors):
        weights, biases = list(tensors[:n_layers]), list(tensors[n_layers:])
        outs = torch.ops.icil_accel.member_mlp_forward(x, weights, biases, ACTIVATIONS[activation])
        ctx.activation = activation
        ctx.n_layers = n_layers
        ctx.save_for_backward(x, *weights, *biases, *outs[:-1])
        return outs[-1]

    @staticmethod
    def backward(ctx, grad):
        n = ctx.n_layers
        saved = ctx.saved_tensors
        x, weights, biases, hidden = saved[0], list(saved[1:n + 1]), list(saved[n + 1:2 * n + 1]), list(saved[2 * n + 1:])
        if torch.is_grad_enabled():  # create_graph: a differentiable backward
            inputs = [t for t in (x, *weights, *biases) if t.requires_grad]
            with torch.enable_grad():
                out = reference_mlp(x, weights, biases, ctx.activation)
            grads = iter(torch.autograd.grad(out, inputs, grad, create_graph=True, allow_unused=True))
            return _route(x, weights, biases, grads)
        weight_grads = any(ctx.needs_input_grad[3:])
        result = torch.ops.icil_accel.member_mlp_backward(grad, x, weights, hidden, ACTIVATIONS[ctx.activation],
                                                          ctx.needs_input_grad[0], weight_grads)
        dx = result[0] if ctx.needs_input_grad[0] else None
        return (dx, None, None, *(result[1:] if weight_grads else [None] * (2 * n)))


def _route(x, weights, biases, grads):
    """The backward's return tuple from the gradients of the tensors that require them, in order."""
    return (next(grads) if x.requires_grad else None, None, None,
            *[next(grads) if t.requires_grad else None for t in (*weights, *biases)])


def member_mlp(x: torch.Tensor, weights: list[torch.Tensor], biases: list[torch.Tensor], activation: str,
               twice_differentiable: bool = False) -> torch.Tensor:
    """``act(x @ W_l + b_l)`` layer by layer, the last linear, with our operators where they apply
    (:func:`applies`), torch's otherwise. x [G, N, K], W_l [G, K_l, H_l], b_l [G, 1, H_l] -> [G, N, H_L].
    ``twice_differentiable``: the caller differentiates a gradient of the output again (a gradient
    penalty), which torch's operators do natively; ours would recompute them for it."""
    if applies(x, activation) and not twice_differentiable:
        return _MemberMLP.apply(x, activation, len(weights), *weights, *biases)
    return reference_mlp(x, weights, biases, activation)
