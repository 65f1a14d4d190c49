"""The training config: its checks, and configs of earlier layouts read back.

A config has one section per reader (``conf/prd_ac.yaml``): ``task`` (the environment),
``collector``, ``model`` (the networks), ``algorithm`` (the loss, its value estimator, ε schedule
and target critic), ``optim`` (optimisers and the per-batch update), ``eval``, ``checkpoint`` and
``logger``. A name means one thing everywhere: ``gae_lambda`` is the λ of PRD's advantages,
``critic_lambda`` the λ of every critic's TD(λ) targets, ``gamma`` the discount of both.

:func:`validate_config` rejects an unknown, missing or mistyped option (against the schema
of :mod:`~torchrl_prd.training.schema`, naming the closest valid options) and an impossible
value before anything is built; :func:`upgrade_config` reads a config saved by an earlier
version in today's layout; :func:`check_resume` says whether a config continues a checkpoint's
run.
"""
from __future__ import annotations

import difflib
import typing
import warnings
from typing import Any

from omegaconf import DictConfig, OmegaConf

from torchrl_prd.envs import check_task, TASKS
from torchrl_prd.modules.prd_critic import NORMALIZERS
from torchrl_prd.objectives import PRD_MODES
from torchrl_prd.training.precision import PRECISIONS
from torchrl_prd.training.schema import OPTIONAL, option_types, PRD_ONLY_KEYS

__all__ = [
    "ConfigError",
    "LOSSES",
    "RESUME_MAY_CHANGE",
    "check_resume",
    "unknown_key_message",
    "upgrade_config",
    "validate_config",
]

LOSSES = ("prd", "coma", "coma_indiv", "ppo")


class ConfigError(ValueError):
    """A training option that is unknown, missing, or has an impossible value."""


def _flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and key != "kwargs":  # kwargs: one free-form option
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def unknown_key_message(key: str, valid: list[str]) -> str:
    """One line for an option that does not exist: its new name, or the closest valid ones
    (else the valid names of its section)."""
    if key in MOVED:
        return f"{key} is now {MOVED[key]}"
    if any(key == k or key.startswith(k + ".") for k in PRD_ONLY_KEYS):
        return f"{key} is an option of the PRD family (algorithm.loss=prd) only"
    section, _, name = key.rpartition(".")
    siblings = [k for k in valid if k.rpartition(".")[0] == section]
    close = _close_names(name, siblings) or _close_names(name, valid)  # its own section first
    if close:
        return f"unknown option {key}; did you mean {', '.join(close)}?"
    near = siblings if section else sorted({k.split(".")[0] for k in valid})
    return f"unknown option {key}; valid: {', '.join(near)}"


def _close_names(name: str, keys: list[str]) -> list[str]:
    by_name: dict[str, list[str]] = {}
    for key in keys:
        by_name.setdefault(key.rpartition(".")[2], []).append(key)
    matches = difflib.get_close_matches(name, list(by_name), n=3, cutoff=0.7)
    return [key for match in matches for key in by_name[match]][:3]


def _check_options(tree: dict) -> None:
    types = option_types(tree)
    valid = sorted(types)
    given = _flatten(tree)
    unknown = [name for name in given if name not in types]
    if unknown:
        raise ConfigError(unknown_key_message(unknown[0], valid))
    missing = [name for name in valid if name not in given and name not in OPTIONAL]
    if missing:
        raise ConfigError(f"missing option(s): {', '.join(missing)}")
    for name, value in given.items():
        if not _has_type(value, types[name]):
            raise ConfigError(f"{name} must be {_type_name(types[name])}, got {value!r}")


def _has_type(value: Any, kind: Any) -> bool:
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is typing.Union:  # Optional[X]
        return any(_has_type(value, arg) for arg in args)
    if kind is type(None):
        return value is None
    if origin is list:
        return isinstance(value, list) and all(_has_type(v, args[0]) for v in value)
    if kind is float:  # an int is a float; a bool is neither
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind)


