"""Policy-gradient estimator variance of PRD-AC vs Shared-AC (Freed et al. 2022, Sec. V-B).

The paper's Fig. 4 compares the variance of policy-gradient estimates computed with
*identical* actor and critic parameters, so that only the credit assignment differs: each
estimate is the actor gradient of the policy loss on one independent episode, and the
variance is taken across 100 such estimates at checkpoints of one Shared-AC run.

:func:`policy_gradient_variance` measures this on a batch of episodes for several
:class:`~torchrl_prd.PRDLoss` modes, :func:`collect_episodes` gathers the episodes and
:func:`checkpoint_gradient_variance` runs the whole measurement over a training run's
checkpoints (``examples/grad_variance.py`` is its command line).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_prd.objectives.prd import credit_gate, gated_advantage, PRD_MODES, PRDLoss
from torchrl_prd.training import (
    load_checkpoint,
    make_task_env,
    restore,
    run_checkpoints,
)
from torchrl_prd.training.checkpoint import RUN_CONFIG

__all__ = [
    "GradientVarianceResult",
    "CheckpointGradientVariance",
    "per_episode_policy_gradients",
    "gradient_variance_statistics",
    "policy_gradient_variance",
    "collect_episodes",
    "run_checkpoints",
    "checkpoint_gradient_variance",
]


@dataclass
class GradientVarianceResult:
    """Spread of ``E`` independent policy-gradient estimates ``g_1 … g_E`` of one mode.

    Attributes:
        mode (str): The :class:`~torchrl_prd.PRDLoss` credit mode the estimates were computed with.
        num_estimates (int): ``E``, the number of independent estimates (episodes).
        trace_covariance (float): ``tr Cov(g) = Σ_p Var(g_p)``: the per-parameter variances across
            estimates (unbiased, ``E - 1`` denominator) summed over every actor parameter. The
            headline statistic.
        mean_squared_norm (float): ``(1/E) Σ_e ||g_e||²``, the second moment.
        mean_gradient_norm (float): ``||(1/E) Σ_e g_e||``, the norm of the averaged gradient (the
            signal).
        relevance_threshold (float): The ε the ``"prd"`` gate used (reported for every mode).
        relevant_set_size (float): Mean number of reward streams credited to an agent, ``Σ_j g_ij``,
            over the episodes' steps (``M`` for Shared-AC, 1 for Greedy-AC).
        gradients (torch.Tensor, optional): The flattened estimates ``[E, P]`` when requested, else
            ``None``.
    """

    mode: str
    num_estimates: int
    trace_covariance: float
    mean_squared_norm: float
    mean_gradient_norm: float
    relevance_threshold: float
    relevant_set_size: float
    gradients: torch.Tensor | None = field(default=None, repr=False)

    @property
    def variance(self) -> float:
        """Alias of :attr:`trace_covariance`."""
        return self.trace_covariance


@dataclass
class CheckpointGradientVariance:
    """The measurement of :func:`checkpoint_gradient_variance` at one checkpoint.

    Attributes:
        iteration (int): Training iteration of the checkpoint.
        episodes (int): Training episodes seen when the checkpoint was written.
        path (Path): The checkpoint file.
        results (dict[str, GradientVarianceResult]): Per mode.
    """

    iteration: int
    episodes: int
    path: Path
    results: dict[str, GradientVarianceResult]


def _actor_parameters(loss: PRDLoss) -> list[torch.Tensor]:
    # the loss's functional copies are what loss_objective depends on (buffers excluded)
    return [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]


def _first_episode_mask(data: TensorDictBase, done_key) -> torch.Tensor:
    """``[E, T]`` bool: the steps of each row up to and including its first ``done``."""
    done = data.get(("next", done_key)).reshape(*data.shape, -1).any(-1).long()
    return (done.cumsum(-1) - done) == 0


def per_episode_policy_gradients(
    loss: PRDLoss, data: TensorDictBase, gate: torch.Tensor | None = None
) -> torch.Tensor:
    """One flattened actor gradient of ``loss_objective`` per episode, for one credit gate.

    Each estimate is the gradient a training update would take on that episode alone (the
    objective reduced as the loss reduces it: with ``"mean"``, over the episode's steps and
    agents); the ``loss_entropy`` and ``loss_critic`` terms are not part of it.

    Args:
        loss (PRDLoss): The actor, and the gate when ``gate`` is not given.
        data (TensorDictBase): ``[E, T]`` rollouts, one episode per row. Rows are cut after their
            first ``done`` so that an auto-reset's second episode never enters an estimate. If
            ``data`` holds no pairwise advantage, it is computed (with the loss's current critic)
            first.
        gate (torch.Tensor, optional): ``g_ij`` ``[E, T, M, M]`` of ``A_i = Σ_j g_ij Â_ij``
            (see :func:`~torchrl_prd.objectives.credit_gate`); defaults to the loss's own gate
            (its mode and current ε) on the relevance stored with the advantage.

    Returns:
        torch.Tensor: ``[E, P]``, ``P`` the number of actor parameters.
    """
    if data.batch_dims != 2:
        raise ValueError(f"data must be [E, T] (episodes x time), got {tuple(data.shape)}")
    if data.get(loss.tensor_keys.advantage, None) is None:
        data = loss.compute_advantage(data, update_relevance=False)
    if gate is None:
        gate = loss.credit_gate(data.get(loss.tensor_keys.relevance))
    advantage = gated_advantage(data.get(loss.tensor_keys.advantage), gate)
    params = _actor_parameters(loss)
    lengths = _first_episode_mask(data, loss.tensor_keys.done).sum(-1).tolist()
    grads = []
    # a loop of E backward passes: simple, exact, and cheap for the paper's E = 100
    for e, length in enumerate(lengths):
        objective = loss.actor_loss(data[e, :length], advantage[e, :length])["loss_objective"]
        grad = torch.autograd.grad(objective, params, allow_unused=True)
        grads.append(
            torch.cat(
                [
                    (torch.zeros_like(p) if g is None else g).reshape(-1)
                    for p, g in zip(params, grad)
                ]
            )
        )
    return torch.stack(grads)


def gradient_variance_statistics(gradients: torch.Tensor) -> dict[str, float]:
    """``trace_covariance``, ``mean_squared_norm`` and ``mean_gradient_norm`` of ``[E, P]``.

    Computed in float64 with the two-pass (centred) formula; ``E ≥ 2`` is required for the
    unbiased variance.
    """
    if gradients.ndim != 2 or gradients.shape[0] < 2:
        raise ValueError(
            f"gradients must be [E, P] with E >= 2 estimates, got {tuple(gradients.shape)}"
        )
    g = gradients.detach().double()
    mean = g.mean(0)
    return {
        "trace_covariance": g.var(0, correction=1).sum().item(),
        "mean_squared_norm": g.pow(2).sum(-1).mean().item(),
        "mean_gradient_norm": mean.norm().item(),
    }


def policy_gradient_variance(
    loss: PRDLoss,
    data: TensorDictBase,
    modes: Sequence[str] = ("prd", "shared"),
    relevance_threshold: float | None = None,
    *,
    return_gradients: bool = False,
) -> dict[str, GradientVarianceResult]:
    """Variance across per-episode policy-gradient estimates, for each credit mode.

    Every mode uses the same actor and critic parameters and the same pairwise advantages
    (computed once on ``data``); only the gate ``g_ij`` of ``A_i = Σ_j g_ij Â_ij`` differs,
    so any difference in variance is due to the credit assignment (paper, Sec. V-B).

    Args:
        loss (PRDLoss): Holds the actor and critic; it is not changed (each mode's gate comes
            from :func:`~torchrl_prd.objectives.credit_gate`, with the loss's
            ``relative_threshold``).
        data (TensorDictBase): ``[E, T]``: ``E ≥ 2`` independent episodes, one per row (e.g. from
            :func:`collect_episodes`).
        modes (sequence of str): Modes of :data:`~torchrl_prd.objectives.PRD_MODES` to measure.
        relevance_threshold (float, optional): ε of the ``"prd"`` gate; defaults to the loss's
            current value.

    Keyword Args:
        return_gradients (bool): Keep the ``[E, P]`` estimates in each result.

    Returns:
        dict[str, GradientVarianceResult]: Keyed by mode, in the order of ``modes``.

    Examples:
        >>> data = collect_episodes(env, actor, max_steps=25, seed=0)  # doctest: +SKIP
        >>> res = policy_gradient_variance(loss, data, relevance_threshold=0.01)  # doctest: +SKIP
        >>> res["shared"].trace_covariance / res["prd"].trace_covariance  # doctest: +SKIP
    """
    unknown = [m for m in modes if m not in PRD_MODES]
    if unknown or not modes:
        raise ValueError(f"modes must be a non-empty subset of {PRD_MODES}, got {modes!r}")
    if relevance_threshold is not None and relevance_threshold < 0:
        raise ValueError(f"relevance_threshold must be >= 0, got {relevance_threshold}")
    if data.batch_dims != 2 or data.shape[0] < 2:
        raise ValueError(
            f"data must be [E, T] with E >= 2 episodes, got {tuple(data.shape)}"
        )
    threshold = float(
        loss.relevance_threshold if relevance_threshold is None else relevance_threshold
    )
    # advantages do not depend on the mode: compute them once, shared by every mode
    data = loss.compute_advantage(data, update_relevance=False)
    steps = _first_episode_mask(data, loss.tensor_keys.done)
    weight = data.get(loss.tensor_keys.relevance)
    results = {}
    for mode in modes:
        gate = credit_gate(
            weight, mode=mode, threshold=threshold, relative_threshold=loss.relative_threshold,
        )
        gradients = per_episode_policy_gradients(loss, data, gate)
        set_size = gate.sum(-1).mean(-1)[steps].mean()
        results[mode] = GradientVarianceResult(
            mode=mode,
            num_estimates=gradients.shape[0],
            relevance_threshold=threshold,
            relevant_set_size=set_size.item(),
            gradients=gradients if return_gradients else None,
            **gradient_variance_statistics(gradients),
        )
    return results


@torch.no_grad()
def collect_episodes(
    env: EnvBase, policy, max_steps: int, *, seed: int | None = None
) -> TensorDictBase:
    """One stochastic rollout of ``max_steps`` steps in each of ``env``'s vectorised envs.

    Args:
        env (EnvBase): A batched task env (e.g. ``make_task_env(cfg, num_envs=E, seed=...)``); its
            batch size is the number of episodes ``E``.
        policy (callable): The actor; actions are *sampled* (``ExplorationType.RANDOM``), as in
            training.
        max_steps (int): Rollout length; for the paper's time-limited tasks use the episode length
            so that every row is exactly one episode.

    Keyword Args:
        seed (int, optional): Seeds the env and torch's RNG for the rollout (same seed, same
            episodes); the caller's torch RNG state is left untouched.

    Returns:
        TensorDictBase: ``[E, max_steps]`` rollout.
    """
    if env.batch_dims != 1:
        raise ValueError(f"env must have one batch dim [E], got {tuple(env.batch_size)}")
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
            env.set_seed(seed)
        with set_exploration_type(ExplorationType.RANDOM):
            return env.rollout(max_steps, policy, break_when_any_done=False)


def checkpoint_gradient_variance(
    run_dir: str | Path,
    *,
    episodes: int = 100,
    relevance_threshold: float | None = 0.01,
    modes: Sequence[str] = ("prd", "shared"),
    seed: int = 0,
    checkpoints: Sequence[str | Path] | None = None,
    verbose: bool = False,
) -> list[CheckpointGradientVariance]:
    """Fig. 4's measurement: gradient variance per mode at each checkpoint of one run.

    The run is restored once (:func:`~torchrl_prd.training.restore`, from its config); for
    each checkpoint its actor and critic parameters are loaded, ``episodes`` independent
    episodes are collected with that checkpoint's actor, and :func:`policy_gradient_variance`
    is measured on them.

    Args:
        run_dir (str or Path): A run of ``examples/prd_ac.py`` with a PRD-family loss (the paper:
            Shared-AC on paired agents).

    Keyword Args:
        episodes (int): Independent estimates per checkpoint (paper: 100).
        relevance_threshold (float, optional): ε of the ``"prd"`` gate (paper's final value 0.01);
            ``None`` keeps each checkpoint's own (scheduled) ε.
        modes (sequence of str): Modes to compare.
        seed (int): Seeds the episodes; every checkpoint gets the same seed (same initial states),
            so the curves differ only through the parameters.
        checkpoints (sequence of paths, optional): Defaults to :func:`run_checkpoints`.
        verbose (bool): Print one line per checkpoint.

    Returns:
        list[CheckpointGradientVariance]
    """
    run_dir = Path(run_dir)
    config = run_dir / RUN_CONFIG
    if not config.is_file():
        raise FileNotFoundError(f"{str(run_dir)!r} is not a training run: no {config}")
    cfg = OmegaConf.load(config)
    if cfg.algorithm.loss != "prd":
        raise ValueError(
            f"the run trained algorithm.loss={cfg.algorithm.loss!r}; the gradient variance "
            "of PRD vs Shared needs a PRD-family run (e.g. algorithm=shared_ac)"
        )
    paths = [Path(p) for p in checkpoints] if checkpoints is not None else run_checkpoints(
        run_dir, cfg
    )
    if not paths:
        raise FileNotFoundError(f"no checkpoints found in run {str(run_dir)!r}")
    run = restore(paths[0])  # built from the run's config, loaded per checkpoint below
    env = make_task_env(run.cfg, num_envs=episodes, seed=seed)
    out = []
    for path in paths:
        state = load_checkpoint(path)
        run.load_state_dict(state, strict=False)
        data = collect_episodes(env, run.actor, run.cfg.task.max_steps, seed=seed)
        results = policy_gradient_variance(run.loss, data, modes, relevance_threshold)
        out.append(
            CheckpointGradientVariance(
                iteration=int(state["iteration"]),
                episodes=int(state["episodes"]),
                path=path,
                results=results,
            )
        )
        if verbose:
            summary = ", ".join(f"{m}={r.trace_covariance:.4g}" for m, r in results.items())
            print(f"{path.name}: iteration {state['iteration']}: tr Cov {summary}", flush=True)
    return out
