"""The member-batched engine: data selection, worker split, non-finite members, checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import TEST_MEMBERS, bc_job

from icil.config import RuntimeConfig, TrainConfig, parse_section
from icil.data import demos as demo_io
from icil.methods.registry import method_schema, registered_methods
from icil.parallel import member_groups
from icil.training import (
    Member,
    MemberData,
    MinibatchSampler,
    NonFiniteLossError,
    TrainJob,
    load_checkpoint,
    save_checkpoint,
    split_members,
    train_members,
    train_parallel,
)

MEMBERS = TEST_MEMBERS[4:]


def test_repetitions_use_disjoint_trajectories(cartpole_demos: Path) -> None:
    demos = demo_io.load(cartpole_demos)
    data = MemberData.from_demos(demos, [Member(3, 0, 1), Member(3, 1, 2)], pool_stride=3)
    for e in range(2):
        first = data.obs[data.rows(0, e)].numpy()
        second = data.obs[data.rows(1, e)].numpy()
        assert not (set(map(bytes, first)) & set(map(bytes, second)))
        expected = demos.select(e, range(0, 3))
        np.testing.assert_array_equal(first, demos.observations[expected])


def test_members_sharing_transitions_share_table_rows(cartpole_demos: Path) -> None:
    """Within a repetition, N_traj = 1 takes the first episodes of N_traj = 3: one copy in the table,
    and every member still sees exactly its own transitions (observations, next ones and actions)."""
    demos = demo_io.load(cartpole_demos)
    members = [Member(1, 0, 1), Member(3, 0, 2), Member(2, 1, 3)]
    data = MemberData.from_demos(demos, members, pool_stride=3)
    assert len(data.obs) == sum(len(demos.select(e, range(r * 3, r * 3 + 3 if r == 0 else r * 3 + 2)))
                                for r in (0, 1) for e in range(2))
    for i, m in enumerate(members):
        for e in range(2):
            idx = demos.select(e, range(m.repetition * 3, m.repetition * 3 + m.n_traj))
            rows = data.rows(i, e)
            np.testing.assert_array_equal(data.obs[rows].numpy(), demos.observations[idx])
            np.testing.assert_array_equal(data.next_obs[rows].numpy(), demos.next_observations[idx])
            np.testing.assert_array_equal(data.actions[rows].numpy(), demos.actions[idx])
    assert data.start[0, 0] == data.start[1, 0]


@pytest.mark.parametrize(("gather_bytes", "ahead"), [(1, 1), (70_000, 22), (1 << 30, 256)])
def test_gathering_ahead_gives_each_iterations_own_rows(cartpole_demos: Path, monkeypatch,
                                                        gather_bytes: int, ahead: int) -> None:
    """Batches gathered several iterations ahead (or one at a time) are the rows of each
    iteration's own indices, across index refills."""
    import icil.data.members as training

    monkeypatch.setattr(training, "GATHER_BYTES", gather_bytes)
    demos = demo_io.load(cartpole_demos)
    data = MemberData.from_demos(demos, MEMBERS, pool_stride=3)
    sampler = MinibatchSampler(data, MEMBERS, per_env=8)
    assert sampler.ahead == ahead  # 22 does not divide the chunk: a short last gather
    draws = MinibatchSampler(data, MEMBERS, per_env=8)  # same generators: the same index draws
    for it in range(2 * training.INDEX_CHUNK + 3):
        if draws._pos == training.INDEX_CHUNK:
            draws._refill()
        index = draws._chunk[draws._pos].reshape(-1)
        draws._pos += 1
        batch = sampler.sample()
        assert torch.equal(batch.obs.reshape(-1, demos.obs_dim), data.obs[index]), it
        assert torch.equal(batch.next_obs.reshape(-1, demos.obs_dim), data.next_obs[index]), it
        assert torch.equal(batch.actions.reshape(-1), data.actions[index]), it