def _type_name(kind: Any) -> str:
    if typing.get_origin(kind) is typing.Union:
        return " or ".join(_type_name(a) for a in typing.get_args(kind))
    if typing.get_origin(kind) is list:
        return f"a list of {_type_name(typing.get_args(kind)[0])}"
    return {type(None): "null", int: "an integer", float: "a number", bool: "true or false",
            str: "a string", dict: "a mapping"}.get(kind, str(kind))


# --- earlier layouts ---------------------------------------------------------------------------
# where keys of earlier layouts live now (γ and the coefficients sat in a `loss` section; the
# first layout had one critic width for both critics)
MOVED = {
    "loss.gamma": "algorithm.gamma",
    "loss.entropy_coeff": "algorithm.entropy_coeff",
    "loss.critic_coeff": "algorithm.critic_coeff",
    "model.critic_embed_dim": "model.prd_critic.embed_dim",
    "model.critic_hidden_dim": "model.prd_critic.hidden_dim",
}
# options added after runs were saved without them: such a run trained without the option
ADDED_SINCE = {
    "model.prd_critic.null_attention": False,
    "model.prd_critic.qk_norm": False,
    "model.prd_critic.center_queries": False,
    "model.prd_critic.normalizer": "softmax",
    "model.prd_critic.null_floor": 0.0,
    "task.continuous_actions": False,
    "optim.critic_minibatch_episodes": 0,
    "optim.precision": "fp32",
    "algorithm.keep_own_stream": False,
    "algorithm.relevance_threshold.per_agent": False,
    "algorithm.relevance_threshold.relative": 0.0,
    "algorithm.shared_warmup_episodes": 0,
}
# sections added since: a run saved before never used them, any value rebuilds it
SECTIONS_ADDED_SINCE = {"model.ppo_critic": {"num_cells": [128, 128]}}
_ABSENT = object()


def _check_prd_critic(critic: DictConfig) -> None:
    if critic.normalizer not in NORMALIZERS:
        raise ConfigError(
            f"model.prd_critic.normalizer={critic.normalizer!r} must be one of {list(NORMALIZERS)}"
        )
    if not 0 <= critic.null_floor < 0.5:
        raise ConfigError(f"model.prd_critic.null_floor={critic.null_floor} must be in [0, 0.5)")


def _pop(tree: dict, key: str) -> Any:
    *parents, leaf = key.split(".")
    for part in parents:
        tree = tree.get(part)
        if not isinstance(tree, dict):
            return _ABSENT
    return tree.pop(leaf, _ABSENT)


def _get(tree: dict, key: str) -> Any:
    for part in key.split("."):
        if not isinstance(tree, dict) or part not in tree:
            return _ABSENT
        tree = tree[part]
    return tree


def _set(tree: dict, key: str, value: Any) -> None:
    *parents, leaf = key.split(".")
    for part in parents:
        tree = tree.setdefault(part, {})
    tree[leaf] = value


