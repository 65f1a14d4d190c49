r"""Exact sparse normalisers without sorting: 1.5-entmax and sparsemax by support iteration.

Both map scores ``z`` along ``dim`` to a distribution with exact zeros (Peters et al. 2019;
Martins & Astudillo 2016), through a threshold :math:`\tau` shared by the whole slice:

.. math::

    \text{1.5-entmax:}\ p_i = [x_i - \tau]_+^2,\ x = z/2,\ \textstyle\sum_i [x_i - \tau]_+^2 = 1
    \qquad
    \text{sparsemax:}\ p_i = [z_i - \tau]_+,\ \textstyle\sum_i [z_i - \tau]_+ = 1

The ``entmax`` package finds :math:`\tau` by sorting each slice and testing every prefix as the
support. Given a candidate support :math:`S` the threshold has a closed form,

.. math::

    \tau_{1.5}(S) = \bar x_S - \sqrt{1/|S| - \operatorname{var}_S(x)}
    \qquad
    \tau_{\text{sp}}(S) = \Big(\textstyle\sum_{i \in S} z_i - 1\Big) / |S|,

so here the support is iterated instead, :math:`S_{t+1} = \{i : x_i > \tau(S_t)\}`, from the
superset :math:`S_0 = \{x_i > \max x - 1\}` (every element of the support lies within 1 of the
maximum). The sets :math:`\{x > t\}` are nested, so :math:`|S_{t+1}| = |S_t|` means
:math:`S_{t+1} = S_t`: a fixed point, at which :math:`\tau(S_t)` solves the threshold equation
exactly (it is its unique root). That is the stopping test, per slice; the step that finds
the support settled also recomputes :math:`\tau(S)` from values shifted by the latest
threshold, which keeps float32 sums of nearly equal values accurate. For sparsemax the
iteration is Michelot's: :math:`\tau_t` increases monotonically and stops after at most
:math:`|S_0|` steps. Measured on Gaussian scores of std 0.01 to 100 and 5 to 257 entries,
1.5-entmax settles in 2-6 steps and sparsemax in 2-8 (the larger counts for the larger
slices); any slice not settled after ``max_iter`` steps (e.g. rounding that flips a tie sitting
exactly at the threshold) is solved by the sorted algorithm, so the result is always exact.

Every step is a few elementwise passes and reductions along ``dim``, which is much cheaper than
a sort on CPU. The computation runs in at least float32 (``bfloat16``/``float16`` scores, as
under autocast, are upcast and the result is float32).

Gradients are closed-form (:class:`Entmax15Function`, :class:`SparsemaxFunction`): with
:math:`s = \sqrt{p}` for 1.5-entmax and the support indicator for sparsemax,

.. math::

    \frac{\partial L}{\partial z} = s \odot g - s \, \frac{\sum_i s_i g_i}{\sum_i s_i},

which for 1.5-entmax follows from :math:`\partial p_i / \partial z_k = s_i \delta_{ik} -
2 s_i \partial\tau/\partial z_k` and :math:`\sum_i p_i = 1`, giving :math:`2\partial\tau /
\partial z_k = s_k / \sum_i s_i`.
"""
from __future__ import annotations

import torch

__all__ = ["entmax15", "sparsemax", "Entmax15Function", "SparsemaxFunction"]

#: steps of the support iteration before unsettled slices fall back to sorting
MAX_ITER = 12


def entmax15(scores: torch.Tensor, dim: int = -1, *, max_iter: int = MAX_ITER) -> torch.Tensor:
    """1.5-entmax of ``scores`` along ``dim`` (module docstring): a distribution with exact zeros.

    Equal to ``entmax.entmax15(scores, dim)`` up to float rounding; float32 for half-precision
    ``scores``, else their dtype.
    """
    return Entmax15Function.apply(_at_least_float32(scores), dim, max_iter)


