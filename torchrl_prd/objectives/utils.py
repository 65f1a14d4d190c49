"""Small checks and diagnostics shared by the losses."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key

__all__ = [
    "MissingKeyError",
    "get_checked",
    "explained_variance",
    "onehot_actions",
    "group_keys",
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


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``1 - Var[target - prediction] / Var[target]`` over all elements, as a scalar."""
    prediction, target = prediction.detach().flatten(), target.detach().flatten()
    var_target = target.var(unbiased=False)
    return 1 - (target - prediction).var(unbiased=False) / var_target.clamp_min(1e-8)


def onehot_actions(
    action: torch.Tensor, n_actions: int, *, batch_shape: torch.Size, key: NestedKey
) -> torch.Tensor:
    """Actions as float ``[*B, M, A]``: categorical ``[*B, M]`` ints, int/bool one-hot, or floats.

    Float inputs pass through unchanged, so a policy's probabilities can stand in for an action
    not taken (the TD bootstrap at truncations does this). ``batch_shape`` is ``[*B, M]``;
    anything else raises an error naming ``key``.
    """
    if not action.is_floating_point() and action.shape == tuple(batch_shape) + (n_actions,):
        action = action.float()  # an integer / bool one-hot spec (TorchRL's OneHot)
    if not action.is_floating_point():
        if action.shape == batch_shape + (1,):
            action = action.squeeze(-1)
        if action.shape != batch_shape:
            raise ValueError(
                f"{key!r}: categorical actions must have shape {tuple(batch_shape)}, "
                f"got {tuple(action.shape)}"
            )
        return torch.nn.functional.one_hot(action, n_actions).float()
    if action.shape != batch_shape + (n_actions,):
        raise ValueError(
            f"{key!r}: one-hot actions must have shape {tuple(batch_shape) + (n_actions,)}, "
            f"got {tuple(action.shape)}"
        )
    return action
