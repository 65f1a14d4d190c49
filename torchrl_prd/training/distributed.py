"""The example's data-parallel runs: ``torchrun --nproc-per-node N examples/prd_ac.py ...``.

torchrun starts the command N times and gives each copy its rank (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK`` and the rendezvous address in the environment; ``--nnodes`` and
``--rdzv-endpoint`` span several machines). :func:`join_ranks` makes them one process group
(gloo on CPU, NCCL on CUDA with one GPU per rank) whose collectives give up after
``distributed.timeout_s``, and returns the :class:`~torchrl_prd.distributed.DataParallel` the
updater shares each batch with (:class:`~torchrl_prd.distributed.SingleProcess` outside
torchrun). Then:

- ``collector.num_envs`` is the batch of all ranks together: each collects
  ``num_envs / N`` episodes (:func:`local_num_envs`) from a seed stream of its own
  (:func:`rank_seed`), so the batch, the update and every schedule are the same at any N;
- rank 0 alone logs, evaluates and checkpoints; the other ranks write nothing, not even a
  Hydra run directory (:func:`rank_overrides`); the logged training metrics are means over the
  ranks (:func:`mean_over_ranks`).
"""
from __future__ import annotations

import os
from datetime import timedelta

import numpy as np
import torch
import torch.distributed as dist
from omegaconf import DictConfig

from torchrl_prd.distributed import DataParallel, SingleProcess
from torchrl_prd.training.config import ConfigError

__all__ = [
    "join_ranks",
    "leave_ranks",
    "local_num_envs",
    "mean_over_ranks",
    "rank_overrides",
    "rank_seed",
    "world_size",
]


def world_size() -> int:
    """The number of ranks torchrun started (1 outside torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def local_num_envs(cfg: DictConfig, ranks: int) -> int:
    """The envs each of ``ranks`` ranks collects: its share of ``collector.num_envs``."""
    if cfg.collector.num_envs % ranks:
        raise ConfigError(
            f"collector.num_envs={cfg.collector.num_envs} must be a multiple of the {ranks} "
            "ranks: it is the episodes per batch of all ranks, num_envs / ranks each"
        )
    return cfg.collector.num_envs // ranks


def join_ranks(cfg: DictConfig) -> SingleProcess:
    """This process's place in the run: :class:`DataParallel` over the torchrun job's ranks
    (joining its process group if no one has), else :class:`SingleProcess`."""
    ranks = world_size()
    if ranks == 1:
        return SingleProcess()
    local_num_envs(cfg, ranks)  # fail before the rendezvous
    if not dist.is_initialized():
        device = torch.device(cfg.device)
        cuda = device.type == "cuda"
        if cuda and device.index is not None:
            raise ConfigError(
                f"device={cfg.device}: under torchrun each rank takes the GPU of its "
                "LOCAL_RANK; set device=cuda"
            )
        if cuda:
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(
            "nccl" if cuda else "gloo", timeout=timedelta(seconds=cfg.distributed.timeout_s)
        )
    return DataParallel()


def leave_ranks() -> None:
    """Close the process group :func:`join_ranks` joined (none: nothing to do)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def rank_seed(seed: int, rank: int, iteration: int = 0) -> int:
    """The seed of batch ``iteration`` on ``rank``: rank 0's is one process's, the others'
    are independent streams (numpy's ``SeedSequence``), below 2³² for every RNG a task
    seeds."""
    if rank == 0:
        return seed * 1_000_003 + iteration
    return int(np.random.SeedSequence([seed, rank, iteration]).generate_state(1)[0])


def mean_over_ranks(ranks: SingleProcess, metrics: dict[str, float]) -> dict[str, float]:
    """Each metric averaged over the ranks that report it (a rank's batch may lack one, e.g.
    a reward when no episode ended): the mean of every rank's mean, std or precision."""
    if ranks.world_size == 1:
        return metrics
    reported: list[list[str]] = [[] for _ in range(ranks.world_size)]
    dist.all_gather_object(reported, sorted(metrics), group=ranks.group)
    names = sorted(set().union(*reported))
    values = [metrics.get(name, 0.0) for name in names]
    counts = [float(name in metrics) for name in names]
    totals = ranks.sum(torch.tensor(values + counts, dtype=torch.float64)).tolist()
    return {
        name: total / count
        for name, total, count in zip(names, totals[: len(names)], totals[len(names):])
    }


def rank_overrides() -> list[str]:
    """Hydra overrides for ranks after the first of a torchrun job: no run directory, no
    ``.hydra/`` folder, no log files (rank 0 writes the run's)."""
    if int(os.environ.get("RANK", "0")) == 0:
        return []
    return [
        "hydra.run.dir=.",
        "hydra.output_subdir=null",
        "hydra/job_logging=disabled",
        "hydra/hydra_logging=disabled",
    ]
