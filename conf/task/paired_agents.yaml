# paired_agents (paper Sec. V; DESIGN §8). Override the size with task.n_agents=N.
name: paired_agents
n_agents: 30
max_steps: 50
kwargs: {}
