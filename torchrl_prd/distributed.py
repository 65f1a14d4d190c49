"""Data-parallel training on ``torch.distributed``, as in DD-PPO (Wijmans et al., ICLR 2020):
every process (rank) collects its own share of each batch and computes gradients on it, the
gradients are summed across ranks before every optimiser step, and every rank steps the same
optimiser on the same gradient, so the parameters stay identical with no parameter server.

:class:`DataParallel` is what :class:`~torchrl_prd.ActorCriticUpdater` needs for that. Each
optimiser step sees the gradient of the *global* minibatch, whatever the number of ranks:

- the random minibatches (of frames, or of whole trajectories for the critic's own steps) are
  drawn by rank 0 over the global batch and broadcast; rank r holds the global samples
  ``[r n, (r + 1) n)`` of a batch of ``n`` per rank, and takes its members of each minibatch;
- a rank weights its mean loss by its share of the minibatch's samples, so the summed
  gradients are the gradient of the global minibatch's mean loss (a rank with no member
  contributes zeros);
- statistics that a module folds in per batch (e.g. :class:`~torchrl_prd.ActionTestRelevance`'s
  running sums) are summed over ranks through its ``sum_over_ranks`` hook.

So one update on N ranks equals the update of one process on the ranks' batches concatenated,
up to the order of float sums, for losses that are plain means over their samples (TorchRL's
default ``reduction="mean"``, no mask keys, no advantage normalised over one rank's batch:
:class:`~torchrl_prd.PRDLoss` centres its advantages through ``sum_over_ranks``) and draw no
random numbers of their own (a continuous policy's sampled entropy draws from each rank's
stream). Adam turns a gradient that is pure float noise (one the maths makes zero, e.g. the
query LayerNorm's bias under centred queries) into full steps whose sign follows that noise,
so such parameters agree only to a learning rate. :class:`SingleProcess` is the same interface
for one process, and does
exactly what the updater did before data parallelism: no communication, no weights.
"""
from __future__ import annotations

import functools

import torch
import torch.distributed as dist
from torch import nn

__all__ = ["DataParallel", "SingleProcess", "sample_mean"]


def sample_mean(values: torch.Tensor, sum_over_ranks=None) -> torch.Tensor:
    """The mean over the samples ``values[N, ...]`` of every rank's batch: through
    ``sum_over_ranks`` (a module's hook, :meth:`DataParallel.sum`), or of this batch alone."""
    if sum_over_ranks is None:
        return values.mean(0)
    return sum_over_ranks(values.sum(0)) / sum_over_ranks(values.new_tensor(float(len(values))))


