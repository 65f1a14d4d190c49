"""Headless frames of the tasks (agents, goals, relevant-set arrows) and GIFs of them."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from torchrl_prd.envs import make_env, make_pettingzoo_env, render_frame, TASKS, write_gif

SMALL = {
    "paired_agents": {"n_agents": 4},
    "collision_v1": {"n_agents": 4},
    "collision_v2": {"n_agents": 4},
    "collision_v3": {"n_agents": 6, "n_teams": 2},
    "social_dilemma": {"n_agents": 4, "n_teams": 2},
    "factory": {"n_agents": 6},
}
VIEW = 1.3  # the frame shows [-1.3, 1.3]^2 under its caption band
WHITE = np.array([255, 255, 255])


def pixel(frame: np.ndarray, x: float, y: float) -> np.ndarray:
    """The frame's colour at world point (x, y)."""
    height, width, _ = frame.shape
    band = height - width
    col = int((x + VIEW) / (2 * VIEW) * width)
    row = band + int((VIEW - y) / (2 * VIEW) * width)
    return frame[row, col].astype(int)


def region(frame: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    """The frame's pixels inside the world box [x0, x1] x [y0, y1]."""
    height, width, _ = frame.shape
    band = height - width
    cols = [int((x + VIEW) / (2 * VIEW) * width) for x in (x0, x1)]
    rows = [band + int((VIEW - y) / (2 * VIEW) * width) for y in (y1, y0)]
    return frame[rows[0] : rows[1] + 1, cols[0] : cols[1] + 1].astype(int)


def inked(pixels: np.ndarray) -> int:
    """How many pixels are not (almost) white."""
    return int((np.abs(pixels - WHITE).sum(-1) > 30).sum())


def placed_env(task: str, pos, goal, **kwargs):
    env = make_env(task, num_envs=2, seed=0, **kwargs)
    env.reset()
    scenario = env.base_env.scenario
    scenario.set_state(torch.tensor(pos), goal=torch.tensor(goal))
    return env, scenario


def row_of_agents(n: int, y: float = 0.0) -> list[list[float]]:
    return [[-0.9 + 1.8 * i / (n - 1), y] for i in range(n)]


@pytest.mark.parametrize("task", sorted(TASKS))
def test_frame_is_an_rgb_image_that_follows_the_agents(task):
    env = make_env(task, num_envs=2, seed=0, **SMALL[task])
    env.reset()
    scenario = env.base_env.scenario
    m = scenario.n_agents
    goal = torch.tensor(row_of_agents(m, y=-0.9))
    scenario.set_state(torch.tensor(row_of_agents(m, y=0.5)), goal=goal)
    before = env.render(mode="rgb_array")
    assert before.dtype == np.uint8 and before.ndim == 3 and before.shape[-1] == 3
    assert before.shape[1] == 480 and before.shape[0] > 480  # the arena view under a caption
    assert np.array_equal(before, render_frame(env, step=0))  # function and method agree
    # agent 0 drawn where it stands (just below its centre: the label is on it), not elsewhere
    x0, y0 = row_of_agents(m, y=0.5)[0]
    assert inked(pixel(before, x0, y0 - 0.1)[None]) == 1
    assert inked(pixel(before, x0, -0.3)[None]) == 0
    scenario.set_state(torch.tensor(row_of_agents(m, y=-0.3)), goal=goal)
    after = env.render(mode="rgb_array")
    assert inked(pixel(after, x0, -0.3 - 0.1)[None]) == 1
    assert inked(pixel(after, x0, y0 - 0.1)[None]) == 0


@pytest.mark.parametrize(
    "task,kwargs,same,different",
    [
        ("collision_v3", {"n_agents": 6, "n_teams": 2}, (0, 2), (2, 3)),  # teams 0-2, 3-5
        ("social_dilemma", {"n_agents": 4, "n_teams": 2}, (2, 3), (1, 2)),
        ("factory", {"n_agents": 6}, (3, 5), (2, 3)),  # cells 0-2, 3-5
        ("paired_agents", {"n_agents": 4}, (0, 3), (0, 1)),  # pairs (0, 3), (1, 2)
        ("collision_v1", {"n_agents": 4}, None, (0, 1)),  # one team: a colour per agent
    ],
)
def test_agents_are_coloured_by_team_cell_or_partner(task, kwargs, same, different):
    m = kwargs["n_agents"]
    pos = row_of_agents(m)
    env, _ = placed_env(task, pos, row_of_agents(m, y=-0.9), **kwargs)
    frame = env.render()
    colour = [tuple(pixel(frame, x, y - 0.1)) for x, y in pos]
    if same is not None:
        assert colour[same[0]] == colour[same[1]]
    assert colour[different[0]] != colour[different[1]]


def test_factory_assemblers_are_squares():
    # a square's corner is inked, a disc's is not
    pos = row_of_agents(6)
    env, scenario = placed_env("factory", pos, row_of_agents(6, y=-0.9), n_agents=6)
    frame = env.render()
    corner = 0.15 * 0.9
    inked_corners = [inked(pixel(frame, x - corner, y - corner)[None]) for x, y in pos]
    assert inked_corners == scenario.is_assembler.int().tolist() == [0, 0, 1, 0, 0, 1]


def test_arrows_show_who_is_credited_with_whose_stream():
    pos = [[-0.6, 0.0], [0.6, 0.0], [0.0, 0.7], [0.0, -0.7]]
    goal = [[-0.9, 0.9], [0.9, 0.9], [-0.9, -0.9], [0.9, -0.9]]
    env, _ = placed_env("collision_v1", pos, goal, n_agents=4)
    plain = env.render()
    credit = torch.zeros(4, 4, dtype=torch.bool)
    credit[0, 1] = True  # agent 0 credited with agent 1's reward stream
    arrow = env.render(relevant=credit)
    between = (-0.3, 0.3, -0.1, 0.1)  # on the segment between agents 0 and 1
    assert inked(region(plain, *between)) == 0 < inked(region(arrow, *between))
    # the head points at agent 1: more ink just before agent 1 than just after agent 0
    before_1, after_0 = (0.35, 0.45, -0.1, 0.1), (-0.45, -0.35, -0.1, 0.1)
    assert inked(region(arrow, *before_1)) > inked(region(arrow, *after_0))
    reverse = env.render(relevant=credit.T)
    assert inked(region(reverse, *after_0)) > inked(region(reverse, *before_1))
    # float weights fade the arrow: w = 0.2 is lighter than w = 1
    weak, strong = torch.zeros(4, 4), torch.zeros(4, 4)
    weak[0, 1], strong[0, 1] = 0.2, 1.0
    lightness = [region(env.render(relevant=w), *between).sum(-1).min() for w in (weak, strong)]
    assert lightness[0] > lightness[1]
    # [i, i] rings agent i
    own = torch.zeros(4, 4, dtype=torch.bool)
    own[2, 2] = True
    ring = (-0.05, 0.05, 0.7 + 0.16, 0.7 + 0.2)  # above agent 2, just outside its disc
    assert inked(region(plain, *ring)) == 0 < inked(region(env.render(relevant=own), *ring))
    band = plain.shape[0] - plain.shape[1]  # the caption above the view adds a legend line
    assert np.array_equal(env.render(relevant=torch.zeros(4, 4))[band:], plain[band:])


def test_bad_render_input_is_named():
    env = make_env("collision_v1", num_envs=2, n_agents=4)
    env.reset()
    with pytest.raises(ValueError, match=r"relevant must be an \[M, M\] = \[4, 4\] matrix"):
        env.render(relevant=torch.ones(4, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"weights in \[0, 1\]"):
        env.render(relevant=torch.full((4, 4), 1.5))
    with pytest.raises(ValueError, match=r"weights in \[0, 1\]"):
        env.render(relevant=torch.full((4, 4), float("nan")))
    with pytest.raises(ValueError, match="render mode 'human' is not supported"):
        env.render(mode="human")
    with pytest.raises(IndexError, match="env_index=2 is out of range for 2"):
        env.render(env_index=2)
    with pytest.raises(ValueError, match="size must be an int >= 64"):
        render_frame(env, size=10)


def test_pettingzoo_env_renders_frames():
    assert make_pettingzoo_env("factory").metadata["render_modes"] == ["rgb_array"]
    env = make_pettingzoo_env("factory", max_steps=5, render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[-1] == 3
    for _ in range(3):
        env.step({agent: 2 for agent in env.agents})  # everyone pushes +x
    moved = env.render()
    assert moved.shape == first.shape and not np.array_equal(moved, first)
    assert not np.array_equal(env.render(relevant=torch.eye(9, dtype=torch.bool)), moved)
    with pytest.raises(ValueError, match="render_mode='human' is not supported"):
        make_pettingzoo_env("factory", render_mode="human")
    silent = make_pettingzoo_env("factory")
    silent.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode='rgb_array'"):
        assert silent.render() is None


@pytest.fixture
def frames():
    env = make_env("paired_agents", num_envs=1, seed=0, n_agents=4)
    td = env.reset()
    frames = [env.render()]
    for _ in range(6):
        td = env.step_mdp(env.rand_step(td))
        frames.append(env.render())
    # distinct frames (the caption's step differs): a GIF writer may merge identical ones
    assert all(not np.array_equal(a, b) for a, b in zip(frames, frames[1:]))
    return frames


def test_write_gif_round_trip(frames, tmp_path):
    path = write_gif(frames, tmp_path / "sub" / "episode.gif", fps=5)
    with Image.open(path) as gif:
        assert gif.n_frames == len(frames) == 7
        assert gif.info["duration"] == 200 and gif.info["loop"] == 0
        for k, frame in enumerate(frames):
            gif.seek(k)
            back = np.asarray(gif.convert("RGB"), dtype=int)
            assert back.shape == frame.shape
            assert np.abs(back - frame).mean() < 2  # palette quantisation only


def test_write_gif_rejects_bad_frames(frames, tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match=r"frame 1 must be a uint8 \[H, W, 3\] array"):
        write_gif([frames[0], frames[1][:-1]], tmp_path / "a.gif")
    with pytest.raises(ValueError, match=r"frame 0 must be a uint8"):
        write_gif([frames[0].astype(float)], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="fps must be > 0"):
        write_gif(frames, tmp_path / "a.gif", fps=0)
    assert not list(tmp_path.iterdir())