def upgrade_config(
    cfg: DictConfig | dict, *, warn: bool = False, saved: bool = False
) -> DictConfig:
    """``cfg`` in today's layout; a config saved by an earlier version keeps its meaning.

    Keys of earlier layouts move to their new names (:data:`MOVED`; the first layout's one
    critic width sets both critics), COMA configs drop the PRD-only keys they inherited, and
    options added since (:data:`ADDED_SINCE`) get the value the run trained with (off), sections
    added since (:data:`SECTIONS_ADDED_SINCE`, unused by such a run) their defaults. A
    config that is partly written (a run's few fields) stays partial. With ``warn``, a config
    that needed moving raises a :class:`FutureWarning` naming the old and new keys.

    A config in today's layout gets the options of :data:`ADDED_SINCE` it lacks only with
    ``saved=True``: the config of a run saved before they existed (a checkpoint's or a run
    directory's), which trained without them. A config written today that lacks one stays
    incomplete, and :func:`validate_config` names it.
    """
    tree = OmegaConf.to_container(cfg, resolve=False) if OmegaConf.is_config(cfg) else cfg
    tree = typing.cast(dict, OmegaConf.to_container(OmegaConf.create(tree)))  # a deep copy
    moved = []
    legacy = isinstance(tree.get("loss"), dict) or "critic_embed_dim" in (tree.get("model") or {})
    for old, new in MOVED.items():
        value = _pop(tree, old)
        if value is _ABSENT:
            continue
        if _get(tree, new) is not _ABSENT:
            raise ConfigError(f"{old} is now {new}: set only {new}")
        _set(tree, new, value)
        if old == "model.critic_hidden_dim":
            _set(tree, "model.coma_critic.num_cells", [value, value])
        moved.append(f"{old} -> {new}")
    if tree.get("loss") == {}:
        del tree["loss"]
    algorithm = tree.get("algorithm")
    if legacy and isinstance(algorithm, dict) and algorithm.get("loss") in ("coma", "coma_indiv"):
        for key in PRD_ONLY_KEYS:
            _pop(tree, key)
    if legacy or saved:
        for key, value in ADDED_SINCE.items():
            parent = key.rpartition(".")[0]
            if key in PRD_ONLY_KEYS and (algorithm or {}).get("loss") != "prd":
                continue
            if isinstance(_get(tree, parent), dict) and _get(tree, key) is _ABSENT:
                _set(tree, key, value)
    for key, value in SECTIONS_ADDED_SINCE.items():
        if isinstance(_get(tree, key.rpartition(".")[0]), dict) and _get(tree, key) is _ABSENT:
            _set(tree, key, value)
    if warn and moved:
        warnings.warn(
            f"config keys of an earlier layout were moved: {', '.join(moved)}; "
            "write the new names (conf/prd_ac.yaml)",
            FutureWarning,
            stacklevel=2,
        )
    return OmegaConf.create(tree)


# --- the checks --------------------------------------------------------------------------------
def _positive_int(cfg: DictConfig, path: str, *, minimum: int = 1) -> None:
    value = OmegaConf.select(cfg, path)
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{path} must be an integer >= {minimum}, got {value!r}")


def _in_unit_interval(cfg: DictConfig, path: str) -> None:
    value = OmegaConf.select(cfg, path)
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{path}={value} must lie in [0, 1]")


def _check_ppo(cfg: DictConfig) -> None:
    algo = cfg.algorithm
    if not 0 < algo.clip_epsilon < 1:
        raise ConfigError(f"algorithm.clip_epsilon={algo.clip_epsilon} must be in (0, 1)")
    _in_unit_interval(cfg, "algorithm.gae_lambda")
    _positive_int(cfg, "algorithm.minibatches")
    if algo.critic_lambda != algo.gae_lambda:
        raise ConfigError(
            f"algorithm.critic_lambda={algo.critic_lambda} must equal algorithm.gae_lambda="
            f"{algo.gae_lambda} for algorithm.loss=ppo: ClipPPOLoss's critic targets are GAE's "
            "λ-returns"
        )
    if algo.target_update_tau is not None:
        raise ConfigError(
            "algorithm.target_update_tau must be null for algorithm.loss=ppo: ClipPPOLoss "
            "bootstraps from its online critic"
        )


