# PRD-AC: each agent keeps the reward streams j with attention w_ij > ε (paper, eq. 6)
name: prd_ac
loss: prd               # prd | coma | coma_indiv
mode: prd               # prd | prd_soft | shared | greedy
keep_own_stream: false  # true: always credit an agent with its own stream (g_ii = 1)
team_reward: false
gae_lambda: 0.98
critic_lambda: 0.8
clip_epsilon: null      # a float gives PPO-style ratio clipping
epochs: 1               # optimisation passes over each collected batch
relevance_threshold:    # ε rises linearly from start to end over the first `episodes`
  start: 0.0
  end: 0.01
  episodes: 15000
  per_agent: false      # true: start and end are fractions c of uniform attention, ε = c / M
target_update_tau: null # a float: bootstrap from a target critic, soft-updated by it per critic step
