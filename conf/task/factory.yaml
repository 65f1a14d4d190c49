# factory (paper Sec. V; DESIGN §8). Override the size with task.n_agents=N.
name: factory
n_agents: 9
max_steps: 50
kwargs: {}
