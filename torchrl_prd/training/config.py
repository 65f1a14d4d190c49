"""The training config's checks: :func:`validate_config`.

A config has one section per reader (``conf/prd_ac.yaml``): ``task`` (the environment),
``collector``, ``model`` (the networks), ``algorithm`` (the loss and its value estimator),
``optim`` (optimisers and the per-batch update), ``eval``, ``checkpoint`` and ``logger``. A name
means one thing everywhere: ``gae_lambda`` is the λ of the advantages, ``critic_lambda`` the λ
of every critic's TD(λ) targets, ``gamma`` the discount of both.

:func:`validate_config` merges a config into the schema of its ``algorithm.loss``
(:func:`~torchrl_prd.training.schema.schema`), so OmegaConf rejects an unknown, missing or
mistyped option, then checks every value's range (:data:`CHOICES`, :data:`AT_LEAST`,
:data:`RANGES`, written once, here). Each error is one line naming the option.
"""
from __future__ import annotations

import dataclasses
import difflib
import typing
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, ValidationError

from torchrl_prd.envs import check_task, TASKS
from torchrl_prd.modules.prd_critic import NORMALIZERS
from torchrl_prd.modules.relevance import RELEVANCE_ESTIMATORS
from torchrl_prd.objectives import PRD_MODES
from torchrl_prd.precision import PRECISIONS
from torchrl_prd.training.schema import ALGORITHMS, schema

__all__ = ["ConfigError", "options", "unknown_option", "validate_config"]


class ConfigError(ValueError):
    """A training option that is unknown, missing, mistyped, or has an impossible value."""


# --- the values' ranges (an option a family lacks, or set to null, is skipped) -----------------
CHOICES = {
    "algorithm.mode": PRD_MODES,
    "model.prd_critic.normalizer": NORMALIZERS,
    "algorithm.relevance.estimator": RELEVANCE_ESTIMATORS,
    "optim.precision": PRECISIONS,
}
# integers and their least value
AT_LEAST = {
    "task.n_agents": 1, "task.max_steps": 1, "collector.num_envs": 1,
    "collector.num_workers": 1, "collector.iterations": 1, "algorithm.epochs": 1,
    "algorithm.minibatches": 1, "algorithm.relevance_threshold.episodes": 0,
    "algorithm.critic_minibatch_episodes": 0, "eval.interval": 0, "eval.episodes": 0,
    "checkpoint.interval": 0, "algorithm.relevance.effect.hidden": 1,
    "algorithm.relevance.effect.fit_steps": 1, "algorithm.relevance.effect.minibatch_pairs": 1,
}
_UNIT: tuple[str, Callable[[float], bool]] = ("lie in [0, 1]", lambda v: 0 <= v <= 1)
_POSITIVE: tuple[str, Callable[[float], bool]] = ("be > 0", lambda v: v > 0)
# numbers and what they must be
RANGES = {
    "algorithm.gamma": _UNIT,
    "algorithm.critic_lambda": _UNIT,
    "algorithm.gae_lambda": _UNIT,
    "algorithm.relevance_threshold.start": _UNIT,
    "algorithm.relevance_threshold.end": _UNIT,
    "algorithm.relevance_threshold.relative": _UNIT,
    "algorithm.clip_epsilon": ("be in (0, 1)", lambda v: 0 < v < 1),
    "algorithm.relevance.smoothing": ("be in [0, 1)", lambda v: 0 <= v < 1),
    "algorithm.relevance.min_action_variance": ("be >= 0", lambda v: v >= 0),
    "algorithm.relevance.alpha": ("be in (0, 1)", lambda v: 0 < v < 1),
    "algorithm.relevance.hold": _UNIT,
    "algorithm.relevance.width": _POSITIVE,
    "algorithm.relevance.effect.fit_lr": _POSITIVE,
    "algorithm.relevance.effect.weight_decay": ("be >= 0", lambda v: v >= 0),
    "algorithm.target_update_tau": ("be in (0, 1]", lambda v: 0 < v <= 1),
    "model.prd_critic.null_floor": ("be in [0, 0.5)", lambda v: 0 <= v < 0.5),
    "optim.actor_lr": _POSITIVE,
    "optim.critic_lr": _POSITIVE,
    "optim.max_grad_norm": _POSITIVE,
    "distributed.timeout_s": _POSITIVE,
}


def _check_values(cfg: DictConfig) -> None:
    def value(path: str) -> Any:
        return OmegaConf.select(cfg, path, default=None)

    for path, choices in CHOICES.items():
        if value(path) is not None and value(path) not in choices:
            raise ConfigError(f"{path}={value(path)!r} must be one of {list(choices)}")
    for path, least in AT_LEAST.items():
        if value(path) is not None and value(path) < least:
            raise ConfigError(f"{path} must be an integer >= {least}, got {value(path)!r}")
    for path, (must, holds) in RANGES.items():
        if value(path) is not None and not holds(value(path)):
            raise ConfigError(f"{path}={value(path):.15g} must {must}")  # 0.0 shown as 0
    try:
        check_task(cfg.task.name)
    except ValueError as err:
        raise ConfigError(
            f"task.name={cfg.task.name!r} is unknown; available: {sorted(TASKS)}, "
            f"vmas/<scenario> or pettingzoo/<env> ({err})"
        ) from None
    algo = cfg.algorithm
    if algo.loss == "ppo" and algo.critic_lambda != algo.gae_lambda:
        raise ConfigError(
            f"algorithm.critic_lambda={algo.critic_lambda} must equal algorithm.gae_lambda="
            f"{algo.gae_lambda} for algorithm.loss=ppo: ClipPPOLoss's critic targets are GAE's "
            "λ-returns"
        )
    if algo.loss in ("coma", "coma_indiv") and algo.minibatches != 1:
        raise ConfigError(
            f"algorithm.minibatches={algo.minibatches} must be 1 for algorithm.loss={algo.loss}: "
            "its TD(λ) targets need whole trajectories"
        )


