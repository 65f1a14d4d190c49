# collision_v2 (paper Sec. V; DESIGN §8). Override the size with task.n_agents=N.
name: collision_v2
n_agents: 8
max_steps: 50
kwargs: {}
