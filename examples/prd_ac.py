"""Train PRD-AC (Freed et al., RA-L 2022) or a baseline on a paper, VMAS or PettingZoo task.

    python examples/prd_ac.py                                  # small embedded default
    python examples/prd_ac.py +task=collision_v3               # PRD-AC on a paper task
    python examples/prd_ac.py +task=paired_agents task.n_agents=8 algorithm=coma
    python examples/prd_ac.py +task=vmas/navigation algorithm=mappo     # any VMAS scenario
    python examples/prd_ac.py +task=pettingzoo/simple_spread +task.kwargs.N=4 algorithm=ippo
    python examples/prd_ac.py -m seed=0,1,2,3,4 +task=social_dilemma algorithm=shared_ac
    python examples/prd_ac.py resume=outputs/.../checkpoints/iteration50.pt collector.iterations=600
    torchrun --nproc-per-node 2 examples/prd_ac.py +task=factory     # 2 data-parallel ranks

Algorithms (conf/algorithm/): prd_ac, shared_ac, greedy_ac, shared_ac_mc, global_gae,
prd_soft_ac, prd_ppo, coma, coma_indiv, and the baselines mappo and ippo (TorchRL's
ClipPPOLoss). Tasks from outside (VMAS built-in scenarios, PettingZoo envs) have no known
influence graph: their runs log no relevance metrics. Each run writes its config, CSV logs (logs/),
checkpoints (checkpoints/) and a progress bar. ``resume=<checkpoint or run dir>`` continues a
run in its own directory: give the run's options again (only ``collector.iterations``,
``eval.*``, ``logger.*``, ``checkpoint.interval``, ``progress_bar``, ``device`` and
``distributed.*`` may change). Under torchrun the ranks share each batch of
``collector.num_envs`` episodes and rank 0 alone logs, evaluates and checkpoints
(``torchrl_prd/training/distributed.py``).
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from hydra.utils import to_absolute_path
from omegaconf import DictConfig
from tqdm import tqdm

from torchrl_prd.envs import known_influence_graph, task_info_keys
from torchrl_prd.objectives import NonFiniteLossError, PRDLoss
from torchrl_prd.training import (
    build,
    episode_metrics,
    evaluate,
    make_logger,
    relevance_metrics,
    restore,
    start_batch,
)
from torchrl_prd.training.cli import (
    exit_on_config_error,
    register_external_tasks,
    register_resolvers,
    run_cli,
)
from torchrl_prd.training.distributed import leave_ranks, mean_over_ranks


def train(cfg: DictConfig) -> dict[str, float]:
    """Train as ``cfg`` says; returns the last iteration's metrics (``{}`` on ranks > 0)."""
    # Environment, actor, critic, loss and value estimator, optimisers, ε schedule, target
    # critic and collector: a new run, or the checkpoint's run continued (relative paths are
    # the command's, not the run directory's); under torchrun each rank collects its share of
    # every batch
    run = restore(to_absolute_path(cfg.resume), cfg, collector=True) if cfg.resume else build(cfg)
    cfg = run.cfg
    rank, lead = run.ranks.rank, run.ranks.rank == 0  # rank 0 logs, evaluates, checkpoints
    influence = known_influence_graph(run.env)  # None for a task from outside: no relevance
    info_keys = task_info_keys(cfg.task.name)

    # Logging: a resumed run appends to its own logs from the checkpoint's step on
    logger = make_logger(cfg, state=run.logger_state, step=run.episodes) if lead else None

    def checkpoint(name: str) -> Path | str:
        if not lead:
            return f"rank 0's {name}"
        logger_state = logger.state_dict() if hasattr(logger, "state_dict") else None
        return run.save(Path(cfg.checkpoint.dir) / name, logger=logger_state)

    # Collection: `iterations` batches of whole episodes, one update per batch
    metrics: dict[str, float] = {}
    progress = tqdm(
        total=cfg.collector.iterations,
        initial=run.iteration,
        disable=not (cfg.progress_bar and lead),
    )
    start_batch(run.collector, cfg.seed, run.iteration, rank)
    batches = iter(run.collector)
    clock = time.perf_counter()
    while run.iteration < cfg.collector.iterations:
        data = next(batches)

        # Update: one gradient step for the actor, the critic's own steps, ε per episode
        try:
            terms = run.update(data)
        except NonFiniteLossError as err:  # raised on every rank at once
            path = checkpoint(f"nan_iteration{run.iteration}.pt")
            run.ranks.barrier()  # nobody exits (and has torchrun stop rank 0) before it is saved
            raise NonFiniteLossError(
                err.term, f"{err.term} is not finite at iteration {run.iteration}; saved {path}"
            ) from err
        run.collector.update_policy_weights_()

        # Logging
        elapsed, clock = time.perf_counter() - clock, time.perf_counter()
        metrics = episode_metrics(data, info_keys, prefix="train")
        metrics.update({f"train/{k}": v.mean().item() for k, v in terms.items()})
        if isinstance(run.loss, PRDLoss) and influence is not None:
            metrics.update(
                relevance_metrics(run.loss, data, influence, precision=cfg.optim.precision)
            )
        metrics = mean_over_ranks(run.ranks, metrics)  # the whole batch's means
        metrics.update(
            {
                "train/env_steps_per_s": data.numel() * run.ranks.world_size / elapsed,
                "train/episodes": run.episodes,
                "train/frames": run.frames,
                "train/iteration": run.iteration,
            }
        )
        if lead:
            # Evaluation: deterministic, on its own RNG stream so training is unaffected
            if cfg.eval.interval and run.iteration % cfg.eval.interval == 0:
                with torch.random.fork_rng():
                    torch.manual_seed(cfg.seed + run.iteration)
                    metrics.update(evaluate(run.env, run.actor, cfg.task.max_steps, info_keys))
            for name, value in metrics.items():
                logger.log_scalar(name, value, step=run.episodes)
            # Checkpoints
            if cfg.checkpoint.interval and run.iteration % cfg.checkpoint.interval == 0:
                checkpoint(f"iteration{run.iteration}.pt")
        progress.update(1)
        progress.set_postfix(reward=f"{metrics.get('train/episode_reward', float('nan')):.3f}")
        start_batch(run.collector, cfg.seed, run.iteration, rank)
    progress.close()
    run.collector.shutdown()
    checkpoint("last.pt")
    leave_ranks()
    return metrics if lead else {}  # rank 0 reports the run


register_resolvers()  # before Hydra composes: a resumed run's hydra.run.dir is its own
register_external_tasks()  # +task=vmas/<scenario>, +task=pettingzoo/<env>


@hydra.main(version_base="1.3", config_path="../conf", config_name="prd_ac")
@exit_on_config_error
def main(cfg: DictConfig) -> None:
    metrics = train(cfg)
    if not metrics:
        return
    summary = {k: round(v, 4) for k, v in metrics.items() if "episode_reward" in k}
    print(f"finished {cfg.algorithm.name} on {cfg.task.name}: {summary}")


if __name__ == "__main__":
    run_cli(main)  # a config error is one line (HYDRA_FULL_ERROR=1: the traceback)
