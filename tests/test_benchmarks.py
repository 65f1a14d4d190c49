"""The training-throughput benchmark's helpers on a tiny run: rows, the matmul peak, the
update's FLOP count, the profile's split and the interleaved fp32 / bf16 measurement."""
from __future__ import annotations

import importlib.util
import sys
from types import SimpleNamespace

import pytest
import torch
from conftest import ROOT, tiny_config

from torchrl_prd.training import build, frames_per_batch


def load_benchmark(name: str):
    """``benchmarks/<name>.py`` as a module, without running its main."""
    if str(ROOT / "benchmarks") not in sys.path:  # as when run as a script: its helpers
        sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


bench = load_benchmark("train_throughput")


def test_research_row_is_one_episode_per_update():
    row = bench.parse_row("collision_v1:8:research", num_envs=64)
    assert row == bench.Row("collision_v1", 8, 1)
    cfg = bench.compose_config(row, "prd_ac", "bf16", iterations=2)
    assert frames_per_batch(cfg) == cfg.task.max_steps
    assert cfg.optim.precision == "bf16"
    assert bench.parse_row("factory", num_envs=64) == bench.Row("factory", None, 64)


def test_matmul_peak_is_the_best_shape():
    shapes = [(64, 64, 64), (128, 64, 32)]
    flops_per_s, shape = bench.matmul_peak(torch.float32, shapes, repeats=2)
    assert flops_per_s > 0 and shape in shapes


def test_update_flops_count_the_critic_only_steps_at_either_precision():
    data = next(iter(build(tiny_config()).collector))
    counts = {
        (precision, size): bench.update_flops(build(tiny_config(
            f"optim.precision={precision}", f"algorithm.critic_minibatch_episodes={size}")), data)
        for precision in ("fp32", "bf16") for size in (0, 2)
    }
    # the same products run under autocast, so bf16 counts what fp32 counts
    assert counts["fp32", 2] == counts["bf16", 2] and counts["fp32", 0] == counts["bf16", 0]
    assert counts["fp32", 2] > counts["fp32", 0] > 0  # the critic-only steps are part of it


def test_measure_runs_both_precisions_side_by_side():
    cfgs = {p: tiny_config(f"optim.precision={p}") for p in ("fp32", "bf16")}
    results = bench.measure(cfgs, profile=False)
    assert results.keys() == {"fp32", "bf16"}
    for result in results.values():
        assert result["steps_per_s"] > 0 and result["update"] > 0
    assert results["fp32"]["update_flops"] == results["bf16"]["update_flops"] > 0
    assert bench.speed_ups(results)[0].endswith("x")


def test_operator_split_counts_each_operator_once_and_the_rest_as_outside():
    def event(key, self_us, count=1):
        return SimpleNamespace(key=key, self_cpu_time_total=self_us, count=count)

    averages = [
        event("aten::mm", 300_000, 4),  # self times in microseconds, as the profiler's
        event("aten::addmm", 100_000, 2),
        event("aten::tanh", 50_000, 2),
        event("aten::linear", 10_000, 2),  # calls addmm: its self time is its own share only
        event("Optimizer.step#Adam.step", 40_000),  # not an operator: counted as outside
    ]
    split = bench.operator_split(averages, wall=0.6)
    assert split["matrix_products"] == pytest.approx(0.4)
    assert split["other_operators"] == pytest.approx(0.06)
    assert split["outside_operators"] == pytest.approx(0.14)
    assert split["calls"] == 10


critic_steps = load_benchmark("critic_steps")


def test_critic_step_variants_compute_the_same_loss_and_restore_the_run():
    run = build(tiny_config())
    data = run.loss.with_policy_inputs(next(iter(run.collector)))
    for name in critic_steps.VARIANTS:
        shipped = run.loss.critic_loss(data)["loss_critic"]
        with critic_steps.variant(run, name):
            torch.testing.assert_close(run.loss.critic_loss(data)["loss_critic"], shipped)
            fused = {group["fused"] for group in run.updater.critic_optim.param_groups}
            assert fused == ({True} if name.endswith("fused Adam") else {None})
            run.updater.fit_critic(data)  # every variant steps
    assert "_critic_only_loss" not in run.loss.__dict__
    assert {group["fused"] for group in run.updater.critic_optim.param_groups} == {True}
