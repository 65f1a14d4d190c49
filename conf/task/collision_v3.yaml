# collision_v3 (paper Sec. V; DESIGN §8). Override the size with task.n_agents=N.
name: collision_v3
n_agents: 24
max_steps: 50
kwargs: {n_teams: 3}