def validate_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` merged into the schema of its ``algorithm.loss`` (typed, in struct mode), or a
    one-line :class:`ConfigError` naming the option at fault: an unknown or missing option,
    a value of the wrong type, an unknown task/loss/mode, or an impossible size or rate."""
    loss = OmegaConf.select(cfg, "algorithm.loss")
    if loss not in ALGORITHMS:
        raise ConfigError(f"algorithm.loss={loss!r} must be one of {list(ALGORITHMS)}")
    try:
        cfg = OmegaConf.merge(schema(loss), cfg)
    except ConfigKeyError as err:
        raise ConfigError(unknown_option(err.full_key, loss)) from None
    except ValidationError as err:
        raise ConfigError(f"{err.full_key} must be {_expected(err)}, got {err.value!r}") from None
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"missing option(s): {', '.join(missing)}")
    _check_values(cfg)
    return typing.cast(DictConfig, cfg)


def _expected(err: ValidationError) -> str:
    """What the option ``err`` names must be: its field's type, or its list's item type."""
    if dataclasses.is_dataclass(err.object_type):
        return _type_name(typing.get_type_hints(err.object_type)[err.key])
    return _type_name(typing.get_args(err.ref_type)[0])


_TYPE_NAMES = {int: ("an integer", "integers"), float: ("a number", "numbers"),
               bool: ("true or false", "booleans"), str: ("a string", "strings")}


def _type_name(kind: Any) -> str:
    args = [arg for arg in typing.get_args(kind) if arg is not type(None)]
    if typing.get_origin(kind) is typing.Union:  # Optional[X]
        return f"{_type_name(args[0])} or null"
    if typing.get_origin(kind) is list:
        return f"a list of {_TYPE_NAMES[args[0]][1]}"
    return _TYPE_NAMES.get(kind, ("a mapping",))[0]


# --- option names --------------------------------------------------------------------------
def options(cfg: DictConfig) -> dict[str, Any]:
    """Every option of ``cfg`` by dotted name, with its resolved value (an empty or missing
    mapping, e.g. ``task.kwargs``, is one option)."""

    def flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
        out = {}
        for key, value in tree.items():
            if isinstance(value, dict) and value:
                out.update(flatten(value, f"{prefix}{key}."))
            else:
                out[f"{prefix}{key}"] = value
        return out

    return flatten(typing.cast(dict, OmegaConf.to_container(cfg, resolve=True)))


def unknown_option(key: str, loss: str | None = None) -> str:
    """One line for an option that a config of ``algorithm.loss=loss`` lacks (``None``: a
    config of any family, as in Hydra's override errors): the family it belongs to, else the
    closest valid options (else the valid names of its section)."""
    names = {name: set(options(schema(name))) for name in ALGORITHMS}
    valid = names[loss] if loss else set.intersection(*names.values())
    known = names[loss] if loss else set.union(*names.values())  # the suggestions

    def has(option_names: set[str]) -> bool:  # key, a section above options or a key below one
        return any(key == n or n.startswith(key + ".") or key.startswith(n + ".")
                   for n in option_names)

    if has(valid):  # Hydra's error for an option the composed config leaves out
        return f"{key} is not in this config: add it with +{key}=<value>"
    owners = [name for name, option_names in names.items() if has(option_names)]
    if owners:
        families = list(dict.fromkeys(ALGORITHMS[name].family for name in owners))
        return (f"{key} is an option of the {' and '.join(families)} "
                f"famil{'y' if len(families) == 1 else 'ies'} "
                f"(algorithm.loss={' | '.join(owners)}) only")
    section, _, name = key.rpartition(".")
    siblings = sorted(k for k in known if k.rpartition(".")[0] == section)
    close = _close_names(name, siblings) or _close_names(name, sorted(known))  # own section first
    if close:
        return f"unknown option {key}; did you mean {', '.join(close)}?"
    near = siblings if section else sorted({k.split(".")[0] for k in known})
    return f"unknown option {key}; valid: {', '.join(near)}"


def _close_names(name: str, keys: list[str]) -> list[str]:
    by_name: dict[str, list[str]] = {}
    for key in keys:
        by_name.setdefault(key.rpartition(".")[2], []).append(key)
    matches = difflib.get_close_matches(name, list(by_name), n=3, cutoff=0.7)
    return [key for match in matches for key in by_name[match]][:3]