def sparsemax(scores: torch.Tensor, dim: int = -1, *, max_iter: int = MAX_ITER) -> torch.Tensor:
    """Sparsemax of ``scores`` along ``dim``: the Euclidean projection onto the simplex.

    Equal to ``entmax.sparsemax(scores, dim)`` up to float rounding; float32 for half-precision
    ``scores``, else their dtype.
    """
    return SparsemaxFunction.apply(_at_least_float32(scores), dim, max_iter)


def _at_least_float32(scores: torch.Tensor) -> torch.Tensor:
    if scores.dtype in (torch.float16, torch.bfloat16):
        return scores.float()
    return scores


class Entmax15Function(torch.autograd.Function):
    """``p = [z/2 − τ]_+²`` with τ from :func:`entmax15_threshold`; closed-form backward."""

    @staticmethod
    def forward(ctx, scores, dim, max_iter):
        # x = (z − max z) / 2 in one pass: max x = 0, so -1 <= τ < 0
        x = torch.add(scores.amax(dim, keepdim=True).mul_(-0.5), scores, alpha=0.5)
        _, sqrt_p = entmax15_threshold(x, dim, max_iter)  # s = sqrt(p) = 1 / g''(p)
        ctx.dim = dim
        ctx.save_for_backward(sqrt_p)
        return sqrt_p.square()

    @staticmethod
    def backward(ctx, grad_output):
        (sqrt_p,) = ctx.saved_tensors
        dim = ctx.dim
        grad = grad_output * sqrt_p  # s ⊙ g
        shared = grad.sum(dim, keepdim=True) / sqrt_p.sum(dim, keepdim=True)
        return grad.addcmul_(sqrt_p, shared, value=-1.0), None, None  # s⊙g − s Σsg/Σs


class SparsemaxFunction(torch.autograd.Function):
    """``p = [z − τ]_+`` with τ from :func:`sparsemax_threshold`; closed-form backward."""

    @staticmethod
    def forward(ctx, scores, dim, max_iter):
        z = scores - scores.amax(dim, keepdim=True)  # max z = 0, so -1 <= τ < 0
        _, p = sparsemax_threshold(z, dim, max_iter)
        ctx.dim = dim
        ctx.save_for_backward(p)
        return p

    @staticmethod
    def backward(ctx, grad_output):
        (p,) = ctx.saved_tensors
        dim = ctx.dim
        support = p.sign()  # 1 on S, 0 elsewhere
        grad = grad_output * support
        shared = grad.sum(dim, keepdim=True) / support.sum(dim, keepdim=True)
        return grad.addcmul_(support, shared, value=-1.0), None, None  # on S: g − mean_S g


def entmax15_threshold(
    x: torch.Tensor, dim: int, max_iter: int = MAX_ITER
) -> tuple[torch.Tensor, torch.Tensor]:
    """τ with ``Σ [x − τ]_+² = 1`` along ``dim`` (keepdim) for ``x`` whose maximum is 0, and
    ``[x − τ]_+``.

    Iterates ``S ← {x > τ(S)}`` with ``τ(S) = mean_S − sqrt(1/|S| − var_S)``, the moments taken
    of ``r = [x − τ_prev]_+`` (shifted sums are better conditioned than raw ones). Slices whose
    support has not settled after ``max_iter`` steps are solved by sorting.
    """
    return _support_iteration(x, dim, max_iter, _entmax15_step, _sorted_entmax15_threshold)


def sparsemax_threshold(
    z: torch.Tensor, dim: int, max_iter: int = MAX_ITER
) -> tuple[torch.Tensor, torch.Tensor]:
    """τ with ``Σ [z − τ]_+ = 1`` along ``dim`` (keepdim) for ``z`` whose maximum is 0, and
    ``[z − τ]_+``.

    Michelot's iteration ``τ ← τ + (Σ [z − τ]_+ − 1) / |{z > τ}|``, i.e.
    ``τ(S) = (Σ_S z − 1) / |S|``, from the superset ``{z > -1}``: τ increases monotonically to
    the exact threshold. Slices not settled after ``max_iter`` steps are solved by sorting.
    """
    return _support_iteration(z, dim, max_iter, _sparsemax_step, _sorted_sparsemax_threshold)