def validate_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` checked (and in today's layout, see :func:`upgrade_config`), or a
    :class:`ConfigError` naming the option at fault: an unknown or missing option, a value
    of the wrong type, an unknown task/loss/mode, or an impossible size or rate.
    """
    cfg = upgrade_config(cfg, warn=True)
    loss = OmegaConf.select(cfg, "algorithm.loss")
    if loss not in LOSSES:
        raise ConfigError(f"algorithm.loss={loss!r} is unknown; available: {list(LOSSES)}")
    _check_options(OmegaConf.to_container(cfg, resolve=True))
    algo = cfg.algorithm
    try:
        check_task(cfg.task.name)
    except ValueError as err:
        raise ConfigError(
            f"task.name={cfg.task.name!r} is unknown; available: {sorted(TASKS)}, "
            f"vmas/<scenario> or pettingzoo/<env> ({err})"
        ) from None
    if algo.loss == "prd":
        if algo.mode not in PRD_MODES:
            raise ConfigError(f"algorithm.mode={algo.mode!r} must be one of {list(PRD_MODES)}")
        for name in ("start", "end", "relative"):
            _in_unit_interval(cfg, f"algorithm.relevance_threshold.{name}")
        _positive_int(cfg, "algorithm.relevance_threshold.episodes", minimum=0)
        _positive_int(cfg, "algorithm.shared_warmup_episodes", minimum=0)
        if algo.clip_epsilon is not None and not 0 < algo.clip_epsilon < 1:
            raise ConfigError(f"algorithm.clip_epsilon={algo.clip_epsilon} must be in (0, 1)")
        _in_unit_interval(cfg, "algorithm.gae_lambda")
        _check_prd_critic(cfg.model.prd_critic)
    elif algo.loss == "ppo":
        _check_ppo(cfg)
    elif algo.target_update_tau is None:
        raise ConfigError(
            f"algorithm.target_update_tau must be set for algorithm.loss={algo.loss}: its "
            "TD(λ) targets come from a target critic that follows the online one at that rate"
        )
    for path in ("algorithm.critic_lambda", "algorithm.gamma"):
        _in_unit_interval(cfg, path)
    if cfg.optim.precision not in PRECISIONS:
        raise ConfigError(
            f"optim.precision={cfg.optim.precision!r} must be one of {list(PRECISIONS)}"
        )
    if cfg.task.n_agents is not None:
        _positive_int(cfg, "task.n_agents")
    for path in ("task.max_steps", "collector.num_envs",
                 "collector.num_workers", "collector.iterations", "algorithm.epochs"):
        _positive_int(cfg, path)
    _positive_int(cfg, "optim.critic_minibatch_episodes", minimum=0)
    for path in ("eval.interval", "checkpoint.interval", "eval.episodes"):
        _positive_int(cfg, path, minimum=0)
    for path in ("optim.actor_lr", "optim.critic_lr", "optim.max_grad_norm"):
        if not OmegaConf.select(cfg, path) > 0:
            raise ConfigError(f"{path}={OmegaConf.select(cfg, path)} must be > 0")
    if algo.target_update_tau is not None and not 0 < algo.target_update_tau <= 1:
        raise ConfigError(f"algorithm.target_update_tau={algo.target_update_tau} must be in (0, 1]")
    return cfg


# --- resuming ----------------------------------------------------------------------------------
# what a resumed run may change: how long it runs and how it evaluates, logs and checkpoints
RESUME_MAY_CHANGE = (
    "collector.iterations", "eval.*", "logger.*", "checkpoint.interval", "progress_bar",
    "device", "resume",
)


def _may_change_on_resume(key: str) -> bool:
    return any(
        key.startswith(allowed[:-1]) if allowed.endswith("*") else key == allowed
        for allowed in RESUME_MAY_CHANGE
    )


def check_resume(stored: DictConfig, requested: DictConfig, iteration: int) -> None:
    """Raise a one-line :class:`ConfigError` unless ``requested`` continues the run of
    ``stored`` (a checkpoint's config, at ``iteration``): every option outside
    :data:`RESUME_MAY_CHANGE` must agree, and ``collector.iterations`` must lie beyond it.
    """
    old = _flatten(OmegaConf.to_container(stored, resolve=True))
    new = _flatten(OmegaConf.to_container(requested, resolve=True))
    absent = "(absent)"
    differ = [
        key for key in sorted(old.keys() | new.keys())
        if old.get(key, absent) != new.get(key, absent) and not _may_change_on_resume(key)
    ]
    if differ:
        shown = ", ".join(
            f"{key}={old.get(key, absent)} (requested {new.get(key, absent)})" for key in differ
        )
        raise ConfigError(
            f"the checkpoint's run was trained with other options: {shown}; resume with the "
            f"run's options (only {', '.join(RESUME_MAY_CHANGE[:-1])} may change)"
        )
    if requested.collector.iterations <= iteration:
        raise ConfigError(
            f"collector.iterations={requested.collector.iterations} is not beyond the "
            f"checkpoint's iteration {iteration}: nothing left to train (set "
            f"collector.iterations > {iteration} to continue)"
        )