def test_minibatches_are_stratified_and_in_range(cartpole_demos: Path) -> None:
    demos = demo_io.load(cartpole_demos)
    data = MemberData.from_demos(demos, MEMBERS, pool_stride=3)
    sampler = MinibatchSampler(data, MEMBERS, per_env=8)
    batch = sampler.sample()
    assert batch.obs.shape == (3, 2, 8, demos.obs_dim)
    # every sampled observation belongs to that member's own data of that environment
    for m in range(3):
        for e in range(2):
            own = {bytes(x) for x in data.obs[data.rows(m, e)].numpy()}
            assert {bytes(x) for x in batch.obs[m, e].numpy()} <= own


@pytest.mark.parametrize("name", registered_methods())
def test_worker_split_does_not_change_results(name: str, cartpole_demos: Path, cartpole_energy: Path) -> None:
    members = TEST_MEMBERS[3:]
    assert len(split_members(members, 2)) == 2
    base = bc_job(cartpole_demos, members)
    config = parse_section({}, method_schema(name, name), name)
    job = TrainJob(**{**base.__dict__, "method": name, "method_config": config, "energy_path": cartpole_energy,
                      "train": TrainConfig(iterations=20, log_every=10)})
    single = train_members(job)
    split = train_parallel(job, RuntimeConfig(workers=2))
    assert [m.seed for m in split.members] == [m.seed for m in members]
    for key, value in single.state_dict.items():
        assert torch.equal(value, split.state_dict[key]), key
    assert all(np.array_equal(single.history[k], split.history[k]) for k in single.history)
    assert all(np.array_equal(single.diagnostics[k], split.diagnostics[k]) for k in single.diagnostics)


def test_split_members_keeps_order() -> None:
    groups = split_members(MEMBERS * 3, 2)
    assert [m for g in groups for m in g] == MEMBERS * 3 and len(groups) == 2
    assert len(split_members(MEMBERS[:1], 4)) == 1


def test_no_worker_gets_a_single_member() -> None:
    """bmm over one matrix rounds differently (icil.parallel): groups of one are never formed."""
    assert [len(g) for g in member_groups(5, 4)] == [3, 2]
    assert [len(g) for g in member_groups(50, 64)] == [2] * 25
    assert [len(g) for g in member_groups(3, 2)] == [3]
    assert [len(g) for g in member_groups(1, 8)] == [1]


def test_nonfinite_loss_stops_with_the_member_named(cartpole_demos: Path) -> None:
    with pytest.raises(NonFiniteLossError, match=r"member n_traj=\d, repetition=\d .* iteration \d+"):
        train_members(bc_job(cartpole_demos, MEMBERS, learning_rate=1e30))


def test_nonfinite_member_is_marked_failed(cartpole_demos: Path) -> None:
    result = train_members(bc_job(cartpole_demos, MEMBERS, learning_rate=1e30, on_nonfinite="mark_failed"))
    assert result.failed.any()
    assert np.all(result.failed_at[result.failed] >= 0) and np.all(result.failed_at[~result.failed] == -1)


def test_checkpoint_round_trip_and_errors(cartpole_demos: Path, tmp_path: Path) -> None:
    job = bc_job(cartpole_demos, MEMBERS)
    result = train_members(job)
    path = tmp_path / "model.pt"
    save_checkpoint(path, "bc", "cartpole", job.task, result)
    ckpt = load_checkpoint(path)
    assert ckpt.members == MEMBERS and ckpt.task == job.task
    assert all(torch.equal(ckpt.state_dict[k], v) for k, v in result.state_dict.items())
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_checkpoint(tmp_path / "bad.pt")


def test_workers_die_with_their_stage(tmp_path: Path) -> None:
    """A stage killed with SIGKILL leaves no worker behind (the workers ask the kernel to kill them then)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "stage.py"
    script.write_text(
        "import os, sys, time\n"
        "from icil.parallel import map_in_processes\n"
        "def work(job, position):\n"
        "    sys.stdout.write(f'{os.getpid()}\\n')  # one write: two workers' lines never interleave\n"
        "    sys.stdout.flush()\n"
        "    time.sleep(600)\n"
        "if __name__ == '__main__':\n"
        "    map_in_processes(work, [0, 1])\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    workers = [int(proc.stdout.readline()) for _ in range(2)]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 20
    alive = workers
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [pid for pid in workers if _alive(pid)]
    assert not alive


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie waiting for its reaper counts as gone
        return fh.read().split()[2] != "Z"
