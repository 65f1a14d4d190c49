"""Headless pictures of the PRD tasks: ``uint8 [H, W, 3]`` frames, and GIFs of them.

:func:`render_frame` draws one environment of a task's batch with Pillow (no display, no
pyglet): the arena ``[-1, 1]^2``; each agent's goal as a ring of the task's goal radius with the
agent's index beside it (unless several agents share the goal, as social-dilemma teams do);
the agents, numbered, coloured by the task's ``colour_groups()`` (collision teams, factory
cells, paired partners, social-dilemma teams) and shaped by its ``agent_roles()`` (factory
assemblers are squares).

Given a relevant-set matrix ``relevant`` ``[M, M]`` -- ``[i, j]``: agent i is credited with
agent j's reward stream, PRD's ``j in R_i`` (``PRDLoss.relevant_set``) -- it also draws an arrow
``i -> j`` in agent i's colour for every credited pair and a ring around agent i for
``[i, i]``. A float matrix in ``[0, 1]`` (attention weights ``w_ij``) fades each arrow towards
the background by its weight; a bool matrix draws every credited pair at full strength.

The usual entry points return these frames: ``make_env(...).render(mode="rgb_array",
env_index=0, relevant=None)`` and ``render()`` of a PettingZoo env built with
``render_mode="rgb_array"``. :func:`write_gif` writes a list of frames as an animation.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image, ImageDraw, ImageFont

from torchrl_prd.envs.base import pairwise_distance, scenario_of

__all__ = ["FRAME_SIZE", "render_frame", "write_gif"]

#: Default side of a frame in pixels.
FRAME_SIZE = 480
#: Colours of the groups (matplotlib's ``tab10``), reused cyclically.
_PALETTE = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
_WHITE = (255, 255, 255)
_INK = (40, 40, 40)
_ARENA = (170, 170, 170)
_SHAPES = ("disc", "square", "diamond")  # role 0, 1, 2
# Half-width of the drawn square: the arena plus a margin for agents spawned on its edge.
_VIEW = 1.3
# Height of the caption band above the arena view, as a fraction of the frame's width.
_CAPTION_BAND = 0.09
# Drawn this many times larger, then downsampled: smooth edges from a drawer without anti-aliasing.
_SUPERSAMPLE = 2
# World units: i -> j and j -> i run side by side this far from the centre line; head size.
_ARROW_OFFSET = 0.03
_ARROW_HEAD = 0.07
_SELF_RING_GAP = 0.04


def render_frame(
    env,
    env_index: int = 0,
    relevant: torch.Tensor | np.ndarray | None = None,
    *,
    step: int | None = None,
    size: int = FRAME_SIZE,
) -> np.ndarray:
    """Draw environment ``env_index`` of a task as a ``uint8 [H, size, 3]`` RGB array.

    The frame is the view of the arena (``size`` pixels square) under a caption band naming
    the task, the step and what colours, shapes and arrows mean.

    Args:
        env: A task environment (what :func:`~torchrl_prd.envs.make_env` or
            :func:`~torchrl_prd.envs.make_pettingzoo_env` return, also wrapped) or its scenario.
        env_index (int): Which environment of the batch to draw.
        relevant (Tensor or array, optional): ``[M, M]`` bool or float in ``[0, 1]``; ``[i, j]``
            credits agent i with agent j's reward stream (drawn as an arrow ``i -> j``).

    Keyword Args:
        step (int, optional): Written into the caption.
        size (int): Side of the frame in pixels.
    """
    scenario = scenario_of(env)
    if isinstance(size, bool) or not isinstance(size, int) or size < 64:
        raise ValueError(f"render_frame: size must be an int >= 64 pixels, got {size!r}")
    pos = getattr(scenario, "pos", None)
    if pos is None:
        raise RuntimeError("render_frame: the environment has no state yet; reset it first")
    if not 0 <= env_index < pos.shape[0]:
        raise IndexError(
            f"render_frame: env_index={env_index} is out of range for {pos.shape[0]} "
            "environment(s)"
        )
    strength = _relevance_matrix(relevant, scenario.n_agents)
    group_name, group = scenario.colour_groups()
    role_names, role = scenario.agent_roles()
    if len(role_names) > len(_SHAPES):
        raise ValueError(f"render_frame: at most {len(_SHAPES)} roles can be drawn: {role_names}")
    colour = [_PALETTE[int(g) % len(_PALETTE)] for g in group]
    pos = pos[env_index].detach().cpu().numpy()

    canvas = _Canvas(size * _SUPERSAMPLE)
    canvas.square((0.0, 0.0), 1.0, outline=_ARENA, width=1.5)  # the arena
    _draw_goals(canvas, scenario.goal[env_index].detach().cpu(), scenario.goal_radius, colour)
    if strength is not None:
        _draw_arrows(canvas, pos, strength, scenario.agent_radius, colour)
    for i, centre in enumerate(pos):
        draw_shape = getattr(canvas, _SHAPES[int(role[i])])
        draw_shape(centre, scenario.agent_radius, fill=colour[i], outline=_INK, width=1)
        canvas.text(centre, str(i), _WHITE, 0.14, centred=True)
    legend = [f"colour = {group_name}"]
    legend += [f"{_SHAPES[k]} = {name}" for k, name in enumerate(role_names) if k > 0]
    if strength is not None:
        legend.append("i -> j: agent i credited with r_j")
    caption = scenario.task_name + ("" if step is None else f"   step {step}")
    canvas.caption([caption, ", ".join(legend)])
    return canvas.pixels()


def _draw_goals(canvas: _Canvas, goal: torch.Tensor, radius: float, colour: list) -> None:
    """A ring of the task's goal radius per goal, numbered unless agents share it."""
    shared = ((pairwise_distance(goal) < 1e-6).sum(-1) > 1).tolist()
    for i, centre in enumerate(goal.numpy()):
        canvas.disc(centre, radius, outline=_fade(colour[i], 0.6), width=1.5)
        canvas.disc(centre, 0.02, fill=colour[i])
        if not shared[i]:
            canvas.text(centre + radius * 0.8, str(i), _fade(colour[i], 0.7), 0.09)


