"""Reading training runs back: their configs, logged curves, seed aggregates and attention.

A run is a Hydra run directory of ``examples/prd_ac.py``: ``.hydra/config.yaml`` (the resolved
config), CSV scalars under ``logs/<experiment>/scalars/<metric>.csv`` (lines ``step,value``
with step = cumulative episodes) and ``checkpoints/*.pt``. The functions here turn a set of
runs into the paper's Fig. 2 quantities (reward vs episodes, mean ± std across seeds) and the
learned attention of a PRD critic; ``examples/plot.py`` draws them.
"""
from __future__ import annotations

import csv
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_prd.envs import influence_graph
from torchrl_prd.training import make_task_env, restore

__all__ = [
    "Run",
    "Curve",
    "NoAttentionError",
    "find_runs",
    "group_runs",
    "read_scalar",
    "smooth",
    "align_curves",
    "aggregate_curves",
    "final_summary",
    "attention_weights",
]

CONFIG_FILE = Path(".hydra") / "config.yaml"


class NoAttentionError(ValueError):
    """The run's algorithm has no attention critic (only PRD losses do)."""


def _size(n_agents) -> int | None:
    return None if n_agents is None else int(n_agents)


def _order(key: tuple[str, int | None, str]) -> tuple[str, int, str]:
    """A sort key for :attr:`Run.key` with the default size (None) first."""
    task, n_agents, algorithm = key
    return task, -1 if n_agents is None else n_agents, algorithm


def task_label(cfg: DictConfig) -> str:
    """The task's name with its scenario arguments, e.g. ``collision_v3 (n_teams=3,
    reward_index=name_digit)``: variants of one scenario are different experiments."""
    kwargs = OmegaConf.select(cfg, "task.kwargs", default=None) or {}
    arguments = ", ".join(f"{key}={value}" for key, value in sorted(kwargs.items()))
    return f"{cfg.task.name} ({arguments})" if arguments else str(cfg.task.name)


@dataclass(frozen=True)
class Run:
    """One training run: its directory and the fields that group it.

    Runs are seeds of one experiment when their :attr:`key` ``(task, n_agents, algorithm)``
    agrees: the same task at another size is another experiment.
    """

    path: Path
    task: str
    n_agents: int | None  # None: the scenario's own default size (external tasks)
    algorithm: str
    seed: int
    config: DictConfig

    @property
    def key(self) -> tuple[str, int | None, str]:
        return self.task, self.n_agents, self.algorithm

    @classmethod
    def load(cls, path: str | Path) -> Run:
        """The run in directory ``path`` (which must hold ``.hydra/config.yaml``)."""
        path = Path(path)
        if not (path / CONFIG_FILE).is_file():
            raise FileNotFoundError(f"{path} is not a run directory: no {CONFIG_FILE} in it")
        cfg = OmegaConf.load(path / CONFIG_FILE)
        return cls(
            path, task_label(cfg), _size(cfg.task.n_agents), str(cfg.algorithm.name),
            int(cfg.seed), cfg,
        )


@dataclass(frozen=True)
class Curve:
    """A metric across the seeds of one experiment on a common episode grid.

    ``values`` is ``[seeds, points]``; ``std`` is the population std over seeds (``ddof=0``,
    as in the training logs' ``episode_reward_std``), so a single seed gives 0.
    """

    episodes: np.ndarray
    values: np.ndarray

    @property
    def mean(self) -> np.ndarray:
        return self.values.mean(0)

    @property
    def std(self) -> np.ndarray:
        return self.values.std(0)

    @property
    def num_seeds(self) -> int:
        return self.values.shape[0]


