"""Evaluate and watch a trained team: task metrics over N episodes and a GIF of one of them.

    python examples/prd_ac.py +task=collision_v1 hydra.run.dir=runs/prd
    python examples/evaluate.py runs/prd --episodes 16 --gif prd.gif
    python examples/evaluate.py runs/prd/checkpoints/iteration50.pt --stochastic

Rebuilds the run's actor (and loss, for the critic) from the config stored in its checkpoint
(of a run directory: ``checkpoints/last.pt``, else the latest ``iterationN.pt``), plays ``--episodes`` episodes at once --
greedy, the mode of each agent's categorical, or sampled with ``--stochastic`` -- and prints
the mean team reward per episode and the task's infos (at_goal, collisions ...). ``--gif``
draws episode ``--env-index``; for a PRD-family run every frame also shows the relevant sets,
``r_ij > ε`` of the run's relevance at its ε, as arrows i -> j (agent i credited with r_j).
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_prd.envs import task_info_keys, write_gif
from torchrl_prd.objectives import PRDLoss
from torchrl_prd.training import (
    CheckpointError,
    ConfigError,
    episode_metrics,
    find_checkpoint,
    make_task_env,
    restore,
    TrainingRun,
)


def load_run(path: str | Path) -> tuple[TrainingRun, Path]:
    """The run saved at ``path`` (a checkpoint, or a run directory: its latest checkpoint),
    rebuilt from its stored config, and the checkpoint it was read from.

    Raises :class:`~torchrl_prd.training.CheckpointError` with a one-line message.
    """
    checkpoint = find_checkpoint(path)
    return restore(checkpoint), checkpoint


@torch.no_grad()
def play(
    env: EnvBase,
    actor,
    max_steps: int,
    exploration: ExplorationType,
    watch: Callable[[TensorDictBase], None] | None = None,
) -> TensorDictBase:
    """One episode in every env of ``env``, ``[num_envs, max_steps]``; ``watch`` sees each state
    (the reset, then the state after every step)."""
    steps = []
    with set_exploration_type(exploration):
        state = env.reset()
        for _ in range(max_steps):
            if watch is not None:
                watch(state)
            step = env.step(actor(state))
            steps.append(step)
            state = env.step_mdp(step)
    if watch is not None:
        watch(state)
    return torch.stack(steps, dim=1)


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="run directory of examples/prd_ac.py, or checkpoint")
    parser.add_argument("--episodes", type=int, default=16, help="episodes played at once")
    parser.add_argument("--stochastic", action="store_true", help="sample actions (default: mode)")
    parser.add_argument("--gif", type=Path, default=None, help="write one episode here")
    parser.add_argument("--env-index", type=int, default=0, help="which episode the GIF shows")
    parser.add_argument("--fps", type=float, default=10.0, help="GIF frames per second")
    parser.add_argument("--seed", type=int, default=0, help="seeds the spawns and the sampling")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if not 0 <= args.env_index < args.episodes:
        parser.error(f"--env-index must lie in [0, {args.episodes - 1}] (one of the --episodes)")
    if not args.fps > 0:
        parser.error(f"--fps must be > 0, got {args.fps}")
    return args


def main(argv=None) -> dict[str, float]:
    args = parse_args(argv)
    try:
        run, checkpoint = load_run(args.run)
    except (CheckpointError, ConfigError) as err:
        raise SystemExit(f"evaluate.py: error: {err}") from None
    cfg, max_steps = run.cfg, run.cfg.task.max_steps
    torch.manual_seed(args.seed)
    env = make_task_env(cfg, num_envs=args.episodes, seed=args.seed)

    # A frame of the GIF's episode at every state, with the critic's relevant sets if PRD's
    frames = []
    draws_relevance = isinstance(run.loss, PRDLoss)
    shown = slice(args.env_index, args.env_index + 1)  # the critic runs on that episode only

    def record(state: TensorDictBase) -> None:
        relevant = run.loss.relevant_set(state[shown])[0] if draws_relevance else None
        frames.append(env.render(mode="rgb_array", env_index=args.env_index, relevant=relevant))

    exploration = ExplorationType.RANDOM if args.stochastic else ExplorationType.DETERMINISTIC
    data = play(env, run.actor, max_steps, exploration, record if args.gif else None)

    # Metrics: team reward per episode, per-agent reward and the task's infos
    metrics = episode_metrics(data, task_info_keys(cfg.task.name), prefix="eval")
    how = "stochastic" if args.stochastic else "deterministic"
    print(
        f"{cfg.task.name} (M = {cfg.task.n_agents}) {cfg.algorithm.name} seed {cfg.seed}: "
        f"{checkpoint} after {run.episodes} training episodes"
    )
    print(f"{args.episodes} {how} episodes of {max_steps} steps")
    print(f"  team reward per episode  {metrics['eval/episode_reward']:.4f} "
          f"± {metrics['eval/episode_reward_std']:.4f}")
    print(f"  reward per agent         {metrics['eval/episode_reward_per_agent']:.4f}")
    for name, value in metrics.items():
        if name.startswith("eval/info/"):
            print(f"  {name.removeprefix('eval/info/'):<24} {value:.4f}  (mean per agent and step)")
    if args.gif:
        write_gif(frames, args.gif, fps=args.fps)
        arrows = ""
        if draws_relevance:
            arrows = f"; arrows i -> j where r_ij > ε = {float(run.loss.relevance_threshold):.4g}"
            if run.loss.relative_threshold > 0:
                arrows += f" and r_ij ≥ {run.loss.relative_threshold:g} max_k r_kj"
        print(f"wrote {args.gif}: {len(frames)} frames of episode {args.env_index}{arrows}")
    return metrics


if __name__ == "__main__":
    main()
