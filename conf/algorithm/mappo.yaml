# MAPPO (Yu et al. 2022) as in TorchRL's multi-agent PPO: TorchRL's ClipPPOLoss, GAE, a
# centralised MultiAgentMLP critic, the same actor as PRD. Every agent has its own critic MLP:
# one shared centralised MLP gives every agent the same value, no baseline for per-agent rewards.
name: mappo
loss: ppo                 # ClipPPOLoss on ("agents", "reward"), done expanded to the agents
centralised_critic: true  # agent i's value reads every agent's observation
share_critic_params: false
gae_lambda: 0.95
critic_lambda: ${.gae_lambda}  # the critic's targets are GAE's λ-returns
clip_epsilon: 0.2
epochs: 4
team_reward: true         # each agent's reward is the team's sum, as MAPPO/IPPO on cooperative
                          # tasks; false: its own stream (on paired_agents no agent can move it)
normalize_advantage: false  # TorchRL's default; true standardises the advantage over the batch's
                          # frames and agents (pooled, so one scale for every agent's reward)
