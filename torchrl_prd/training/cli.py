"""The Hydra command line of the training example: where a resumed run writes, and config
errors in one line.

``conf/prd_ac.yaml`` sets ``hydra.run.dir: ${resumed_run_dir_or:<a new directory>}``, so that
``resume=<checkpoint or run dir>`` continues in the run's own directory (logs and checkpoints
together) instead of a new one, and ``hydra.output_subdir: ${unless_resuming:.hydra}``, so that
the run's ``.hydra/config.yaml`` stays the one it started with (each checkpoint stores the
config it was written under); call :func:`register_resolvers` before Hydra composes.
:func:`register_external_tasks` (also before) makes every VMAS built-in scenario and installed
PettingZoo env a choice of the ``task`` group: ``+task=vmas/<scenario>``,
``+task=pettingzoo/<env>``.

A config error (an unknown or missing option, a bad value, an unknown config choice, a path
that holds no checkpoint) is reported as one line without a traceback: :func:`run_cli` runs
the ``@hydra.main`` function and reports errors in composing the config,
:func:`exit_on_config_error` (under ``@hydra.main``) those the job raises. ``HYDRA_FULL_ERROR=1``
keeps Hydra's reports with the traceback.
"""
from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Any, Callable

from hydra.core.config_store import ConfigStore
from hydra.errors import CompactHydraException, ConfigCompositionException, MissingConfigException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

from torchrl_prd.envs import external_task_names
from torchrl_prd.envs.base import TaskArgumentError
from torchrl_prd.envs.external import EXTERNAL_TASK_DEFAULTS, PETTINGZOO
from torchrl_prd.training.checkpoint import CheckpointError, RUN_CONFIG, run_dir_of
from torchrl_prd.training.config import ConfigError, unknown_option
from torchrl_prd.training.distributed import rank_overrides, world_size

__all__ = [
    "config_error_line",
    "exit_on_config_error",
    "register_external_tasks",
    "register_resolvers",
    "resumed_run_dir_or",
    "run_cli",
    "unless_resuming",
]

# errors in what the user asked for, as opposed to errors in the code
CONFIG_ERRORS = (
    CompactHydraException, OmegaConfBaseException, ConfigError, CheckpointError, TaskArgumentError
)


def resumed_run_dir_or(new_dir: str, *, _root_: DictConfig) -> str:
    """The directory of the run ``resume`` points at (a checkpoint in it, or the run
    directory itself), else ``new_dir``. Hydra resolves it in the directory the command was
    started in, so a relative ``resume`` works."""
    resume = _root_.get("resume")
    if not resume:
        return new_dir
    path = Path(resume)
    run_dir = path if (path / RUN_CONFIG).is_file() else run_dir_of(path)
    return str(run_dir) if run_dir is not None else new_dir


def unless_resuming(value: str, *, _root_: DictConfig) -> str | None:
    """``value``, or ``None`` for a resumed run (Hydra then writes no ``.hydra/`` folder)."""
    return None if _root_.get("resume") else value


def register_resolvers() -> None:
    OmegaConf.register_new_resolver("resumed_run_dir_or", resumed_run_dir_or, replace=True)
    OmegaConf.register_new_resolver("unless_resuming", unless_resuming, replace=True)


# Hydra's flags that list the config groups' choices
_HELP_FLAGS = ("-h", "--help", "--hydra-help", "-i", "--info", "-sc", "--shell-completion")


def register_external_tasks(pettingzoo: bool | None = None) -> None:
    """A ``task`` config for every external task (``task/vmas/<scenario>``,
    ``task/pettingzoo/<env>``) in Hydra's ConfigStore, with its defaults
    (:data:`~torchrl_prd.envs.external.EXTERNAL_TASK_DEFAULTS`).

    The PettingZoo envs only with ``pettingzoo``, by default when the command line names one
    (``pettingzoo/``) or asks for Hydra's help: finding them imports every installed family,
    0.34-0.38 s of start-up here that other runs need not pay."""
    if pettingzoo is None:
        pettingzoo = any(PETTINGZOO in arg or arg in _HELP_FLAGS for arg in sys.argv[1:])
    store = ConfigStore.instance()
    for task in external_task_names(pettingzoo):
        source, _, name = task.partition("/")
        node = {"name": task, **EXTERNAL_TASK_DEFAULTS[source + "/"](name)}
        store.store(group=f"task/{source}", name=name, node=node, package="task")


def config_error_line(err: BaseException) -> str:
    """``err`` (Hydra's composition errors, a :class:`ConfigError`, a
    :class:`CheckpointError`) as one line that names the option at fault."""
    message = str(err)
    if isinstance(err, MissingConfigException) and err.missing_cfg_file and err.options:
        group, _, choice = err.missing_cfg_file.rpartition("/")
        return f"{group}={choice}: no such choice in conf/{group}/; available: " + ", ".join(
            err.options
        )
    if isinstance(err, ConfigCompositionException) and message.startswith("Could not"):
        # Hydra's errors in applying an override carry no key or override, only a message: the
        # key is the first name it quotes, the override it suggests its last word
        key = message.split("'")[1]
        if isinstance(err.__cause__, (ConfigAttributeError, ConfigKeyError)):  # not in the config
            return unknown_option(key)
        if message.startswith("Could not append"):
            return f"+{key}: {key} is already an option; set it without the +"
        if "No match in the defaults list" in message:
            return f"{key} has no default choice to override: write {message.split()[-1]}"
    first_paragraph = message.split("\n\n")[0]
    return " ".join(line.strip() for line in first_paragraph.splitlines() if line.strip())


_one_line_reports = False  # True while run_cli runs a command without HYDRA_FULL_ERROR=1


def _exit(err: BaseException) -> None:
    sys.exit(f"error: {config_error_line(err)} (HYDRA_FULL_ERROR=1 shows the traceback)")


def run_cli(main: Callable[[], Any]) -> None:
    """Run ``main`` (a ``@hydra.main`` function); exit with one line on a config error. The
    ranks after the first of a torchrun job write no run directory (:func:`rank_overrides`)."""
    global _one_line_reports
    if world_size() > 1 and {"-m", "--multirun"} & set(sys.argv):
        sys.exit("error: a torchrun job is one run: drop -m / --multirun (sweeps run without it)")
    sys.argv += rank_overrides()
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra then raises its errors instead of printing
    _one_line_reports = True
    try:
        main()
    except CONFIG_ERRORS as err:
        _exit(err)
    finally:
        del os.environ["HYDRA_FULL_ERROR"]
        _one_line_reports = False


def exit_on_config_error(task: Callable[[DictConfig], Any]) -> Callable[[DictConfig], Any]:
    """Decorate a Hydra task function: under :func:`run_cli`, a config error it raises exits
    with one line (before Hydra adds its own "Error executing job" line)."""

    @functools.wraps(task)
    def job(cfg: DictConfig) -> Any:
        try:
            return task(cfg)
        except CONFIG_ERRORS as err:
            if not _one_line_reports:
                raise
            _exit(err)

    return job