def find_runs(paths: Iterable[str | Path]) -> list[Run]:
    """Every run at or below ``paths`` (a run directory or any folder above runs), sorted.

    Raises :class:`FileNotFoundError` for a path that does not exist or holds no run.
    """
    runs: dict[Path, Run] = {}
    for root in map(Path, paths):
        if not root.exists():
            raise FileNotFoundError(f"{root}: no such file or directory")
        configs = [root / CONFIG_FILE] if (root / CONFIG_FILE).is_file() else []
        configs = configs or sorted(root.rglob(str(CONFIG_FILE)))
        if not configs:
            raise FileNotFoundError(f"{root}: no run below it (no {CONFIG_FILE} found)")
        for config in configs:
            run_dir = config.parent.parent.resolve()
            runs.setdefault(run_dir, Run.load(run_dir))  # a run reached twice counts once
    return sorted(runs.values(), key=lambda r: (*_order(r.key), r.seed, str(r.path)))


def group_runs(runs: Iterable[Run]) -> dict[tuple[str, int, str], list[Run]]:
    """Runs by :attr:`Run.key` ``(task, n_agents, algorithm)``, keys sorted."""
    groups: dict[tuple[str, int, str], list[Run]] = defaultdict(list)
    for run in runs:
        groups[run.key].append(run)
    return dict(sorted(groups.items(), key=lambda item: _order(item[0])))


