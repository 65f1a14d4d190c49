# social_dilemma (paper Sec. V; DESIGN §8). Override the size with task.n_agents=N.
name: social_dilemma
n_agents: 8
max_steps: 50
kwargs: {}
