"""The README's pipeline snippet runs as printed and gets the example's PRD."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from torchrl_prd.analysis import relevant_set_precision_recall
from torchrl_prd.envs import influence_graph

README = Path(__file__).resolve().parents[1] / "README.md"
SECTION = "## PRD in your own TorchRL loop"


def readme_snippet() -> str:
    """The first python block after :data:`SECTION`."""
    text = README.read_text()
    start = text.index(SECTION)
    match = re.search(r"```python\n(.*?)```", text[start:], re.DOTALL)
    assert match, f"no python block under {SECTION!r}"
    return match.group(1)


def run_snippet(batches: int | None = None) -> dict:
    source = readme_snippet()
    if batches is not None:
        source, count = re.subn(r"^batches = \d+$", f"batches = {batches}", source, flags=re.M)
        assert count == 1, "the snippet must set its budget in one line, `batches = N`"
    namespace: dict = {}
    exec(compile(source, str(README), "exec"), namespace)
    return namespace


def test_the_snippet_runs_and_its_updater_trains_both_networks():
    ns = run_snippet(batches=2)
    loss, updater = ns["loss"], ns["updater"]
    assert set(ns["terms"].keys()) >= {"loss_objective", "loss_critic", "critic_loss_last"}
    # 2 batches of 32 episodes: one actor step each, the critic 1 + 4 per batch
    assert {int(s["step"]) for s in updater.actor_optim.state.values()} == {2}
    assert {int(s["step"]) for s in updater.critic_optim.state.values()} == {2 * 5}
    assert updater.schedules[0].step_count == 64  # ε follows the episodes
    assert loss.relative_threshold == 0.2  # the recipe, not the paper's rule


@pytest.mark.slow
def test_the_snippet_as_printed_reaches_the_examples_relevant_sets():
    """As printed: paired agents M = 8, 120 batches of 32 episodes (3 840).

    As printed, with the default ActionTestRelevance and 4 critic-only steps per batch, it
    ended at precision 1.00, recall 1.00 and team reward 7.44 on these four batches. The
    example at this budget (5 seeds, one thread, docs/results.md) ends at precision 1.00,
    1.00, 0.95, 1.00, 1.00, recall 1.00 and team reward 6.38 ± 0.08: the bars are the issue's
    precision 0.9, recall within 0.02 and the reward within one std of the example's.
    """
    ns = run_snippet()
    loss, env, actor, collector = ns["loss"], ns["env"], ns["actor"], ns["collector"]
    torch.manual_seed(1)
    with torch.no_grad():  # four more batches with the trained policy, sampled as in training
        batches = [env.rollout(50, actor, break_when_any_done=False) for _ in range(4)]
    collector.shutdown()
    relevant = torch.cat([loss.relevant_set(batch) for batch in batches])
    precision, recall = relevant_set_precision_recall(relevant, influence_graph(env))
    reward = torch.stack(
        [batch["next", "agents", "reward"].sum((-3, -2, -1)).mean() for batch in batches]
    ).mean().item()
    assert precision >= 0.9 and recall >= 0.98, (precision, recall)
    assert reward >= 6.38 - 0.08, reward