def read_scalar(run: Run | str | Path, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """``(episodes, values)`` of a logged scalar, sorted by step, non-finite values dropped.

    A resumed run may log a step twice; the later line wins.
    """
    path = run.path if isinstance(run, Run) else Path(run)
    files = sorted(path.glob(f"logs/*/scalars/{metric}.csv"))
    if not files:
        raise FileNotFoundError(f"{path}: metric {metric!r} was not logged (no {metric}.csv)")
    points: dict[float, float] = {}
    for file in files:
        with open(file, newline="") as f:
            for row in csv.reader(f):
                try:
                    step, value = float(row[0]), float(row[1])
                except (ValueError, IndexError):
                    continue  # a header or a partly written last line
                if math.isfinite(value):
                    points[step] = value
    steps = np.array(sorted(points), dtype=float)
    return steps, np.array([points[s] for s in steps], dtype=float)


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over ``window`` points (shorter at the start); 1 is identity."""
    if window < 1:
        raise ValueError(f"smoothing window must be >= 1, got {window}")
    values = np.asarray(values, dtype=float)
    if window == 1 or values.size == 0:
        return values
    cumsum = np.concatenate([[0.0], np.cumsum(values)])
    end = np.arange(1, values.size + 1)
    start = np.maximum(end - window, 0)
    return (cumsum[end] - cumsum[start]) / (end - start)


def align_curves(
    curves: list[tuple[np.ndarray, np.ndarray]], num_points: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate seeds' ``(episodes, values)`` onto one grid: ``(grid, values [seeds, points])``.

    The grid spans the episodes every seed covers (no extrapolation) with ``num_points``
    points, by default as many as the longest curve has.
    """
    if not curves or any(len(steps) == 0 for steps, _ in curves):
        raise ValueError("every seed needs at least one logged point")
    low = max(steps[0] for steps, _ in curves)
    high = min(steps[-1] for steps, _ in curves)
    if low > high:
        raise ValueError(
            f"the seeds' episode ranges do not overlap (latest start {low}, earliest end {high})"
        )
    num_points = num_points or max(len(steps) for steps, _ in curves)
    grid = np.linspace(low, high, num_points if high > low else 1)
    return grid, np.stack([np.interp(grid, steps, values) for steps, values in curves])


def aggregate_curves(
    runs: Iterable[Run],
    metric: str = "train/episode_reward",
    *,
    window: int = 1,
    num_points: int | None = None,
) -> dict[tuple[str, int, str], Curve]:
    """Each experiment's metric across its seeds: smoothed per seed, then aligned.

    Keys are :attr:`Run.key` ``(task, n_agents, algorithm)``.
    """
    result = {}
    for key, group in group_runs(runs).items():
        curves = []
        for run in group:
            steps, values = read_scalar(run, metric)
            curves.append((steps, smooth(values, window)))
        try:
            result[key] = Curve(*align_curves(curves, num_points))
        except ValueError as err:
            raise ValueError(f"{key[0]} M={key[1]} {key[2]} ({metric}): {err}") from None
    return result


def final_summary(
    runs: Iterable[Run], metric: str = "train/episode_reward", *, fraction: float = 0.1
) -> list[dict[str, float | int | str]]:
    """Final performance per ``(task, n_agents, algorithm)``: mean ± std across seeds.

    Each seed's final value is the mean of its logged points whose batch reaches into the last
    ``fraction`` of its episodes (step ``> (1 - fraction) * last step``, as a point's step is
    the cumulative episode count at the end of its batch; at least the last point). The std is
    over seeds with ``ddof=0``. Rows: ``task, n_agents, algorithm, seeds, episodes, mean,
    std`` (``episodes``: the fewest any seed ran).
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must lie in (0, 1], got {fraction}")
    rows = []
    for (task, n_agents, algorithm), group in group_runs(runs).items():
        finals, last_episodes = [], []
        for run in group:
            steps, values = read_scalar(run, metric)
            if not len(steps):
                raise ValueError(f"{run.path}: metric {metric!r} has no finite value")
            tail = steps > (1 - fraction) * steps[-1]
            tail[-1] = True
            finals.append(values[tail].mean())
            last_episodes.append(steps[-1])
        finals = np.array(finals)
        rows.append(
            {
                "task": task,
                "n_agents": n_agents,
                "algorithm": algorithm,
                "seeds": len(finals),
                "episodes": int(min(last_episodes)),
                "mean": float(finals.mean()),
                "std": float(finals.std()),
            }
        )
    return rows


@torch.no_grad()
def attention_weights(
    run: Run | str | Path,
    *,
    checkpoint: str | Path | None = None,
    num_envs: int = 8,
    steps: int | None = None,
    seed: int = 0,
    device: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """A PRD run's learned attention ``w_ij`` averaged over a fresh batch, and the true graph.

    Restores the run (:func:`~torchrl_prd.training.restore`) from ``checkpoint`` (default: the
    run's latest, ``last.pt``), rolls the actor out (sampling, as in training) in ``num_envs``
    envs for ``steps`` steps (default: one episode), and averages the critic's
    ``("agents", "attention_weight")`` over envs and steps.

    Returns
    -------
    weights : torch.Tensor
        ``[M, M]`` float, ``[i, j]`` = mean attention agent j's value puts on agent i (i acting,
        j rewarded; each column sums to 1, or to ``1 − w_0j`` with the critic's null slot).
    influence : torch.Tensor
        ``[M, M]`` bool ground-truth influence graph of the task, same layout.
    threshold : float
        The relevant-set threshold ε the run had reached.

    Raises
    ------
    NoAttentionError
        For runs whose loss has no attention critic (COMA and its variants).
    """
    run = run if isinstance(run, Run) else Run.load(run)
    loss_kind = run.config.algorithm.loss
    if loss_kind != "prd":
        raise NoAttentionError(
            f"{run.path}: algorithm {run.algorithm!r} (loss {loss_kind!r}) has no "
            "attention critic; attention weights exist only for PRD losses (prd_ac, shared_ac, "
            "greedy_ac, shared_ac_mc, global_gae, prd_soft_ac, prd_ppo)"
        )
    restored = restore(checkpoint or run.path, device=device)
    loss, cfg = restored.loss, restored.cfg
    env = make_task_env(cfg, num_envs=num_envs, seed=seed)
    with set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(steps or cfg.task.max_steps, restored.actor, break_when_any_done=False)
    # the value estimator runs the critic on every step and leaves w_ij in the batch
    weight = loss.compute_advantage(data, update_relevance=False).get(
        loss.tensor_keys.attention_weight
    )
    n_agents = weight.shape[-1]
    mean = weight.reshape(-1, n_agents, n_agents).mean(0).cpu()
    return mean, influence_graph(env).cpu(), float(loss.relevance_threshold)
