"""Training throughput of the PRD examples at fp32 and bf16, against the machine's matmul peak.

Env-steps/s of full training iterations (collection + update + metrics), and the update's
arithmetic rate as a fraction of the bf16 matmul peak measured in the same run.

Each row composes the Hydra config of ``examples/prd_ac.py`` (``+task=<task>``,
``task.n_agents``, ``collector.num_envs``, ``algorithm``, ``optim.precision``) and runs what one
iteration of the script runs: the collector's batch of whole episodes, one
:class:`~torchrl_prd.ActorCriticUpdater` step (the joint actor-critic step and the critic-only
minibatch steps), the ε schedule, the policy-weight sync, and the per-iteration metrics (episode rewards
and, for PRD, the relevant-set precision/recall, which costs one more critic pass). Every row
runs once per ``--algorithms`` and ``--precisions`` entry, the runs interleaved iteration by
iteration (iteration i of each before iteration i + 1 of any), so that drift in the machine's
load hits all alike. The rate is frames / wall time over ``--iterations`` iterations after one
warm-up iteration (``--research-iterations`` for the 1-env rows, whose iterations are short).

Before the rows, the run measures the machine's matmul peak, fp32 and bf16 (the best of
:data:`PEAK_REPEATS` products of each of :data:`PEAK_SHAPES`: the issue's
[8192 x 1024] @ [1024 x 1024] and smaller, cache-resident ones, which reach a higher rate on
the AMX units), and prints both in the header. After a row's timed iterations, one more
``run.update`` on its last batch is counted by :class:`torch.utils.flop_counter.FlopCounterMode`
(matrix products, forward and backward, of every step of the update; element-wise work is not
counted), outside the timing.

Columns:

* ``envs``, ``frames``: episodes and env-steps per batch (= per update); ``envs`` 1 is the
  research code's batch, one episode of ``max_steps`` per update, so ``ratio`` compares like
  with like (our update adds one critic-only step to the joint step;
  ``algorithm.critic_minibatch_episodes=0`` drops it).
* ``prec``: ``optim.precision`` (bf16: the networks' forward passes under autocast).
* ``collect``, ``update``, ``metrics``: seconds per iteration (``update``: ``run.update`` and
  the weight sync).
* ``env-steps/s``: frames / total time; ``bf16 x``: bf16's env-steps/s over fp32's, and
  ``upd x`` fp32's update seconds over bf16's (on the bf16 line).
* ``GFLOP``: one update's counted FLOPs; ``GFLOP/s``: them over the mean ``update`` seconds;
  ``%peak``: that as a fraction of the measured bf16 matmul peak (the fp32 peak when
  ``--precisions`` leaves bf16 out, and its peak is not measured), with the issue's verdict at
  M = 30 (:data:`PEAK_TARGET`).
* ``paper``, ``ratio``, ``target``: the reference tasks' rate of the paper's code on the same
  kind of 2-core CPU machine (issue 5: 43 env-steps/s on paired agents M = 30, 447 on
  collision v1 M = 8), ours over it, and the issue's target ratio (ok / MISSED).

Usage::

    python benchmarks/train_throughput.py                       # the reference rows, fp32 + bf16
    python benchmarks/train_throughput.py --all-tasks           # + the other paper tasks
    python benchmarks/train_throughput.py --rows collision_v1:8:32 --iterations 2
    python benchmarks/train_throughput.py --rows paired_agents:30:research --precisions bf16
    python benchmarks/train_throughput.py --rows paired_agents:30:64 --profile
    python benchmarks/train_throughput.py --rows collision_v1:8:128 --algorithms prd_ac coma
    python benchmarks/train_throughput.py --rows paired_agents:30:32 --algorithms prd_ac \
        prd_ac,algorithm.critic_in_joint_step=false mappo   # an algorithm's own overrides

The default rows are the two reference tasks, each at the research code's batch, the example's
default 32 envs and a larger batch (64 / 128); ``--all-tasks`` adds the other paper tasks. A row
is ``task[:M[:num_envs]]``; M defaults to the task config's, num_envs to ``--num-envs``
(``research``: 1, the research code's batch). ``--profile`` times the parts of the update on
each run's last batch (advantage, loss forward, backward, optimiser steps, critic-only steps,
relevance metrics), then profiles one whole update: its wall time split into the matrix
products' operators, the other operators and the time outside any operator (Python,
tensordict, autograd's bookkeeping), and torch's top operators. An ``--algorithms`` entry may
carry Hydra overrides of its own after commas; trailing arguments are Hydra overrides for
every row. On a machine that other jobs share, ``--threads 1`` keeps the timings sane: two
threads on oversubscribed cores wait on each other (10-40x slower updates, seen here).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig
from torch.utils.flop_counter import FlopCounterMode

from torchrl_prd.envs import influence_graph, task_info_keys, TASKS
from torchrl_prd.objectives import clipped_step, PRDLoss
from torchrl_prd.training import (
    build,
    episode_metrics,
    frames_per_batch,
    relevance_metrics,
    TrainingRun,
    validate_config,
)
from torchrl_prd.precision import autocast, PRECISIONS

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"

# Paper code, env-steps/s on a 2-core CPU machine, and the target ratio: (task, M).
REFERENCE = {("paired_agents", 30): (43.0, 100.0), ("collision_v1", 8): (447.0, 30.0)}
# Issue 13: the update at >= 20 % of the measured bf16 matmul peak at M = 30.
PEAK_TARGET = (30, 0.20)
# A row's num_envs spelling for the research code's batch: one episode per update.
RESEARCH_BATCH = "research"
# Per reference task: the research code's batch, the example's default 32 envs, a larger one.
REFERENCE_ROWS = [
    "paired_agents:30:research",
    "paired_agents:30:32",
    "paired_agents:30:64",
    "collision_v1:8:research",
    "collision_v1:8:32",
    "collision_v1:8:128",
]
OTHER_TASK_ROWS = ["collision_v2", "collision_v3", "social_dilemma", "factory"]
# (m, k, n) of the peak's products: the shape, and smaller, cache-resident ones, which
# on this kind of Xeon reach a higher bf16 rate (~1.4-2.7 vs ~0.7-1.1 TFLOP/s, 2 busy cores).
PEAK_SHAPES = [(8192, 1024, 1024), (2048, 1024, 1024), (4096, 512, 512), (8192, 256, 256)]
PEAK_REPEATS = 10


@dataclass(frozen=True)
class Row:
    """One line of the table before its algorithm and precision: a task at a size and batch."""

    task: str
    n_agents: int | None  # None: the task config's
    num_envs: int


def parse_row(row: str, num_envs: int) -> Row:
    """``task[:M[:num_envs]]`` (num_envs ``research``: 1) with ``num_envs`` as the default."""
    task, *rest = row.split(":")
    if task not in TASKS:
        raise SystemExit(f"--rows {row!r}: unknown task {task!r}; available: {sorted(TASKS)}")
    n_agents = int(rest[0]) if rest and rest[0] else None
    if len(rest) > 1:
        num_envs = 1 if rest[1] == RESEARCH_BATCH else int(rest[1])
    return Row(task, n_agents, num_envs)


def compose_config(
    row: Row,
    algorithm: str,
    precision: str,
    iterations: int,
    extra: list[str] = (),
) -> DictConfig:
    """The config ``examples/prd_ac.py`` would run with these command-line overrides."""
    overrides = [
        f"+task={row.task}",
        f"algorithm={algorithm}",
        f"collector.num_envs={row.num_envs}",
        f"collector.iterations={iterations}",
        f"optim.precision={precision}",
        "eval.interval=0",
        "checkpoint.interval=0",
        "progress_bar=false",
        *extra,
    ]
    if row.n_agents is not None:
        overrides.append(f"task.n_agents={row.n_agents}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name="prd_ac", overrides=overrides)
    return validate_config(cfg)


def matmul_peak(
    dtype: torch.dtype, shapes=PEAK_SHAPES, repeats: int = PEAK_REPEATS
) -> tuple[float, tuple[int, int, int]]:
    """The best FLOP/s of ``repeats`` [m x k] @ [k x n] products of each shape, and its shape."""
    best = (0.0, shapes[0])
    for m, k, n in shapes:
        a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
        a @ b  # the first product pays for oneDNN's kernel selection
        seconds = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            a @ b
            seconds = min(seconds, time.perf_counter() - start)
        best = max(best, (2 * m * k * n / seconds, (m, k, n)))
    return best


class _TotalOnly:
    """Stands in for FlopCounterMode's per-module tracker, which fails on TensorDictParams
    (it compares modules with ``==``, which a tensordict answers elementwise): we read only
    the total, which the counter files under "Global"."""

    parents = {"Global"}

    def __enter__(self):
        return self

    def __exit__(self, *args):
        return None


def update_flops(run: TrainingRun, data) -> int:
    """FLOPs of one ``run.update(data)`` at the run's precision: the matrix products, forward
    and backward, of the joint step and the critic-only steps. It is a real update (the
    networks step), so count after timing."""
    counter = FlopCounterMode(display=False)
    counter.mod_tracker = _TotalOnly()
    with counter:
        run.update(data)
    return counter.get_total_flops()


class TimedRun:
    """One config's run, stepped an iteration at a time, with each iteration's seconds."""

    def __init__(self, cfg: DictConfig):
        self.run = build(cfg)  # what the training example builds
        self.influence = influence_graph(self.run.env)
        self.info_keys = task_info_keys(cfg.task.name)
        self.batches = iter(self.run.collector)
        self.times = {"collect": [], "update": [], "metrics": []}
        self.frames = []
        self.data = None

    def iterate(self) -> None:
        """One iteration of the training example: collect, update and sync, metrics."""
        run = self.run
        start = time.perf_counter()
        self.data = next(self.batches)
        collected = time.perf_counter()
        run.update(self.data)
        run.collector.update_policy_weights_()
        updated = time.perf_counter()
        episode_metrics(self.data, self.info_keys, prefix="train")
        if isinstance(run.loss, PRDLoss):
            relevance_metrics(
                run.loss, self.data, self.influence, precision=run.cfg.optim.precision
            )
        done = time.perf_counter()
        self.times["collect"].append(collected - start)
        self.times["update"].append(updated - collected)
        self.times["metrics"].append(done - updated)
        self.frames.append(self.data.numel())

    def timings(self) -> dict[str, float]:
        """Rate and seconds per iteration after the warm-up one."""
        # the first iteration pays for lazy initialisation and allocator warm-up
        per_iter = {name: sum(t[1:]) / len(t[1:]) for name, t in self.times.items()}
        total = sum(sum(t[1:]) for t in self.times.values())
        return {"steps_per_s": sum(self.frames[1:]) / total, **per_iter}


def measure(cfgs: dict, *, profile: bool) -> dict:
    """Each config's :meth:`TimedRun.timings` and ``update_flops`` (on its last batch), keyed as
    ``cfgs``; the configs' iterations interleaved."""
    runs = {key: TimedRun(cfg) for key, cfg in cfgs.items()}
    for _ in range(min(cfg.collector.iterations for cfg in cfgs.values())):
        for timed in runs.values():
            timed.iterate()
    results = {}
    for key, timed in runs.items():
        timed.run.collector.shutdown()
        results[key] = {**timed.timings(), "update_flops": update_flops(timed.run, timed.data)}
        if profile:
            profile_update(timed.run, timed.data, timed.influence)
    return results


