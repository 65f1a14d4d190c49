"""Data-parallel training on 2 loopback ranks (gloo): one update on 2 ranks × n/2 episodes is
the update of 1 process × n episodes, every rank collects on-policy, and a torchrun job trains,
logs and checkpoints once and resumes."""
from __future__ import annotations

import os
import subprocess
import sys
from datetime import timedelta

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from conftest import ROOT, TINY, tiny_config
from omegaconf import OmegaConf

from torchrl_prd.distributed import DataParallel, SingleProcess
from torchrl_prd.objectives import NonFiniteLossError
from torchrl_prd.training import build, start_batch
from torchrl_prd.training.collect import make_collector
from torchrl_prd.training.distributed import (
    join_ranks,
    local_num_envs,
    mean_over_ranks,
    rank_seed,
)

WORLD = 2
UPDATES = 2  # the second also reads the first's Adam moments and relevance evidence

# one case per update path: the critic's own steps (some minibatches on one rank only) with
# the running relevance statistics of the default action test, PPO minibatches of frames, the
# attention's relevance, epochs on fixed advantages, COMA's target critic
EPSILON = "algorithm.relevance_threshold.start=0.01"  # relevant sets from the first batch
CASES = {
    "prd_ac": ["algorithm=prd_ac", EPSILON, "algorithm.relevance_threshold.end=0.05",
               "algorithm.relevance_threshold.episodes=16"],  # ε moves with all episodes
    "prd_ac_minibatches": ["algorithm=prd_ac", EPSILON, "algorithm.minibatches=4",
                           "algorithm.clip_epsilon=0.2"],
    "prd_ac_attention": ["algorithm=prd_ac_attention"],
    "mappo": ["algorithm=mappo"],
    "coma": ["algorithm=coma"],
}
# centred queries cancel the query LayerNorm's bias: its gradient is float noise, which Adam
# turns into steps that differ with the order of the sums; without them every parameter counts
COMMON = ["collector.num_envs=8", "task.max_steps=6", "model.prd_critic.center_queries=false"]


def _flat(state: dict) -> torch.Tensor:
    return torch.cat([t.detach().flatten().double() for t in state.values()])


def _schedule_steps(run) -> list[int]:
    return [schedule.step_count for schedule in run.updater.schedules]


def _update_on_ranks(rank, init_file, cases, out):
    """A rank of the spawned group: updates on its half of each case's batch, then collects
    with the collector it collected with before the update."""
    os.environ.update(WORLD_SIZE=str(WORLD), RANK=str(rank))
    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"file://{init_file}", rank=rank, world_size=WORLD,
        timeout=timedelta(seconds=120),
    )
    results = {}
    for name, (cfg, data, seed) in cases.items():
        run = build(cfg)  # joins the initialised group
        start_batch(run.collector, cfg.seed, 0, rank)
        batches = iter(run.collector)
        before = next(batches)
        n = data.shape[0] // WORLD
        torch.manual_seed(seed)  # rank 0 draws the minibatches, as the one process did
        for _ in range(UPDATES):
            run.update(data[rank * n:(rank + 1) * n])
        flat = _flat(run.loss.state_dict())
        gathered = [torch.empty_like(flat) for _ in range(WORLD)]
        dist.all_gather(gathered, flat)

        # on-policy: the long-lived collector, synced, samples from the updated actor
        run.collector.update_policy_weights_()
        start_batch(run.collector, cfg.seed, 1, rank)
        after = next(batches)
        run.collector.shutdown()
        with torch.no_grad():
            log_prob = run.actor.get_dist(after).log_prob(after["agents", "action"])
            stale = run.actor.get_dist(before).log_prob(before["agents", "action"])
        observed = before["agents", "observation"].sum().reshape(1).double()
        seen = [torch.empty_like(observed) for _ in range(WORLD)]
        dist.all_gather(seen, observed)
        results[name] = {
            "state": run.loss.state_dict(),
            "schedule_steps": _schedule_steps(run),
            "same_on_every_rank": all(torch.equal(g, gathered[0]) for g in gathered),
            "episodes": run.episodes,
            "frames": run.frames,
            "on_policy": torch.allclose(log_prob, after["agents", "action_log_prob"], atol=1e-6),
            "stale_policy_differs": not torch.allclose(
                stale, before["agents", "action_log_prob"], atol=1e-6),
            "batch_shape": tuple(after.batch_size),
            "ranks_collect_apart": seen[0].item() != seen[1].item(),
        }

    # a loss that overflows on one rank's data, a batch of another size: every rank raises
    cfg, data, _ = cases["prd_ac"]
    run = build(cfg, collector=False)
    shard = data[rank * 4:(rank + 1) * 4].clone()
    if rank == 1:
        shard["next", "agents", "reward"] = torch.full_like(shard["next", "agents", "reward"],
                                                            3e38)
    errors = []
    for batch in (shard, data[: 4 + 2 * rank]):
        try:
            run.update(batch)
            errors.append(None)
        except (NonFiniteLossError, ValueError) as err:
            errors.append(f"{type(err).__name__}: {err}")
    results["errors"] = errors
    reported = {"a": float(rank), **({"b": 5.0} if rank else {})}  # b on rank 1 only
    results["means"] = mean_over_ranks(run.ranks, reported)
    torch.save(results, f"{out}.rank{rank}")
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def two_rank_results(tmp_path_factory):
    """Per case: the one-process reference after UPDATES updates on a batch, and both ranks'
    results on its halves."""
    tmp = tmp_path_factory.mktemp("ranks")
    cases, references = {}, {}
    for name, overrides in CASES.items():
        cfg = tiny_config(*COMMON, *overrides)
        run = build(cfg)
        start_batch(run.collector, cfg.seed, 0)
        data = next(iter(run.collector))
        run.collector.shutdown()
        cases[name] = (cfg, data.clone(), 1234)
        torch.manual_seed(1234)
        for _ in range(UPDATES):
            run.update(data)
        references[name] = (run.loss.state_dict(), run.episodes, run.frames,
                            _schedule_steps(run))
    mp.spawn(_update_on_ranks, args=(str(tmp / "init"), cases, str(tmp / "out")), nprocs=WORLD)
    ranks = [torch.load(f"{tmp / 'out'}.rank{r}", weights_only=False) for r in range(WORLD)]
    return references, ranks


