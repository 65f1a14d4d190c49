"""The example's collection: batches of whole episodes, each reproducible from its seed and
iteration (:func:`start_batch`), so a resumed run collects what an uninterrupted one would."""
from __future__ import annotations

import torch
from omegaconf import DictConfig
from torchrl.collectors import Collector, MultiSyncCollector

from torchrl_prd.envs.postproc import with_agent_done, with_team_reward
from torchrl_prd.precision import AutocastPolicy
from torchrl_prd.distributed import SingleProcess
from torchrl_prd.training.builders import make_task_env
from torchrl_prd.training.distributed import local_num_envs, rank_seed

__all__ = ["episodes_per_batch", "frames_per_batch", "make_collector", "start_batch"]


def uses_team_reward(cfg: DictConfig) -> bool:
    """Whether the algorithm's loss reads ``("agents", "team_reward")`` (MAPPO / IPPO)."""
    return cfg.algorithm.loss == "ppo" and cfg.algorithm.team_reward


def episodes_per_batch(cfg: DictConfig, ranks: int = 1) -> int:
    """Every env of every worker runs one full episode per iteration: the episodes of one
    of ``ranks`` data-parallel ranks (``collector.num_envs`` is all ranks' envs)."""
    return local_num_envs(cfg, ranks) * cfg.collector.num_workers


def frames_per_batch(cfg: DictConfig, ranks: int = 1) -> int:
    """Whole episodes per iteration: :func:`episodes_per_batch` episodes of ``max_steps``."""
    return episodes_per_batch(cfg, ranks) * cfg.task.max_steps


def make_collector(
    cfg: DictConfig, policy, *, iterations: int, seed: int, ranks: SingleProcess = SingleProcess()
):
    """A vectorised collector of ``iterations`` batches of whole episodes, done flags also
    per agent (:func:`with_agent_done`): this rank's share of each batch.

    Call :func:`start_batch` before each batch: it fixes the batch's RNG stream and start
    states, so a resumed run collects exactly what an uninterrupted one would.
    """
    frames = frames_per_batch(cfg, ranks.world_size)
    kwargs = dict(
        frames_per_batch=frames,
        total_frames=frames * iterations,
        device=cfg.device,
        postproc=with_team_reward if uses_team_reward(cfg) else with_agent_done,
        auto_register_policy_transforms=False,  # the policy is stateless
    )

    def create_env():
        num_envs = local_num_envs(cfg, ranks.world_size)
        env_seed = seed if ranks.rank == 0 else rank_seed(seed, ranks.rank)  # its own stream
        return make_task_env(cfg, num_envs=num_envs, seed=env_seed)

    if cfg.optim.precision != "fp32":  # the policy's forward at the update's precision
        policy = AutocastPolicy(policy, cfg.optim.precision, cfg.device)
    if cfg.collector.num_workers > 1:
        # workers seed their own envs; exact resumption holds for the in-process collector
        return MultiSyncCollector(
            [create_env] * cfg.collector.num_workers, policy, cat_results=0, **kwargs
        )
    return Collector(create_env(), policy, **kwargs)


def start_batch(collector, seed: int, iteration: int, rank: int = 0) -> None:
    """Seed torch for batch ``iteration`` and reset the collector's envs from that seed.

    A batch then depends only on ``(seed, iteration, rank)`` and the parameters, not on the
    RNG draws of earlier batches (whose auto-resets happen inside the collector).
    """
    batch_seed = rank_seed(seed, rank, iteration)
    env = getattr(collector, "env", None)  # in-process collectors only
    if env is not None:
        env.set_seed(batch_seed)  # VMAS spawns draw from VMAS's own random state
    torch.manual_seed(batch_seed)  # policy sampling
    collector.reset()