def profile_update(run: TrainingRun, data, influence) -> None:
    """Seconds of each part of one update on ``data``, then torch's top operators."""
    loss, cfg = run.loss, run.cfg
    precision = cfg.optim.precision

    def timed(fn):
        start = time.perf_counter()
        with autocast(precision, cfg.device):
            out = fn()
        return out, time.perf_counter() - start

    parts = {}
    batch = data  # as collected: what the critic-only steps get in training
    if hasattr(loss, "compute_advantage"):
        data, parts["advantage (value estimator, no grad)"] = timed(
            lambda: loss.compute_advantage(batch)
        )
    terms, parts["loss forward (actor + critic, grad)"] = timed(lambda: loss(data))
    total = terms["loss_objective"] + terms["loss_entropy"] + terms["loss_critic"]
    _, parts["backward"] = timed(total.backward)
    updater = run.updater
    _, parts["clip + optimiser steps"] = timed(
        lambda: [clipped_step(o, cfg.optim.max_grad_norm)
                 for o in (updater.actor_optim, updater.critic_optim)]
    )
    for optim in (updater.actor_optim, updater.critic_optim):
        optim.zero_grad(set_to_none=True)
    steps = updater.critic_steps(batch.shape[0])
    # on the collected batch: targets recomputed per step, as in training
    _, parts[f"critic-only steps ({steps})"] = timed(lambda: updater.fit_critic(batch))
    if isinstance(loss, PRDLoss):
        _, parts["relevance metrics (critic, no grad)"] = timed(
            lambda: relevance_metrics(loss, data, influence, precision=precision)
        )
    print(f"  profile of one update on {data.numel()} frames at {precision}:")
    for name, seconds in parts.items():
        print(f"    {name:<40} {seconds:8.3f} s")

    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        run.update(batch)
        wall = time.perf_counter() - start
    averages = prof.key_averages()
    split = operator_split(averages, wall)
    print(
        f"  one profiled update: {wall:.3f} s wall, {split['calls']} operator calls; "
        + ", ".join(
            f"{name.replace('_', ' ')} {split[name]:.3f} s ({split[name] / wall:.0%})"
            for name in ("matrix_products", "other_operators", "outside_operators")
        )
    )
    print(averages.table(sort_by="self_cpu_time_total", row_limit=12))