@pytest.mark.parametrize("name", list(CASES))
def test_an_update_on_two_ranks_is_the_update_of_one_process_on_their_batches(
    name, two_rank_results
):
    references, ranks = two_rank_results
    state, episodes, frames, schedule_steps = references[name]
    result = ranks[0][name]
    assert result["same_on_every_rank"]
    assert (result["episodes"], result["frames"]) == (episodes, frames)  # counted globally
    assert result["schedule_steps"] == schedule_steps  # ε by every rank's episodes
    assert state.keys() == result["state"].keys()
    for key, expected in state.items():
        torch.testing.assert_close(result["state"][key], expected, atol=2e-5, rtol=1e-4,
                                   msg=lambda m: f"{name}: {key}: {m}")
    assert not torch.equal(_flat(state), _flat(build(tiny_config(*COMMON, *CASES[name]),
                                                     collector=False).loss.state_dict()))


@pytest.mark.parametrize("name", list(CASES))
def test_every_rank_collects_its_own_share_on_policy(name, two_rank_results):
    _, ranks = two_rank_results
    for result in (ranks[0][name], ranks[1][name]):
        assert result["on_policy"] and result["stale_policy_differs"]
        assert result["batch_shape"] == (4, 6)  # num_envs=8 over 2 ranks
        assert result["ranks_collect_apart"]  # seed streams of their own


def test_a_failure_on_one_rank_raises_on_every_rank(two_rank_results):
    _, ranks = two_rank_results
    for rank, result in enumerate(ranks):
        non_finite, other_size = result["errors"]
        assert non_finite.startswith("NonFiniteLossError")
        expected = "loss_objective is " if rank == 1 else "not finite on another rank"
        assert expected in non_finite
        assert other_size.startswith("ValueError") and "the same size" in other_size


def test_a_metric_is_averaged_over_the_ranks_that_report_it(two_rank_results):
    _, ranks = two_rank_results
    assert ranks[0]["means"] == ranks[1]["means"] == {"a": 0.5, "b": 5.0}


def test_under_torchrun_each_rank_takes_its_own_gpu(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match=r"device=cuda:0: under torchrun each rank"):
        join_ranks(OmegaConf.merge(tiny_config("collector.num_envs=4"), {"device": "cuda:0"}))


def test_one_process_is_a_group_of_one():
    ranks = SingleProcess()
    order = ranks.permutation(5)
    assert sorted(order.tolist()) == list(range(5))
    assert ranks.local_share(order, 5) == (order, 1.0)
    assert mean_over_ranks(ranks, {"a": 1.0}) == {"a": 1.0}
    with pytest.raises(RuntimeError, match="init_process_group"):
        DataParallel()


def test_a_rank_seeds_a_stream_of_its_own_and_rank_0_the_one_process_stream():
    assert rank_seed(3, 0, 7) == 3 * 1_000_003 + 7
    seeds = {rank_seed(seed, rank, it) for seed in range(3) for rank in range(1, 4)
             for it in range(3)}
    assert len(seeds) == 27 and all(0 <= s < 2**32 for s in seeds)


