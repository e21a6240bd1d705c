"""The network factory on frames: every method trains a small CNN slice (2 members), on CPU and on
CUDA where present; descriptions that do not fit the shapes stop with the key named."""

from __future__ import annotations

import pytest
import torch

from icil.config import ConfigError, DecoderConfig, EBMConfig, EncoderConfig, NetworkConfig, TrainConfig, parse_section
from icil.ebm import EnergyModel
from icil.methods.base import Batch, TaskSpec
from icil.methods.registry import build_method, method_schema, registered_methods
from icil.nn.device import resolve_device
from icil.nn.factory import MemberNetwork
from icil.nn.batched import member_generators

FRAME = (2, 20, 20)
ENCODER = EncoderConfig(channels=[4, 8], kernels=[4, 3], strides=[2, 1], features=16)
DECODER = DecoderConfig(start=[8, 7, 7], channels=[4], kernels=[3, 4], strides=[1, 2])  # 7 -> 9 -> 20
TASK = TaskSpec(FRAME, 3, 2, ENCODER, DECODER, "frames")
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU"))]


def frame_batch(m: int, b: int, device: str, seed: int = 0) -> Batch:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.rand(m, 2, b, *FRAME, generator=gen)
    return Batch(obs.to(device), torch.randint(0, 3, (m, 2, b), generator=gen).to(device),
                 torch.rand(m, 2, b, *FRAME, generator=gen).to(device))


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", registered_methods())
def test_every_method_trains_on_frames(name: str, device: str) -> None:
    config = parse_section({}, method_schema(name, f"methods.{name}"), f"methods.{name}")
    train = TrainConfig(network=NetworkConfig(hidden=[16]))
    method = build_method(name, config, TASK, train, [3, 4]).to(device)
    if method.needs_energy_model:
        method.set_energy_model(EnergyModel(FRAME, EBMConfig(network=NetworkConfig(hidden=[8])), [3, 4], ENCODER).to(device))
    before = {k: v.clone() for k, v in method.state_dict().items()}
    for it in range(3):
        metrics = method.train_step(frame_batch(2, 4, device, it), it)
        assert metrics["loss"].shape == (2,) and torch.isfinite(metrics["loss"]).all(), metrics
    changed = [k for k, v in method.state_dict().items() if not torch.equal(v, before[k])]
    assert any("encoder" in k for k in changed), changed
    assert method.act(frame_batch(2, 5, device).obs[:, 0]).shape == (2, 5)


def test_decoder_reaches_the_frame() -> None:
    net = MemberNetwork((6,), FRAME, NetworkConfig(hidden=[16]), member_generators([1, 2]), decoder=DECODER)
    assert net(torch.randn(2, 3, 6)).shape == (2, 3, *FRAME)


def test_encoder_with_copies_and_extra_inputs() -> None:
    net = MemberNetwork(FRAME, (5,), NetworkConfig(hidden=[16]), member_generators([1, 2]), copies=3, extra_in=2,
                        encoder=ENCODER)
    assert net(torch.rand(6, 4, *FRAME), torch.randn(6, 4, 2)).shape == (6, 4, 5)


def test_a_member_does_not_depend_on_the_others() -> None:
    """Member 1's frames through the encoder give the same bits among three members as alone."""
    nets = MemberNetwork(FRAME, (3,), NetworkConfig(hidden=[16]), member_generators([1, 2, 3]), encoder=ENCODER)
    alone = MemberNetwork(FRAME, (3,), NetworkConfig(hidden=[16]), member_generators([2]), encoder=ENCODER)
    x = torch.rand(3, 4, *FRAME)
    assert torch.allclose(nets(x)[1], alone(x[1:2])[0], rtol=1e-5, atol=1e-6)


def test_a_cnn_on_vectors_names_the_key() -> None:
    with pytest.raises(ConfigError, match="envs.cartpole.encoder"):
        TaskSpec((7,), 2, 2, ENCODER, None, "cartpole")


def test_frames_without_an_encoder_name_the_key() -> None:
    task = TaskSpec(FRAME, 3, 2, None, DECODER, "pong")
    with pytest.raises(ConfigError, match="envs.pong.encoder"):
        build_method("bc", parse_section({}, method_schema("bc", "methods.bc"), "methods.bc"), task, TrainConfig(), [1])


def test_a_decoder_that_misses_the_frame_names_the_key() -> None:
    short = DecoderConfig(start=[8, 7, 7], channels=[4], kernels=[3, 3], strides=[1, 2])
    task = TaskSpec(FRAME, 3, 2, ENCODER, short, "pong")
    with pytest.raises(ConfigError, match="envs.pong.decoder.*19x19.*20x20"):
        build_method("icil", parse_section({}, method_schema("icil", "methods.icil"), "methods.icil"), task,
                     TrainConfig(), [1])


def test_an_encoder_too_deep_for_the_frame_names_the_key() -> None:
    deep = EncoderConfig(channels=[4, 4, 4], kernels=[8, 8, 8], strides=[2, 2, 2])
    with pytest.raises(ConfigError, match=r"envs.pong.encoder.kernels\[1\]"):
        MemberNetwork(FRAME, (3,), NetworkConfig(), member_generators([1]), encoder=deep, encoder_key="envs.pong.encoder")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_names_the_key() -> None:
    with pytest.raises(ConfigError, match="runtime.device"):
        resolve_device("cuda")
    assert resolve_device("auto") == "cpu"
