"""Small checks and diagnostics shared by the losses, their estimators and critics."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key

__all__ = [
    "MissingKeyError",
    "action_indices",
    "check_finite",
    "explained_variance",
    "get_checked",
    "group_keys",
    "onehot_actions",
]


def group_keys(default_keys, group: str) -> dict[str, tuple]:
    """The ``set_keys`` renames that move a loss's default ``("agents", ...)`` keys to ``group``."""
    return {
        name: (group, *key[1:])
        for name, key in vars(default_keys()).items()
        if isinstance(key, tuple) and key[0] == "agents"
    }


class MissingKeyError(KeyError):
    """A ``KeyError`` whose message prints as written (``KeyError`` would quote it)."""

    def __str__(self) -> str:
        return str(self.args[0])


def get_checked(tensordict: TensorDictBase, key: NestedKey, *, what: str) -> torch.Tensor:
    """``tensordict.get(key)`` with an error naming the missing key and what it should hold."""
    key = unravel_key(key)
    value = tensordict.get(key, None)
    if value is None:
        raise MissingKeyError(
            f"missing key {key!r} ({what}); the tensordict has keys "
            f"{sorted(map(str, tensordict.keys(True, True)))}. Rename with loss.set_keys(...)."
        )
    return value


def check_finite(tensors: dict[NestedKey, torch.Tensor]) -> None:
    """Raise a ``ValueError`` naming the key and first index of any NaN or infinity.

    One ``isfinite().all()`` per tensor, read back once for all of them; the bad index is only
    searched for when that check fails.
    """
    floats = {key: t for key, t in tensors.items() if t.is_floating_point()}
    if not floats:
        return
    finite = torch.stack([torch.isfinite(t).all() for t in floats.values()])
    if finite.all():
        return
    key, tensor = next((k, t) for (k, t), ok in zip(floats.items(), finite.tolist()) if not ok)
    index = tuple(torch.nonzero(~torch.isfinite(tensor))[0].tolist())
    raise ValueError(
        f"{unravel_key(key)!r} has a non-finite value ({tensor[index].item()}) at index {index}"
    )


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - Var[target - prediction] / Var[target]`` over all elements, as a scalar."""
    prediction, target = prediction.detach().flatten(), target.detach().flatten()
    var_target = target.var(unbiased=False)
    return 1 - (target - prediction).var(unbiased=False) / var_target.clamp_min(1e-8)


def _float_action_hint(action: torch.Tensor, n_actions: int, batch_shape: torch.Size) -> str:
    """Why a float tensor is not a discrete action, for the error message."""
    if action.shape in (batch_shape, batch_shape + (1,)):
        return "; they look like action indices: cast them with .long()"
    return (
        f"; continuous actions are not supported here (categorical over {n_actions} actions): "
        "PRDLoss with a continuous actor (e.g. TanhNormal) and "
        "PRDCritic(..., continuous_actions=True) take them"
    )


def onehot_actions(
    action: torch.Tensor, n_actions: int, *, batch_shape: torch.Size, key: NestedKey
) -> torch.Tensor:
    """Actions as float ``[*B, M, A]``: categorical ``[*B, M]`` ints, int/bool one-hot, or floats.

    Float inputs of shape ``[*B, M, A]`` pass through unchanged, so a policy's probabilities can
    stand in for an action not taken (the TD bootstrap at truncations does this), and so do
    continuous action vectors against their expected actions (``A`` is then their dimension).
    ``batch_shape`` is ``[*B, M]``; anything else raises an error naming ``key``.
    """
    batch_shape = torch.Size(batch_shape)
    onehot_shape = batch_shape + (n_actions,)
    if action.shape == onehot_shape:
        return action if action.is_floating_point() else action.float()
    if action.is_floating_point():
        raise ValueError(
            f"{key!r}: float actions must be one-hot or policy probabilities of shape "
            f"{tuple(onehot_shape)}, got {tuple(action.shape)}"
            + _float_action_hint(action, n_actions, batch_shape)
        )
    return torch.nn.functional.one_hot(
        action_indices(action, n_actions, batch_shape=batch_shape, key=key), n_actions
    ).float()


def action_indices(
    action: torch.Tensor, n_actions: int, *, batch_shape: torch.Size, key: NestedKey
) -> torch.Tensor:
    """The actions taken as indices ``[*B, M]``: from categorical ints or a one-hot ``[*B, M, A]``.

    Integer ``[*B, M]`` (or ``[*B, M, 1]``) tensors are indices. A ``[*B, M, A]`` tensor of any
    dtype must be one-hot (one 1 per agent); soft or continuous actions raise an error naming
    ``key``, as does any other shape. ``batch_shape`` is ``[*B, M]``.
    """
    batch_shape = torch.Size(batch_shape)
    onehot_shape = batch_shape + (n_actions,)
    if action.shape == onehot_shape:
        if not ((action == 0) | (action == 1)).all() or not (action.sum(-1) == 1).all():
            raise ValueError(
                f"{key!r}: actions of shape {tuple(onehot_shape)} must be one-hot (a single 1 "
                "per agent), got other values; soft actions are not actions taken"
            )
        return action.long().argmax(-1)
    if action.is_floating_point():
        raise ValueError(
            f"{key!r}: got float actions of shape {tuple(action.shape)}; expected the discrete "
            f"actions taken, integer indices {tuple(batch_shape)} or a one-hot "
            f"{tuple(onehot_shape)}" + _float_action_hint(action, n_actions, batch_shape)
        )
    if action.shape == batch_shape + (1,):
        action = action.squeeze(-1)
    if action.shape != batch_shape:
        raise ValueError(
            f"{key!r}: categorical actions must have shape {tuple(batch_shape)} "
            f"(or one-hot {tuple(onehot_shape)}), got {tuple(action.shape)}"
        )
    return action.long()
