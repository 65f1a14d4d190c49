"""The sort-free 1.5-entmax and sparsemax: the package's values and gradients, exactly."""
from __future__ import annotations

import entmax
import pytest
import torch

from torchrl_prd.modules import entmax as fast

NAMES = ("entmax15", "sparsemax")


def scores(kind, shape=(40, 31, 30), dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(shape, generator=g, dtype=torch.float64)
    if kind == "ties":  # few distinct values: many equal scores in every slice
        z = (z * 2).round()
    elif kind == "peaked":  # one score far above the rest: support of one
        z = z + 50.0 * (z == z.amax(-2, keepdim=True))
    elif kind == "flat":  # all scores within 1e-3: everything in the support
        z = 1e-3 * z
    elif kind == "large":  # large finite magnitudes (the max is subtracted first)
        z = 1e4 + 30.0 * z
    elif kind == "wide":
        z = 1e3 * z
    return z.to(dtype)


KINDS = ("normal", "ties", "peaked", "flat", "large", "wide")


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_values_match_the_entmax_package(name, kind, dtype):
    """The null-slot layout of the critic: [*B, M + 1, M] normalised along dim -2."""
    z = scores(kind, dtype=dtype)
    ours = getattr(fast, name)(z, dim=-2)
    reference = getattr(entmax, name)(z, dim=-2)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(ours, reference, atol=tol, rtol=0)
    # the same exact zeros, and columns that sum to 1
    if kind != "ties":  # (a tie at the threshold may round to 0 or to 1e-16)
        assert torch.equal(ours == 0, reference == 0)
    if kind != "flat":
        assert (ours == 0).float().mean() > 0.3
    torch.testing.assert_close(ours.sum(-2), torch.ones_like(ours.sum(-2)), atol=tol, rtol=0)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("dim", [0, 1, -1])
def test_any_dim(name, dim):
    z = scores("normal", shape=(7, 9, 11), dtype=torch.float64)
    torch.testing.assert_close(
        getattr(fast, name)(z, dim=dim), getattr(entmax, name)(z, dim=dim), atol=1e-12, rtol=0
    )


@pytest.mark.parametrize("name", NAMES)
def test_gradcheck(name):
    # scales from flat (full support) to sharp (support of one or two)
    for scale in (0.1, 1.0, 5.0):
        z = (scale * scores("normal", shape=(3, 6, 4), dtype=torch.float64)).requires_grad_()
        assert torch.autograd.gradcheck(lambda x: getattr(fast, name)(x, dim=-2), (z,))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("kind", ["normal", "ties", "flat", "wide"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_match_the_entmax_package(name, kind, dtype):
    z = scores(kind, shape=(20, 31, 30), dtype=dtype)
    upstream = torch.randn(z.shape, generator=torch.Generator().manual_seed(1), dtype=dtype)
    grads = []
    for fn in (getattr(fast, name), getattr(entmax, name)):
        x = z.clone().requires_grad_()
        (fn(x, dim=-2) * upstream).sum().backward()
        grads.append(x.grad)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(grads[0], grads[1], atol=tol, rtol=tol)


@pytest.mark.parametrize("name", NAMES)
def test_unsettled_slices_fall_back_to_sorting_and_stay_exact(name):
    z = scores("normal", dtype=torch.float64)
    reference = getattr(entmax, name)(z, dim=-2)
    for max_iter in (1, 2):  # too few steps for most slices to settle
        torch.testing.assert_close(
            getattr(fast, name)(z, dim=-2, max_iter=max_iter), reference, atol=1e-12, rtol=0
        )


@pytest.mark.parametrize("name", NAMES)
def test_the_iteration_settles_without_sorting(name, monkeypatch):
    """On the critic's layout and the score scales attention produces, no slice needs the sort."""

    def no_sort(x):
        raise AssertionError("a slice fell back to sorting")

    monkeypatch.setattr(fast, "_sorted_entmax15_threshold", no_sort)
    monkeypatch.setattr(fast, "_sorted_sparsemax_threshold", no_sort)
    for scale in (0.01, 0.3, 1.0, 3.0, 10.0, 100.0):
        z = scale * scores("normal", shape=(200, 31, 30))
        torch.testing.assert_close(
            getattr(fast, name)(z, dim=-2), getattr(entmax, name)(z, dim=-2), atol=1e-6, rtol=0
        )


@pytest.mark.parametrize("name", NAMES)
def test_half_precision_scores_are_normalised_in_float32(name):
    z = scores("normal").to(torch.bfloat16)
    out = getattr(fast, name)(z.requires_grad_(), dim=-2)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, getattr(entmax, name)(z.float(), dim=-2), atol=1e-6, rtol=0)
    out.square().sum().backward()
    assert z.grad.dtype == torch.bfloat16
