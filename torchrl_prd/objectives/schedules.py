"""Schedules for a loss's schedulable buffers (PRD's relevance threshold ε, coefficients)."""
from __future__ import annotations

from typing import Any

from torchrl.objectives.common import LossModule

__all__ = ["LinearSchedule"]


class LinearSchedule:
    """Move ``loss.<buffer>`` linearly from ``start`` to ``end`` over ``num_steps`` calls of :meth:`step`.

    The paper raises PRD's relevance threshold ε from 0 to 0.01 over the first 15k episodes,
    letting the critic learn its attention before any stream is dropped: call :meth:`step`
    once per episode (or pass ``steps=`` the number of episodes just collected).

    Args:
        loss (LossModule): the loss owning the buffer.
        buffer (str): a schedulable buffer of ``loss``. Defaults to ``"relevance_threshold"``.
        start (float): value at step 0. Defaults to 0.0.
        end (float): value from ``num_steps`` on. Defaults to 0.01.
        num_steps (int): steps to go from ``start`` to ``end``. Defaults to 15000.

    Examples:
        >>> schedule = LinearSchedule(loss, start=0.0, end=0.01, num_steps=15_000)
        >>> schedule.step(steps=64)  # 64 episodes collected
    """

    def __init__(
        self,
        loss: LossModule,
        buffer: str = "relevance_threshold",
        *,
        start: float = 0.0,
        end: float = 0.01,
        num_steps: int = 15_000,
    ):
        if buffer not in type(loss)._all_schedulable_buffers:
            raise ValueError(
                f"{type(loss).__name__} has no schedulable buffer {buffer!r}; "
                f"schedulable: {sorted(type(loss)._all_schedulable_buffers)}"
            )
        if num_steps < 0:
            raise ValueError(f"num_steps must be >= 0, got {num_steps}")
        if buffer == "relevance_threshold" and min(start, end) < 0:
            raise ValueError(f"relevance_threshold must stay >= 0, got start={start}, end={end}")
        self.loss = loss
        self.buffer = buffer
        self.start = float(start)
        self.end = float(end)
        self.num_steps = int(num_steps)
        self.step_count = 0
        self._apply()

    @property
    def value(self) -> float:
        if self.num_steps == 0 or self.step_count >= self.num_steps:
            return self.end
        return self.start + (self.end - self.start) * self.step_count / self.num_steps

    def _apply(self) -> None:
        setattr(self.loss, self.buffer, self.value)

    def step(self, steps: int = 1) -> float:
        """Advance by ``steps`` and write the new value into the loss; returns it."""
        self.step_count += int(steps)
        self._apply()
        return self.value

    def state_dict(self) -> dict[str, Any]:
        return {
            "buffer": self.buffer,
            "start": self.start,
            "end": self.end,
            "num_steps": self.num_steps,
            "step_count": self.step_count,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        for name in ("buffer", "start", "end", "num_steps"):
            if state_dict[name] != getattr(self, name):
                raise ValueError(
                    f"schedule state has {name}={state_dict[name]!r}, this schedule has "
                    f"{getattr(self, name)!r}"
                )
        self.step_count = int(state_dict["step_count"])
        self._apply()