def _entmax15_step(tau, r, count, dim):
    """τ(S) from ``τ_prev``, ``r = [x − τ_prev]_+`` and ``|S|``."""
    mean = r.sum(dim, keepdim=True) / count  # mean_S (x − τ_prev)
    var = r.square().sum(dim, keepdim=True) / count - mean.square()
    return tau + mean - (1.0 / count - var).clamp_min(0).sqrt()


def _sparsemax_step(tau, r, count, dim):
    """τ(S) from ``τ_prev``, ``r = [z − τ_prev]_+`` and ``|S|``."""
    return tau + (r.sum(dim, keepdim=True) - 1.0) / count


def _support_iteration(x, dim, max_iter, step, sorted_threshold):
    """``S ← {x > τ(S)}`` from the superset ``{x > -1}`` until ``|S|`` stops changing in every
    slice, then ``(τ, [x − τ]_+)``; unsettled slices fall back to ``sorted_threshold``."""
    tau = torch.full_like(x.narrow(dim, 0, 1), -1.0)  # S_0 = {x > -1} holds the support
    count = None
    for _ in range(max_iter):
        r = (x - tau).clamp_min_(0)
        new_count = r.sign().sum(dim, keepdim=True)  # |S|
        settled = count is not None and torch.equal(new_count, count)
        count = new_count
        tau = step(tau, r, count, dim)
        if settled:
            # every slice at a fixed point S = {x > τ(S)}; τ(S) recomputed from this step's
            # r, the closest to [x − τ]_+ (sums of values near 1 would lose digits)
            return tau, (x - tau).clamp_min_(0)
    tau = _solve_unsettled(x, tau, count, dim, sorted_threshold)
    return tau, (x - tau).clamp_min_(0)


def _solve_unsettled(x, tau, count, dim, sorted_threshold):
    """``tau`` with the slices whose support ``{x > τ}`` is not the ``count`` elements τ was
    computed from replaced by the sorted algorithm's threshold."""
    settled = (x > tau).sum(dim, keepdim=True) == count
    if bool(settled.all()):
        return tau
    unsettled = ~settled.movedim(dim, -1).squeeze(-1)
    tau = tau.movedim(dim, -1).clone()  # [..., 1]
    tau[unsettled] = sorted_threshold(x.movedim(dim, -1)[unsettled])
    return tau.movedim(-1, dim)


def _sorted_entmax15_threshold(x: torch.Tensor) -> torch.Tensor:
    """The sorted algorithm (Peters et al. 2019, Alg. 2) along the last dim: ``[U, n] -> [U, 1]``.
    """
    x_sorted = x.sort(-1, descending=True).values
    rho = torch.arange(1, x.shape[-1] + 1, dtype=x.dtype, device=x.device)
    mean = x_sorted.cumsum(-1) / rho
    var = x_sorted.square().cumsum(-1) / rho - mean.square()
    tau = mean - (1.0 / rho - var).clamp_min(0).sqrt()  # τ of each top-ρ prefix
    support = (tau <= x_sorted).sum(-1, keepdim=True)  # the prefixes consistent with their τ
    return tau.gather(-1, support - 1)


def _sorted_sparsemax_threshold(z: torch.Tensor) -> torch.Tensor:
    """Sparsemax's sorted algorithm along the last dim, ``[U, n] -> [U, 1]``."""
    z_sorted = z.sort(-1, descending=True).values
    rho = torch.arange(1, z.shape[-1] + 1, dtype=z.dtype, device=z.device)
    cumsum = z_sorted.cumsum(-1) - 1
    support = (rho * z_sorted > cumsum).sum(-1, keepdim=True)
    return cumsum.gather(-1, support - 1) / support.to(z.dtype)