class SingleProcess:
    """One process holds the whole batch: minibatches from the global RNG, shares of 1."""

    rank = 0
    world_size = 1

    def attach(self, module: nn.Module) -> None:
        """Nothing to share."""

    def permutation(self, n_local: int, device: torch.device | str | None = None) -> torch.Tensor:
        """A random order of the batch's ``n_local`` samples."""
        return torch.randperm(n_local, device=device)

    def local_share(self, indices: torch.Tensor, n_local: int) -> tuple[torch.Tensor, float]:
        """The members of minibatch ``indices`` this process holds, and their share: all, 1."""
        return indices, 1.0

    def sum(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor

    def check_same_batch(self, data) -> None:
        """Nothing to compare."""

    def barrier(self) -> None:
        """Nobody to wait for."""

    def sum_gradients(self, parameters: list[torch.Tensor], finite: bool = True) -> bool:
        """Whether every process's loss was finite: here, ``finite``."""
        return finite


class DataParallel(SingleProcess):
    """The ranks of a ``torch.distributed`` process group, training one set of parameters.

    Call ``torch.distributed.init_process_group`` first (``torchrun`` sets the environment it
    reads; gloo on CPU, NCCL on GPU), then give this to the updater:
    ``ActorCriticUpdater(loss, ..., data_parallel=DataParallel())``. Every rank must collect
    batches of the same shape (``[trajectories, T]`` for the critic's own steps).

    Args:
        group (ProcessGroup, optional): the ranks; defaults to the default group.
    """

    def __init__(self, group: dist.ProcessGroup | None = None):
        if not (dist.is_available() and dist.is_initialized()):
            raise RuntimeError(
                "DataParallel needs torch.distributed.init_process_group() first "
                "(torchrun sets the environment it reads)"
            )
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)
        self._source = dist.get_global_rank(group, 0) if group is not None else 0
        # where this group's collectives run: NCCL's on this rank's GPU, gloo's anywhere
        nccl = dist.get_backend(group) == "nccl"
        self.device = torch.device("cuda", torch.cuda.current_device()) if nccl else None

    def attach(self, module: nn.Module) -> None:
        """Start every rank from rank 0's parameters and buffers (as DDP does), and hand this
        group's :meth:`sum` to every submodule with a ``sum_over_ranks`` hook."""
        for tensor in module.state_dict().values():
            if isinstance(tensor, torch.Tensor) and tensor.numel():
                shared = self._here(tensor)
                dist.broadcast(shared, self._source, group=self.group)
                tensor.copy_(shared)
        for submodule in module.modules():
            if hasattr(submodule, "sum_over_ranks"):
                submodule.sum_over_ranks = self.sum

    def permutation(self, n_local: int, device: torch.device | str | None = None) -> torch.Tensor:
        """A random order of the global batch's ``world_size × n_local`` samples, drawn by
        rank 0 (from its global RNG) and the same on every rank."""
        n_global = n_local * self.world_size
        if self.rank == 0:
            order = torch.randperm(n_global, device=device)
        else:
            order = torch.empty(n_global, dtype=torch.long, device=device)
        shared = self._here(order)
        dist.broadcast(shared, self._source, group=self.group)
        return shared.to(order.device)

    def local_share(self, indices: torch.Tensor, n_local: int) -> tuple[torch.Tensor, float]:
        """The members of the global minibatch ``indices`` that this rank holds (as indices
        into its own batch of ``n_local``), and their share of the minibatch."""
        start = self.rank * n_local
        mine = indices[(indices >= start) & (indices < start + n_local)] - start
        return mine, mine.numel() / max(indices.numel(), 1)

    def sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """``tensor`` summed over the ranks (a new tensor)."""
        total = self._here(tensor.detach()).clone()
        dist.all_reduce(total, group=self.group)
        return total.to(tensor.device)

    def _here(self, tensor: torch.Tensor) -> torch.Tensor:
        return tensor if self.device is None else tensor.to(self.device)

    def check_same_batch(self, data) -> None:
        """Raise on every rank unless every rank's ``data`` has the same batch size (the
        minibatches and shares assume it)."""
        size = torch.tensor([data.numel(), data.shape[0] if data.batch_dims else 1])
        extremes = self._here(torch.cat([size, -size]))  # the largest and the smallest
        dist.all_reduce(extremes, op=dist.ReduceOp.MAX, group=self.group)
        if not torch.equal(extremes[:2], -extremes[2:]):
            raise ValueError(
                f"every rank must update on a batch of the same size; rank {self.rank} has "
                f"{tuple(data.batch_size)}"
            )

    def barrier(self) -> None:
        """Wait until every rank is here."""
        dist.barrier(group=self.group)

    def sum_gradients(self, parameters: list[torch.Tensor], finite: bool = True) -> bool:
        """Sum ``parameters``' gradients over the ranks, in one all-reduce.

        A parameter no rank gave a gradient keeps ``None`` (the optimiser skips it, as in
        one process); one some ranks did gets the sum of theirs. Returns whether every rank's
        loss was ``finite``, so that all raise together instead of leaving the others waiting.
        """
        if not parameters:
            return self.sum(torch.tensor(float(not finite))).item() == 0
        dtype = functools.reduce(torch.promote_types, (p.dtype for p in parameters))
        pieces = [
            (p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).to(dtype)
            for p in parameters
        ]
        flags = torch.tensor(
            [float(p.grad is not None) for p in parameters] + [float(not finite)],
            dtype=dtype,
            device=parameters[0].device,
        )
        buffer = self._here(torch.cat(pieces + [flags]))
        dist.all_reduce(buffer, group=self.group)
        buffer = buffer.to(parameters[0].device)
        if buffer[-1].item() > 0:
            return False
        sizes = [p.numel() for p in parameters]
        gradients = buffer[: sum(sizes)].split(sizes)
        present = buffer[sum(sizes) : -1] > 0
        for parameter, gradient, has_gradient in zip(parameters, gradients, present.tolist()):
            parameter.grad = (
                gradient.view_as(parameter).to(parameter.dtype) if has_gradient else None
            )
        return True
