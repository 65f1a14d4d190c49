"""The plotting command and the run analysis behind it: curves, summaries, attention maps."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import load_example
import yaml

from torchrl_prd.analysis import (
    aggregate_curves,
    align_curves,
    attention_weights,
    final_summary,
    find_runs,
    NoAttentionError,
    read_scalar,
    smooth,
)

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY = [
    "collector.iterations=2", "collector.num_envs=2", "task.max_steps=5", "eval.interval=0",
    "progress_bar=false",
]


def _load_plot_module():
    return load_example("plot")


plot = _load_plot_module()


def fake_run(root: Path, *, task="paired_agents", n_agents=4, algorithm="prd_ac", loss="prd",
             seed=0, steps=(), values=(), metric="train/episode_reward") -> Path:
    """A run directory with the config fields and CSV layout of ``examples/prd_ac.py``."""
    run = root / task / algorithm / f"seed{seed}"
    (run / ".hydra").mkdir(parents=True)
    config = {"task": {"name": task, "n_agents": n_agents},
              "algorithm": {"name": algorithm, "loss": loss}, "seed": seed}
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump(config))
    scalars = run / "logs" / f"{task}_{algorithm}_seed{seed}" / "scalars" / f"{metric}.csv"
    scalars.parent.mkdir(parents=True)
    scalars.write_text("".join(f"{s},{v}\n" for s, v in zip(steps, values)))
    return run


def assert_png(path: Path) -> None:
    assert path.is_file() and path.read_bytes()[:8] == PNG_MAGIC


# --- aggregation maths on hand-made runs ------------------------------------------------------
def test_smooth_is_a_trailing_moving_average():
    np.testing.assert_allclose(smooth(np.array([1.0, 3.0, 5.0, 7.0]), 2), [1.0, 2.0, 4.0, 6.0])
    np.testing.assert_array_equal(smooth(np.array([1.0, 2.0]), 1), [1.0, 2.0])
    with pytest.raises(ValueError, match="window"):
        smooth(np.array([1.0]), 0)


def test_align_curves_interpolates_onto_the_common_range():
    a = (np.array([0.0, 10.0, 20.0]), np.array([0.0, 10.0, 20.0]))
    b = (np.array([5.0, 25.0]), np.array([1.0, 1.0]))
    grid, values = align_curves([a, b], num_points=3)
    np.testing.assert_allclose(grid, [5.0, 12.5, 20.0])  # no extrapolation past either seed
    np.testing.assert_allclose(values, [[5.0, 12.5, 20.0], [1.0, 1.0, 1.0]])
    with pytest.raises(ValueError, match="do not overlap"):
        align_curves([(np.array([0.0, 1.0]), np.zeros(2)), (np.array([2.0, 3.0]), np.zeros(2))])


def test_read_scalar_skips_headers_and_non_finite_and_keeps_the_last_duplicate(tmp_path):
    run = fake_run(tmp_path, steps=[2, 1, 3, 3], values=[20.0, 10.0, float("nan"), 30.0])
    path = next(run.glob("logs/*/scalars/train/episode_reward.csv"))
    path.write_text("step,value\n" + path.read_text())
    steps, values = read_scalar(run, "train/episode_reward")
    np.testing.assert_array_equal(steps, [1, 2, 3])
    np.testing.assert_array_equal(values, [10.0, 20.0, 30.0])
    with pytest.raises(FileNotFoundError, match="eval/episode_reward"):
        read_scalar(run, "eval/episode_reward")


def test_runs_group_by_task_size_and_algorithm(tmp_path):
    steps = np.arange(5, 101, 5)  # 20 batches of 5 episodes
    for seed, offset in ((0, 0.0), (1, 2.0)):
        fake_run(tmp_path / "a", seed=seed, steps=steps, values=steps + offset)
    fake_run(tmp_path / "b", algorithm="shared_ac", steps=steps, values=-steps)
    fake_run(tmp_path / "c", n_agents=8, steps=steps, values=steps)  # another experiment
    runs = find_runs([tmp_path, tmp_path / "a"])  # a run reached twice counts once
    assert [r.key for r in runs] == [
        ("paired_agents", 4, "prd_ac"), ("paired_agents", 4, "prd_ac"),
        ("paired_agents", 4, "shared_ac"), ("paired_agents", 8, "prd_ac"),
    ]
    curves = aggregate_curves(runs)
    curve = curves["paired_agents", 4, "prd_ac"]
    assert curve.num_seeds == 2
    np.testing.assert_allclose(curve.mean, curve.episodes + 1.0)
    np.testing.assert_allclose(curve.std, 1.0)  # population std of {x, x + 2}

    # final value: per seed the mean of the steps > 90 (95 and 100), then across seeds
    rows = {(r["n_agents"], r["algorithm"]): r for r in final_summary(runs)}
    assert rows[4, "prd_ac"]["seeds"] == 2 and rows[4, "prd_ac"]["episodes"] == 100
    assert rows[4, "prd_ac"]["mean"] == pytest.approx((97.5 + 99.5) / 2)
    assert rows[4, "prd_ac"]["std"] == pytest.approx(1.0)
    assert rows[4, "shared_ac"]["mean"] == pytest.approx(-97.5)
    assert rows[4, "shared_ac"]["std"] == 0.0


def test_find_runs_names_a_path_without_runs(tmp_path):
    with pytest.raises(FileNotFoundError, match="no run below"):
        find_runs([tmp_path])


def test_cli_writes_png_and_summary_csv(tmp_path, capsys):
    steps = np.arange(5, 101, 5)
    for seed, values in ((0, np.full(20, 1.0)), (1, np.full(20, 3.0))):
        values[-2:] = [10.0 + seed * 4, 12.0 + seed * 4]  # finals 11 and 15
        fake_run(tmp_path / "runs", seed=seed, steps=steps, values=values)
    fake_run(tmp_path / "runs", task="collision_v1", n_agents=8, steps=steps, values=steps)
    out, summary = tmp_path / "fig.png", tmp_path / "summary.csv"
    plot.main([str(tmp_path / "runs"), "--out", str(out), "--csv", str(summary),
               "--smooth", "3", "--title", "test"])
    assert_png(out)
    with open(summary) as f:
        rows = {row["task"]: row for row in csv.DictReader(f)}
    assert float(rows["paired_agents"]["mean"]) == pytest.approx(13.0)
    assert float(rows["paired_agents"]["std"]) == pytest.approx(2.0)
    assert rows["paired_agents"]["seeds"] == "2"
    assert float(rows["collision_v1"]["mean"]) == pytest.approx(97.5)
    assert "2 (task, M, algorithm) group(s)" in capsys.readouterr().out


def test_cli_attention_refuses_coma_runs(tmp_path):
    run = fake_run(tmp_path, algorithm="coma", loss="coma")
    with pytest.raises(NoAttentionError, match="coma.*no attention critic"):
        attention_weights(run)
    with pytest.raises(SystemExit, match="only for PRD losses"):
        plot.main(["attention", str(run), "--out", str(tmp_path / "heat.png")])


# --- end to end on real tiny runs ---------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> Path:
    """Two seeds of a tiny PRD-AC run of the training script (a Hydra multirun)."""
    root = tmp_path_factory.mktemp("tiny")
    subprocess.run(
        [sys.executable, str(ROOT / "examples" / "prd_ac.py"), "-m", "seed=0,1", *TINY,
         f"hydra.sweep.dir={root / 'multirun'}"],
        cwd=root, check=True, capture_output=True, timeout=300,
    )
    return root / "multirun"


def test_cli_plots_two_tiny_runs(tiny_runs, tmp_path):
    out, summary = tmp_path / "fig.png", tmp_path / "summary.csv"
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "plot.py"), str(tiny_runs), "--out", str(out),
         "--csv", str(summary)],
        check=True, capture_output=True, text=True, timeout=120,
    )
    assert "2 run(s) in 1 (task, M, algorithm) group(s)" in result.stdout
    assert_png(out)
    with open(summary) as f:
        (row,) = list(csv.DictReader(f))
    assert (row["task"], row["n_agents"], row["algorithm"], row["seeds"]) == (
        "paired_agents", "4", "prd_ac", "2"
    )
    finals = [read_scalar(run, "train/episode_reward")[1][-1] for run in find_runs([tiny_runs])]
    assert float(row["mean"]) == pytest.approx(np.mean(finals), rel=1e-6)
    assert float(row["std"]) == pytest.approx(np.std(finals), rel=1e-6, abs=1e-9)


def test_attention_of_a_tiny_run(tiny_runs, tmp_path):
    run = find_runs([tiny_runs])[0]
    weights, influence, threshold = attention_weights(run, num_envs=2)
    assert weights.shape == influence.shape == (4, 4)
    column_mass = weights.sum(0).numpy()  # 1 - w_0j: the default critic's null slot takes the rest
    assert ((column_mass > 0) & (column_mass <= 1 + 1e-5)).all()
    assert influence.sum() == 4 and 0.0 <= threshold <= 0.01  # paired: one partner each
    out = tmp_path / "heat.png"
    plot.main(["attention", str(run.path), "--out", str(out), "--num-envs", "2"])
    assert_png(out)


def test_runs_at_the_scenarios_default_size_load_and_group(tmp_path):
    """External tasks may leave task.n_agents null (the scenario's own size)."""
    from torchrl_prd.analysis.runs import find_runs, group_runs

    fake_run(tmp_path, task="vmas/navigation", n_agents=None, steps=[1], values=[0.5])
    fake_run(tmp_path, task="vmas/navigation", n_agents=None, seed=1, steps=[1], values=[0.7])
    fake_run(tmp_path, task="paired_agents", n_agents=4, steps=[1], values=[1.0])
    runs = find_runs([tmp_path])
    assert [r.n_agents for r in runs] == [4, None, None]
    assert list(group_runs(runs)) == [("paired_agents", 4, "prd_ac"),
                                      ("vmas/navigation", None, "prd_ac")]