def _draw_arrows(
    canvas: _Canvas, pos: np.ndarray, strength: np.ndarray, radius: float, colour: list
) -> None:
    """An arrow i -> j per credited pair, a ring around i for [i, i]; faded by strength."""
    n_agents = len(pos)
    pairs = [(strength[i, j], i, j) for i in range(n_agents) for j in range(n_agents)]
    for s, i, j in sorted(pairs):  # the strongest on top
        if s == 0:
            continue
        if i == j:
            canvas.disc(pos[i], radius + _SELF_RING_GAP, outline=_fade(colour[i], s),
                        width=1 + 2 * s)
        else:
            canvas.arrow(pos[i], pos[j], radius, _fade(colour[i], s), width=1 + 2 * s)


def write_gif(frames: Sequence[np.ndarray], path: str | Path, *, fps: float = 10.0) -> Path:
    """Write ``frames`` (``uint8 [H, W, 3]`` arrays of one shape) to ``path`` as a looping GIF.

    Pillow stores consecutive identical frames as one frame shown for their total time, so
    the playback is the same but a reader may count fewer frames.
    """
    if len(frames) == 0:
        raise ValueError("write_gif: no frames to write")
    if not fps > 0:
        raise ValueError(f"write_gif: fps must be > 0, got {fps!r}")
    arrays = [np.asarray(frame) for frame in frames]
    first = arrays[0].shape
    for k, array in enumerate(arrays):
        is_rgb = array.dtype == np.uint8 and array.ndim == 3 and array.shape[-1] == 3
        if not is_rgb or array.shape != first:
            raise ValueError(
                f"write_gif: frame {k} must be a uint8 [H, W, 3] array shaped like frame 0 "
                f"{first}, got {array.dtype} {array.shape}"
            )
    # One adaptive palette per frame, without dithering: fast, and flat areas compress well.
    images = [
        Image.fromarray(array).quantize(
            256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE
        )
        for array in arrays
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path, format="GIF", save_all=True, append_images=images[1:],
        duration=round(1000 / fps), loop=0,
    )
    return path


def _relevance_matrix(relevant, n_agents: int) -> np.ndarray | None:
    """``relevant`` as a float ``[M, M]`` array of arrow strengths in ``[0, 1]``."""
    if relevant is None:
        return None
    weight = torch.as_tensor(relevant).detach().cpu()
    if weight.shape != (n_agents, n_agents):
        raise ValueError(
            f"relevant must be an [M, M] = [{n_agents}, {n_agents}] matrix ([i, j]: agent i "
            f"credited with agent j's reward stream), got shape {tuple(weight.shape)}"
        )
    weight = weight.double()
    if not bool(((weight >= 0) & (weight <= 1)).all()):  # also catches NaN
        raise ValueError(
            "relevant must be a bool mask or weights in [0, 1], got values in "
            f"[{weight.min().item():.3g}, {weight.max().item():.3g}]"
        )
    return weight.numpy()