def test_num_envs_is_the_batch_of_all_ranks():
    cfg = tiny_config("collector.num_envs=6")
    assert local_num_envs(cfg, 3) == 2
    with pytest.raises(ValueError, match=r"collector.num_envs=6 must be a multiple of the 4"):
        local_num_envs(cfg, 4)


def torchrun(*overrides: str, cwd, nproc: int = WORLD, timeout: int = 300, **popen):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone",
               f"--nproc-per-node={nproc}", str(ROOT / "examples" / "prd_ac.py"), *overrides]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if popen:
        return subprocess.Popen(command, cwd=cwd, env=env, **popen)
    return subprocess.run(command, cwd=cwd, env=env, timeout=timeout, capture_output=True,
                          text=True)


def test_a_torchrun_job_logs_and_checkpoints_once_and_resumes(tmp_path):
    run_dir = tmp_path / "run"
    options = [*TINY, "collector.num_envs=4", "eval.interval=2", "checkpoint.interval=2",
               f"hydra.run.dir={run_dir}"]
    first = torchrun(*options, cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.count("finished prd_ac") == 1  # rank 0 reports
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # rank 1 writes nothing
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == [
        "iteration2.pt", "last.pt"]
    scalars = run_dir / "logs" / "paired_agents_prd_ac_seed0" / "scalars"
    rows = (scalars / "train" / "episodes.csv").read_text().split()
    assert [float(row.split(",")[-1]) for row in rows] == [4.0, 8.0]  # all ranks' episodes

    resumed = torchrun(*options, "collector.iterations=3", f"resume={run_dir}", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
    assert state["iteration"] == 3 and state["episodes"] == 12
    assert OmegaConf.create(state["config"]).collector.num_envs == 4

    # at another number of ranks: one process collects the same global batch
    alone = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "prd_ac.py"), *options,
         "collector.iterations=4", f"resume={run_dir}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert alone.returncode == 0, alone.stderr[-3000:]
    state = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
    assert state["iteration"] == 4 and state["episodes"] == 16


@pytest.mark.slow
def test_a_torchrun_job_resumed_at_the_same_ranks_ends_as_an_uninterrupted_one(tmp_path):
    options = [*TINY, "collector.num_envs=4", "eval.interval=0", "checkpoint.interval=2"]
    whole, split = tmp_path / "whole", tmp_path / "split"
    done = torchrun(*options, "collector.iterations=4", f"hydra.run.dir={whole}", cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    first = torchrun(*options, f"hydra.run.dir={split}", cwd=tmp_path)
    assert first.returncode == 0, first.stderr[-3000:]
    second = torchrun(*options, "collector.iterations=4", f"resume={split}", cwd=tmp_path)
    assert second.returncode == 0, second.stderr[-3000:]
    expected, resumed = (torch.load(run / "checkpoints" / "last.pt", weights_only=False)
                         for run in (whole, split))
    assert resumed["iteration"] == expected["iteration"] == 4
    for key, value in expected["loss"].items():
        torch.testing.assert_close(resumed["loss"][key], value, msg=lambda m: f"{key}: {m}")


def _rank_pid(launcher_pid: int, rank: int) -> int | None:
    """The pid of the worker of torchrun ``launcher_pid`` that runs ``rank``."""
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                parent = int(stat.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/environ", "rb") as environ:
                variables = environ.read().split(b"\0")
        except OSError:
            continue
        if parent == launcher_pid and f"RANK={rank}".encode() in variables:
            return int(entry)
    return None


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="finds the rank's process in /proc")
def test_a_rank_that_dies_ends_the_job_with_an_error_and_leaves_its_checkpoints(tmp_path):
    import signal
    import time

    run_dir = tmp_path / "run"
    job = torchrun(*TINY, "collector.num_envs=4", "collector.iterations=100000",
                   "eval.interval=0", "checkpoint.interval=2", "distributed.timeout_s=30",
                   f"hydra.run.dir={run_dir}", cwd=tmp_path,
                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (run_dir / "checkpoints" / "iteration2.pt").exists():
            assert job.poll() is None and time.monotonic() < deadline, "the job did not start"
            time.sleep(0.5)
        pid = _rank_pid(job.pid, rank=1)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _, stderr = job.communicate(timeout=120)  # never a hang
    finally:
        if job.poll() is None:
            job.kill()
    assert job.returncode != 0
    assert "FAILED" in stderr or "failed" in stderr
    checkpoint = torch.load(run_dir / "checkpoints" / "iteration2.pt", weights_only=False)
    assert checkpoint["iteration"] == 2
