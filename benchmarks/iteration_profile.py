"""Where one training iteration's time goes: its parts, and how much of each is kernels.

Each row runs the training example's iteration (``examples/prd_ac.py``: collect a batch, the
updater's joint step and the critic's own steps, the ε schedule, the per-iteration metrics and
their logging to CSV) for ``--iterations`` iterations after one warm-up, under
``torch.profiler`` with a label around each part. The parts are labelled by wrapping this
run's own objects (the updater's and the loss's methods, the optimisers' ``step``), so the
library runs unchanged:

- ``collect``: the collector's batch of whole episodes;
- ``joint``, ``critic steps``: the updater's two stages; inside each, ``forward`` (the loss,
  with its advantages or TD(λ) targets), of it ``targets`` (the value estimator: GAE and the
  TD(λ) targets, the critic at the batch's boundaries), ``optimiser`` (the gradient clip and
  Adam), and ``backward`` (the rest of each step); ``policy`` (the fixed actor's one pass for
  all critic steps);
- ``metrics``: the episode and relevant-set metrics; ``logging``: the CSV logger's writes.

Columns: milliseconds per iteration, the share of the iteration, and ``kernels``: the share of
the part's time spent inside ATen operators (their self CPU time, the arithmetic plus the
operator's own dispatch), the rest being Python, tensordict and TorchRL code around them.

Usage::

    python benchmarks/iteration_profile.py                   # M = 4 (embedded default), 8, 30
    python benchmarks/iteration_profile.py --rows collision_v1:8 --iterations 10
"""
from __future__ import annotations

import contextlib
import functools
import tempfile
import time

import torch
from example_config import example_config, parse_rows, row_arguments
from torch.profiler import profile, ProfilerActivity, record_function

import torchrl_prd.objectives.updater as updater_module
from torchrl_prd.envs import known_influence_graph, task_info_keys
from torchrl_prd.objectives import PRDLoss
from torchrl_prd.training import build, episode_metrics, make_logger, relevance_metrics, start_batch

# the embedded default (M = 4, 25 steps), collision v1 at fig 2's size, paired agents at the paper's
DEFAULT_ROWS = ["paired_agents:4", "collision_v1:8", "paired_agents:30"]
PARTS = ["collect", "joint", "joint/forward", "joint/forward/targets", "joint/backward",
         "joint/optimiser", "critic steps", "critic steps/policy", "critic steps/forward",
         "critic steps/forward/targets", "critic steps/backward", "critic steps/optimiser",
         "metrics", "logging"]


STAGE = {"name": "joint"}  # the updater stage running now: which a shared function serves


def in_stage(part: str, fn):
    """``fn`` under the label ``<stage>/<part>``."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with record_function(f"{STAGE['name']}/{part}"):
            return fn(*args, **kwargs)

    return wrapper


def stage(name: str, fn):
    """``fn`` under the label ``name``, the stage of what it calls."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        STAGE["name"] = name
        with record_function(name):
            return fn(*args, **kwargs)

    return wrapper


# the functions every run shares, labelled once: the clip + optimiser step, the backward pass
updater_module.clipped_step = in_stage("optimiser", updater_module.clipped_step)
torch.Tensor.backward = in_stage("backward", torch.Tensor.backward)


def label_parts(run) -> None:
    """Label the run's own updater and loss methods with their parts."""
    updater, loss = run.updater, run.loss
    updater.joint_step = stage("joint", updater.joint_step)
    updater.fit_critic = stage("critic steps", updater.fit_critic)
    loss.forward = in_stage("forward", loss.forward)
    if hasattr(loss, "critic_loss"):
        loss.critic_loss = in_stage("forward", loss.critic_loss)
        loss.with_policy_inputs = in_stage("policy", loss.with_policy_inputs)
    if loss._value_estimator is not None:
        estimator = loss._value_estimator
        estimator.forward = in_stage("forward/targets", estimator.forward)


def kernel_time(event, thread: int) -> float:
    """The self CPU time (µs) of the ATen operators at or below ``event`` on ``thread``."""
    if event.thread != thread:
        return 0.0
    own = event.self_cpu_time_total if event.name.startswith("aten::") else 0.0
    return own + sum(kernel_time(child, thread) for child in event.cpu_children)


def profile_row(task: str, n_agents: int, iterations: int, extra: list[str]) -> dict:
    cfg = example_config(task, n_agents, iterations + 1, *extra)
    run = build(cfg)
    influence = known_influence_graph(run.env)
    info_keys = task_info_keys(cfg.task.name)
    label_parts(run)
    batches = iter(run.collector)
    with tempfile.TemporaryDirectory() as tmp, contextlib.chdir(tmp):
        logger = make_logger(cfg)

        def iteration(i: int) -> None:
            start_batch(run.collector, cfg.seed, i)
            with record_function("collect"):
                data = next(batches)
            run.update(data)
            run.collector.update_policy_weights_()
            with record_function("metrics"):
                metrics = episode_metrics(data, info_keys, prefix="train")
                if isinstance(run.loss, PRDLoss) and influence is not None:
                    metrics.update(relevance_metrics(run.loss, data, influence))
            with record_function("logging"):
                for name, value in metrics.items():
                    logger.log_scalar(name, value, step=i)

        iteration(0)  # warm-up
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            start = time.perf_counter()
            for i in range(1, iterations + 1):
                iteration(i)
            wall = time.perf_counter() - start
        run.collector.shutdown()
    totals = {part: [0.0, 0.0] for part in PARTS}  # µs: wall, kernels
    events = prof.events()
    main = next(event.thread for event in events if event.name == "collect")
    for event in events:
        # the training loop's thread: its wall time, and its own operators
        if event.name in totals and event.thread == main:
            totals[event.name][0] += event.time_range.elapsed_us()
            totals[event.name][1] += kernel_time(event, event.thread)
    return {"wall_ms": 1e3 * wall / iterations, "frames": run.frames // (iterations + 1),
            "parts": {part: (wall_us / 1e3 / iterations, kernels / max(wall_us, 1e-9))
                      for part, (wall_us, kernels) in totals.items()}}


def main() -> None:
    parser = row_arguments(__doc__.split("\n")[0], DEFAULT_ROWS, "for every row")
    parser.add_argument("--iterations", type=int, default=8)
    args = parse_rows(parser)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"{args.iterations} profiled iterations per row after 1 warm-up")
    for row in args.rows:
        task, n_agents = row.split(":")
        result = profile_row(task, int(n_agents), args.iterations, args.overrides)
        total = result["wall_ms"]
        print(f"\n{task} M = {n_agents}: {total:.0f} ms per iteration of {result['frames']} "
              f"frames (profiled)")
        print(f"  {'part':<30} {'ms/iter':>8} {'share':>6} {'kernels':>8}")
        for part in PARTS:
            ms, kernels = result["parts"][part]
            depth = part.count("/")
            name = "  " * depth + part.rsplit("/", 1)[-1]
            print(f"  {name:<30} {ms:>8.1f} {ms / total:>6.0%} {kernels:>8.0%}")
        accounted = sum(result["parts"][p][0] for p in PARTS if "/" not in p)
        print(f"  {'other (counters, ε, sync)':<30} {total - accounted:>8.1f} "
              f"{(total - accounted) / total:>6.0%}")


if __name__ == "__main__":
    main()