# the operators that run matrix products (forward and backward of Linear, matmul, bmm)
MATRIX_PRODUCTS = frozenset(
    ["aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::addmv", "aten::addmv_",
     "aten::mv"]
)


def operator_split(averages, wall: float) -> dict[str, float]:
    """One update's ``wall`` seconds split by a profile of it (``key_averages()``): the matrix
    products' operators (:data:`MATRIX_PRODUCTS`), the other ATen operators (element-wise
    passes, reductions, copies, the optimisers' kernels) and the time outside any operator
    (Python, tensordict, autograd's bookkeeping), in seconds; ``calls``: the operator calls.
    Self times, so an operator that calls another is not counted twice."""
    ops = [e for e in averages if e.key.startswith("aten::")]
    matmul = sum(e.self_cpu_time_total for e in ops if e.key in MATRIX_PRODUCTS) / 1e6
    other = sum(e.self_cpu_time_total for e in ops if e.key not in MATRIX_PRODUCTS) / 1e6
    return {
        "matrix_products": matmul,
        "other_operators": other,
        "outside_operators": max(wall - matmul - other, 0.0),
        "calls": sum(e.count for e in ops),
    }


def speed_ups(results: dict[str, dict[str, float]]) -> tuple[str, str]:
    """bf16 over fp32: env-steps/s and update speed (``-`` unless both were measured)."""
    if not {"fp32", "bf16"} <= results.keys():
        return "-", "-"
    fp32, bf16 = results["fp32"], results["bf16"]
    return (f"{bf16['steps_per_s'] / fp32['steps_per_s']:.2f}x",
            f"{fp32['update'] / bf16['update']:.2f}x")


