"""Stage `experts`: train (or load) the SB3 demonstrator of one task into ``--out`` and measure its
Table 3 row into ``--table3`` (a small git-tracked result, results/table3/<task>.json)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from icil.params import Params
from stable_baselines3 import PPO

from icil.experts import MODEL_FILE, VECNORMALIZE_FILE, ExpertPolicy, safe_custom_objects, save_model, train_expert
from icil.stage import atomic_dir, parse_args, repo_root, setup, write_json
from icil.table3 import atari_table3_row, table3_row
from icil.tracking import Tracker, flatten, stage_run


def main() -> None:
    args = parse_args("Train or load the expert of one task and measure Table 3.", "env", "out", "table3")
    params = setup(args.params, args.set, profile=args.profile)
    gym_id = params.env(args.env).gym_id
    check_pretrained(params, args.env)
    out = Path(args.out)
    with stage_run(params.tracking.enabled, repo_root(), "experts", f"experts@{args.env}",
                   {"env": args.env}, params.tracking.experiment_prefix) as tracker:
        with atomic_dir(out) as tmp:
            table3 = measure(args.env, gym_id, params, tmp, tracker)
        write_json(Path(args.table3), table3)
        tracker.log_artifact(Path(args.table3))


def check_pretrained(params: Params, env: str) -> None:
    """A pinned expert's files exist and its training record reads, before any work; else exit naming the key."""
    agent = params.experts.agents[env]
    for key in ("pretrained", "pretrained_vecnormalize"):
        value = getattr(agent, key)
        if value and not Path(value).is_file():
            raise SystemExit(f"error: params.yaml key 'experts.agents.{env}.{key}': no such file {value} "
                             f"(relative to {Path.cwd()})")
    record = Path(agent.pretrained).with_name("training.json") if agent.pretrained else None
    if record is not None and record.exists():
        try:
            json.loads(record.read_text())["training"]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise SystemExit(f"error: {record} (the training record of experts.agents.{env}.pretrained) is not "
                             f"a JSON object with a 'training' entry ({type(err).__name__}: {err})") from None


def measure(env: str, gym_id: str, params: Params, tmp: Path, tracker: Tracker) -> dict:
    """Train or copy the expert into ``tmp``; its Table 3 row."""
    agent = params.experts.agents[env]
    tracker.log_params(flatten({"env": gym_id, "agent": agent, "table3_episodes": params.experts.table3_episodes}))
    if agent.pretrained:
        shutil.copyfile(agent.pretrained, tmp / MODEL_FILE)
        if agent.pretrained_vecnormalize:
            shutil.copyfile(agent.pretrained_vecnormalize, tmp / VECNORMALIZE_FILE)
        record = Path(agent.pretrained).with_name("training.json")  # how a pinned expert was trained
        training = {"pretrained": agent.pretrained,
                    **(json.loads(record.read_text())["training"] if record.exists() else {})}
    elif params.env(env).atari is not None:
        training = train_atari(gym_id, agent, params.experts.seed, tmp)
    else:
        result = train_expert(gym_id, agent.algo, agent.hyperparams, agent.max_timesteps, agent.target_return,
                              agent.eval_every, agent.eval_episodes, params.experts.seed, agent.n_envs,
                              agent.normalize_obs, tmp, progress=params.runtime.progress)
        training = {"timesteps": result.timesteps, "kept_timesteps": result.kept_timesteps,
                    "reached_target": result.reached_target, "best_eval_mean": result.best_eval_mean,
                    "eval_history": [list(map(float, h)) for h in result.eval_history]}
        for steps, mean, _ in result.eval_history:
            tracker.log_metrics({"eval_mean_return": mean}, step=int(steps))
        tracker.log_metrics({"training_wall_seconds": result.wall_seconds})  # not in the Table 3 file: outputs stay deterministic
    vecnorm = tmp / VECNORMALIZE_FILE
    expert = ExpertPolicy.load(tmp / MODEL_FILE, vecnorm if vecnorm.exists() else None)
    episodes, task = agent.table3_episodes or params.experts.table3_episodes, params.env(env)
    if task.atari is not None:
        row = atari_table3_row(gym_id, task.atari, lambda s, active: expert.act(s), episodes,
                               params.experts.untrained_nets, params.train.network,
                               task.encoder, params.experts.seed)
    else:
        row = table3_row(gym_id, lambda s, active: expert.act(s), episodes, params.experts.untrained_nets,
                         params.train.network.hidden, params.train.network.activation, params.experts.seed)
    table3 = {"env": env, "gym_id": gym_id, "algo": agent.algo, "training": training,
              "paper_random": agent.paper_random, "paper_expert": agent.paper_expert, **row}
    tracker.log_metrics({f"{who}_{k}": v for who in ("expert", "untrained_network", "uniform")
                         for k, v in row[who].items()})
    print(f"{env}: expert {row['expert']['mean']:.2f} ± {row['expert']['std']:.2f}, "
          f"untrained net {row['untrained_network']['mean']:.2f}, uniform {row['uniform']['mean']:.2f}")
    return table3


def train_atari(gym_id: str, agent, seed: int, tmp: Path) -> dict:
    """Train an Atari expert to ``max_timesteps`` with the zoo's PPO (:mod:`icil.atari_expert`) into
    ``tmp``; the Table 3 measurement follows. Long budgets run better as ``python -m icil.atari_expert``
    (resumable) and a pinned ``pretrained`` file."""
    from icil.atari_expert import CHECKPOINT, AtariExpertRun, train

    progress = train(AtariExpertRun(gym_id, tmp / "training", agent.max_timesteps, seed=seed))
    checkpoint = tmp / "training" / CHECKPOINT
    save_model(PPO.load(str(checkpoint), device="cpu", custom_objects=safe_custom_objects(checkpoint, PPO)),
               tmp / MODEL_FILE)
    shutil.rmtree(tmp / "training")
    return {"timesteps": progress["history"][-1]["timesteps"], "algo": "ppo (RL Zoo atari)",
            "train_return_last100": progress["history"][-1]["train_return_last100"]}


if __name__ == "__main__":
    main()