def _fade(colour: tuple[int, int, int], strength: float) -> tuple[int, int, int]:
    """``colour`` mixed with white: full colour at strength 1, white at 0."""
    return tuple(round(255 + strength * (c - 255)) for c in colour)


@lru_cache(maxsize=16)
def _font(pixels: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=pixels)
    except ImportError:  # Pillow built without FreeType: the fixed bitmap font
        return ImageFont.load_default()


class _Canvas:
    """An RGB image: a caption band on top of a square with world coordinates (``y`` up)
    over ``[-_VIEW, _VIEW]^2``."""

    def __init__(self, side: int):
        self.side = side
        self.band = round(side * _CAPTION_BAND)
        self.scale = side / (2 * _VIEW)
        self.image = Image.new("RGB", (side, self.band + side), _WHITE)
        self.draw = ImageDraw.Draw(self.image)

    def _px(self, xy) -> tuple[float, float]:
        x, y = float(xy[0]), float(xy[1])
        return (x + _VIEW) * self.scale, self.band + (_VIEW - y) * self.scale

    def _width(self, width: float) -> int:
        """A line width given in output pixels, in drawing pixels."""
        return max(1, round(width * _SUPERSAMPLE))

    def _box(self, centre, half: float) -> list[float]:
        x, y = self._px(centre)
        h = half * self.scale
        return [x - h, y - h, x + h, y + h]

    def disc(self, centre, radius, *, fill=None, outline=None, width: float = 1) -> None:
        self.draw.ellipse(self._box(centre, radius), fill=fill, outline=outline,
                          width=self._width(width))

    def square(self, centre, half, *, fill=None, outline=None, width: float = 1) -> None:
        self.draw.rectangle(self._box(centre, half), fill=fill, outline=outline,
                            width=self._width(width))

    def diamond(self, centre, half, *, fill=None, outline=None, width: float = 1) -> None:
        x, y = centre
        corners = [(x, y + half), (x + half, y), (x, y - half), (x - half, y)]
        self.draw.polygon([self._px(c) for c in corners], fill=fill, outline=outline,
                          width=self._width(width))

    def arrow(self, start, end, radius: float, colour, *, width: float) -> None:
        """From the edge of the disc at ``start`` to the edge of the disc at ``end``."""
        start, end = np.asarray(start, float), np.asarray(end, float)
        length = np.linalg.norm(end - start)
        if length <= 2 * radius:  # touching discs: no room for an arrow
            return
        u = (end - start) / length
        right = np.array([u[1], -u[0]]) * _ARROW_OFFSET  # keeps j -> i apart from i -> j
        tail, tip = start + u * radius + right, end - u * radius + right
        base = tip - u * _ARROW_HEAD
        half = np.array([-u[1], u[0]]) * _ARROW_HEAD / 2
        self.draw.line([self._px(tail), self._px(base)], fill=colour, width=self._width(width))
        self.draw.polygon([self._px(tip), self._px(base + half), self._px(base - half)],
                          fill=colour)

    def text(self, xy, text: str, colour, height: float, *, centred: bool = False) -> None:
        """``text`` ``height`` world units tall, centred on or starting at ``xy``."""
        font = _font(max(8, round(height * self.scale)))
        x, y = self._px(xy)
        if centred:
            left, top, right, bottom = self.draw.textbbox((0, 0), text, font=font)
            x, y = x - (left + right) / 2, y - (top + bottom) / 2
        self.draw.text((x, y), text, fill=colour, font=font)

    def caption(self, lines: list[str]) -> None:
        font = _font(max(8, self.side // 34))
        x, y = self.side * 0.015, self.side * 0.012
        for line in lines:
            self.draw.text((x, y), line, fill=_INK, font=font)
            y = self.draw.textbbox((x, y), line, font=font)[3] + self.side * 0.008

    def pixels(self) -> np.ndarray:
        """The ``uint8 [H, W, 3]`` frame, each output pixel the mean of its supersamples."""
        return np.array(self.image.reduce(_SUPERSAMPLE), dtype=np.uint8)
