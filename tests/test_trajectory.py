"""The time-axis helpers against TorchRL's own loops over time, which they replace on CPU."""
import pytest
import torch
from torchrl.objectives.value.functional import (
    generalized_advantage_estimate,
    td_lambda_return_estimate,
)

from torchrl_prd.objectives import trajectory
from torchrl_prd.objectives.trajectory import gae, td_lambda_return

# (value shape, time dim): PRD's pairwise [B, T, M, M, 1], a flat [T, 1], time in the middle
LAYOUTS = [((4, 20, 3, 3, 1), 1), ((25, 1), 0), ((3, 2, 17, 2), 2)]


def rollout(shape, time_dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    value, next_value, reward = (torch.randn(shape, generator=g) for _ in range(3))
    # done per (batch, time) as a collector writes it, expanded over the feature dims
    flags = shape[: time_dim + 1] + (1,) * (len(shape) - time_dim - 1)
    done = (torch.rand(flags, generator=g) < 0.2).expand(shape)
    terminated = done & (torch.rand(flags, generator=g) < 0.5).expand(shape)
    return value, next_value, reward, done, terminated


@pytest.mark.parametrize("shape,time_dim", LAYOUTS)
@pytest.mark.parametrize("lmbda", [0.0, 0.5, 0.95, 1.0])
def test_gae_matches_torchrl_loop(shape, time_dim, lmbda):
    value, next_value, reward, done, terminated = rollout(shape, time_dim)
    ours = gae(0.99, lmbda, value, next_value, reward, done, terminated, time_dim=time_dim)
    theirs, _ = generalized_advantage_estimate(
        0.99, lmbda, value, next_value, reward, done, terminated, time_dim=time_dim
    )
    assert ours.shape == theirs.shape and ours.is_contiguous()
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape,time_dim", LAYOUTS)
@pytest.mark.parametrize("lmbda", [0.0, 0.5, 0.95, 1.0])
def test_td_lambda_matches_torchrl_loop(shape, time_dim, lmbda):
    _, next_value, reward, done, terminated = rollout(shape, time_dim, seed=1)
    ours = td_lambda_return(0.99, lmbda, next_value, reward, done, terminated, time_dim=time_dim)
    theirs = td_lambda_return_estimate(
        0.99, lmbda, next_value, reward, done, terminated, time_dim=time_dim
    )
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)


def test_td_lambda_bootstraps_past_the_last_step():
    # one step, not done: G = r + γ V(s_1) whatever λ (no later return to mix in)
    next_value, reward = torch.tensor([[2.0]]), torch.tensor([[1.0]])
    flags = torch.zeros(1, 1, dtype=torch.bool)
    for lmbda in (0.0, 0.7, 1.0):
        g = td_lambda_return(0.5, lmbda, next_value, reward, flags, flags, time_dim=0)
        assert g.item() == pytest.approx(2.0)


def test_scan_ignores_values_past_a_termination():
    # V(s_{t+1}) after a termination is not used, even when it is not finite
    value, next_value, reward, _, _ = rollout((6, 1), 0, seed=2)
    done = torch.zeros(6, 1, dtype=torch.bool)
    done[2] = True
    terminated = done.clone()
    next_value[2] = float("inf")
    assert gae(0.9, 0.9, value, next_value, reward, done, terminated, time_dim=0).isfinite().all()
    g = td_lambda_return(0.9, 0.9, next_value, reward, done, terminated, time_dim=0)
    assert g.isfinite().all()


def test_vectorised_path_off_cpu(monkeypatch):
    # the branch a GPU takes: TorchRL's vectorised form, equal to the scan
    value, next_value, reward, done, terminated = rollout((2, 30, 2, 2, 1), 1)
    args = (0.99, 0.9, value, next_value, reward, done, terminated)
    scan = gae(*args, time_dim=1)
    monkeypatch.setattr(trajectory, "_vectorised", lambda *_: True)
    torch.testing.assert_close(gae(*args, time_dim=1), scan, rtol=1e-4, atol=1e-4)
