"""Train PRD-AC (Freed et al., RA-L 2022) or one of its baselines on a paper task.

    python examples/prd_ac.py                                  # small embedded default
    python examples/prd_ac.py +task=collision_v3               # PRD-AC on a paper task
    python examples/prd_ac.py +task=paired_agents task.n_agents=8 algorithm=coma
    python examples/prd_ac.py -m seed=0,1,2,3,4 +task=social_dilemma algorithm=shared_ac

Algorithms (conf/algorithm/): prd_ac, shared_ac, greedy_ac, shared_ac_mc, global_gae,
prd_soft_ac, prd_ppo, coma, coma_indiv. Each run writes its config, CSV logs (logs/),
checkpoints (checkpoints/) and a progress bar; ``resume=<checkpoint>`` continues a run.
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger
from tqdm import tqdm

from torchrl_prd.envs import influence_graph, task_info_keys
from torchrl_prd.objectives import PRDLoss
from torchrl_prd.training import (
    critic_minibatches,
    episode_metrics,
    evaluate,
    flat_hparams,
    load_checkpoint,
    make_actor,
    make_collector,
    make_loss,
    make_optimizers,
    make_target_updater,
    make_task_env,
    make_threshold_schedule,
    NonFiniteLossError,
    relevance_metrics,
    save_checkpoint,
    set_rng_state,
    start_batch,
    update,
    validate_config,
)


def train(cfg: DictConfig) -> dict[str, float]:  # noqa: C901 - reads top to bottom
    validate_config(cfg)
    torch.manual_seed(cfg.seed)
    start = load_checkpoint(cfg.resume) if cfg.resume else None

    # Environment: the training envs live in the collector; one more env for evaluation
    eval_env = make_task_env(cfg, num_envs=max(cfg.eval.episodes, 1), seed=cfg.seed + 10_000)
    influence = influence_graph(eval_env)
    info_keys = task_info_keys(cfg.task.name)

    # Actor, critic, loss and value estimator
    actor = make_actor(cfg, eval_env)
    loss = make_loss(cfg, eval_env, actor)
    actor_optim, critic_optim = make_optimizers(loss, cfg.optim.actor_lr, cfg.optim.critic_lr)
    threshold = make_threshold_schedule(cfg, loss)
    target_updater = make_target_updater(cfg, loss)

    # Counters, and the state of an interrupted run
    iteration, frames, episodes = 0, 0, 0
    logger_state = None
    if start is not None:
        loss.load_state_dict(start["loss"])
        actor_optim.load_state_dict(start["actor_optim"])
        critic_optim.load_state_dict(start["critic_optim"])
        if threshold is not None:
            threshold.load_state_dict(start["threshold"])
        iteration, frames, episodes = start["iteration"], start["frames"], start["episodes"]
        logger_state = start.get("logger")

    # Logging
    logger = get_logger(
        cfg.logger.backend,
        logger_name="logs",
        experiment_name=f"{cfg.task.name}_{cfg.algorithm.name}_seed{cfg.seed}",
        state_dict=logger_state,
        wandb_kwargs={
            "project": cfg.logger.get("project", "torchrl_prd"),
            "offline": cfg.logger.get("offline", True),
            "config": OmegaConf.to_container(cfg, resolve=True),
        },
    )
    if start is None:
        logger.log_hparams(flat_hparams(cfg))

    # Collector: `iterations` batches of whole episodes, one update per batch
    remaining = cfg.collector.iterations - iteration
    collector = make_collector(cfg, actor, iterations=max(remaining, 1), seed=cfg.seed)
    if start is not None:
        set_rng_state(start["rng"])
    start_batch(collector, cfg.seed, iteration)

    def checkpoint(name: str) -> Path:
        return save_checkpoint(
            Path(cfg.checkpoint.dir) / name,
            loss=loss.state_dict(),
            actor_optim=actor_optim.state_dict(),
            critic_optim=critic_optim.state_dict(),
            threshold=threshold.state_dict() if threshold is not None else None,
            iteration=iteration,
            frames=frames,
            episodes=episodes,
            logger=logger.state_dict() if hasattr(logger, "state_dict") else None,
            config=OmegaConf.to_yaml(cfg),
        )

    metrics: dict[str, float] = {}
    progress = tqdm(total=cfg.collector.iterations, initial=iteration, disable=not cfg.progress_bar)
    batches = iter(collector) if remaining > 0 else iter(())
    clock = time.perf_counter()
    for data in batches:
        iteration += 1
        frames += data.numel()
        episodes += int(data["next", "done"].sum())

        # Update: one gradient step for the actor and the critic on the fresh episodes
        try:
            terms = update(
                loss, data, actor_optim, critic_optim,
                max_grad_norm=cfg.optim.max_grad_norm, epochs=cfg.algorithm.epochs,
                critic_minibatches=critic_minibatches(cfg),
                target_updater=target_updater, threshold=threshold,
            )
        except NonFiniteLossError as err:
            path = checkpoint(f"nan_iteration{iteration}.pt")
            raise NonFiniteLossError(
                err.term, f"{err.term} is not finite at iteration {iteration}; saved {path}"
            ) from err
        collector.update_policy_weights_()

        # Logging
        elapsed, clock = time.perf_counter() - clock, time.perf_counter()
        metrics = episode_metrics(data, info_keys, prefix="train")
        metrics.update({f"train/{k}": v.mean().item() for k, v in terms.items()})
        if isinstance(loss, PRDLoss):
            metrics.update(relevance_metrics(loss, data, influence))
        metrics.update(
            {
                "train/env_steps_per_s": data.numel() / elapsed,
                "train/episodes": episodes,
                "train/frames": frames,
                "train/iteration": iteration,
            }
        )
        # Evaluation: deterministic, on its own RNG stream so training is unaffected
        if cfg.eval.interval and iteration % cfg.eval.interval == 0:
            with torch.random.fork_rng():
                torch.manual_seed(cfg.seed + iteration)
                metrics.update(evaluate(eval_env, actor, cfg.task.max_steps, info_keys))
        for name, value in metrics.items():
            logger.log_scalar(name, value, step=episodes)
        progress.update(1)
        progress.set_postfix(reward=f"{metrics.get('train/episode_reward', float('nan')):.3f}")

        # Checkpoints
        if cfg.checkpoint.interval and iteration % cfg.checkpoint.interval == 0:
            checkpoint(f"iteration{iteration}.pt")
        start_batch(collector, cfg.seed, iteration)
    progress.close()
    collector.shutdown()
    checkpoint("last.pt")
    return metrics


@hydra.main(version_base="1.3", config_path="../conf", config_name="prd_ac")
def main(cfg: DictConfig) -> None:
    metrics = train(cfg)
    summary = {k: round(v, 4) for k, v in metrics.items() if "episode_reward" in k}
    print(f"finished {cfg.algorithm.name} on {cfg.task.name}: {summary}")


if __name__ == "__main__":
    main()