def peak_column(n_agents: int, flops_per_s: float, peak: float) -> str:
    """The update's fraction of ``peak`` (bf16's, or fp32's when bf16 is not measured), with
    the issue's verdict at its M."""
    fraction = flops_per_s / peak
    target_m, target = PEAK_TARGET
    verdict = ("ok" if fraction >= target else "MISSED") if n_agents == target_m else ""
    return f"{fraction:>6.1%} {verdict:<6}"


def verdict_columns(task: str, n_agents: int, steps_per_s: float) -> str:
    reference = REFERENCE.get((task, n_agents))
    if not reference:
        return f"{'-':>6} {'-':>7} {'-':>7}"
    paper, target = reference
    ratio = steps_per_s / paper
    return f"{paper:>6.0f} {ratio:>6.1f}x {target:>6.0f}x {'ok' if ratio >= target else 'MISSED'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", nargs="+", default=REFERENCE_ROWS,
                        help="task[:M[:num_envs]], num_envs 'research' = 1 episode per update")
    parser.add_argument("--all-tasks", action="store_true",
                        help=f"add the other paper tasks' rows: {' '.join(OTHER_TASK_ROWS)}")
    parser.add_argument("--num-envs", type=int, default=64, help="default envs per row")
    parser.add_argument("--algorithms", nargs="+", default=["prd_ac"],
                        help="algorithm names, each optionally with Hydra overrides of its own "
                        "after commas, e.g. prd_ac,algorithm.critic_in_joint_step=false")
    parser.add_argument("--precisions", nargs="+", default=list(PRECISIONS),
                        choices=list(PRECISIONS), help="optim.precision of each row's runs")
    parser.add_argument("--iterations", type=int, default=3,
                        help="iterations per row, the first of which is warm-up")
    parser.add_argument("--research-iterations", type=int, default=11,
                        help="iterations of the research-batch (1-env) rows, whose one-episode "
                        "iterations are too short to time a few of")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("overrides", nargs="*", help="extra Hydra overrides for every row, "
                        "e.g. model.prd_critic.hidden_dim=128")
    args = parser.parse_args()
    if min(args.iterations, args.research_iterations) < 2:
        parser.error("--iterations and --research-iterations must be >= 2 (the first is warm-up)")
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = [parse_row(row, args.num_envs)
            for row in args.rows + (OTHER_TASK_ROWS if args.all_tasks else [])]

    # only the precisions asked for: without native bf16 (e.g. AMD Zen 3) its peak takes minutes
    peaks = {name: matmul_peak(dtype) for name, dtype in
             [("fp32", torch.float32), ("bf16", torch.bfloat16)] if name in args.precisions}
    peak_name = "bf16" if "bf16" in peaks else "fp32"
    peak = peaks[peak_name][0]
    print(f"torch {torch.__version__}, cpu, {torch.get_num_threads()} thread(s), "
          f"{args.iterations - 1} timed iteration(s) per row "
          f"({args.research_iterations - 1} for 1-env rows) after 1 warm-up")
    print(f"matmul peak, best of {PEAK_REPEATS} products of each (m, k, n) in {PEAK_SHAPES}: "
          + ", ".join(f"{name} {flops / 1e9:.0f} GFLOP/s at [{m} x {k}] @ [{k} x {n}]"
                      for name, (flops, (m, k, n)) in peaks.items()))
    header = (f"{'task':<15} {'algorithm':<10} {'M':>3} {'envs':>5} {'frames':>6} {'prec':>4} "
              f"{'collect':>8} {'update':>8} {'metrics':>8} {'env-steps/s':>11} "
              f"{'bf16 x':>6} {'upd x':>6} {'GFLOP':>7} {'GFLOP/s':>7} {'%peak':>6} {'':<6} "
              f"{'paper':>6} {'ratio':>7} {'target':>7}")
    print(header + "\n" + "-" * len(header))
    for row in rows:
        iterations = args.research_iterations if row.num_envs == 1 else args.iterations
        # every algorithm and precision of a row in one measurement, iterations interleaved
        cfgs = {(algorithm, precision): compose_config(
                    row, algorithm.split(",")[0], precision, iterations,
                    [*args.overrides, *algorithm.split(",")[1:]])
                for algorithm in args.algorithms for precision in args.precisions}
        measured = measure(cfgs, profile=args.profile)
        for algorithm in args.algorithms:
            results = {precision: measured[algorithm, precision] for precision in args.precisions}
            speed_up = speed_ups(results)
            for precision, result in results.items():
                cfg = cfgs[algorithm, precision]
                n_agents = cfg.task.n_agents
                flops_per_s = result["update_flops"] / result["update"]
                gains = speed_up if precision == "bf16" else ("-", "-")
                print(f"{row.task:<15} {algorithm:<10} {n_agents:>3} {row.num_envs:>5} "
                      f"{frames_per_batch(cfg):>6} {precision:>4} {result['collect']:>7.2f}s "
                      f"{result['update']:>7.2f}s {result['metrics']:>7.2f}s "
                      f"{result['steps_per_s']:>11.0f} {gains[0]:>6} {gains[1]:>6} "
                      f"{result['update_flops'] / 1e9:>7.1f} {flops_per_s / 1e9:>7.0f} "
                      f"{peak_column(n_agents, flops_per_s, peak)} "
                      f"{verdict_columns(row.task, n_agents, result['steps_per_s'])}",
                      flush=True)
    print("collect/update/metrics: seconds per iteration; env-steps/s = frames / total time; "
          "envs 1 = the research code's batch (one episode per update); %peak: the update's "
          f"GFLOP/s over the {peak_name} matmul peak above")


if __name__ == "__main__":
    main()
