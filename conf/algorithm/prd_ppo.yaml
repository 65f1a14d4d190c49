# PRD-MAPPO style: PRD advantages with PPO ratio clipping and several epochs per batch
defaults:
  - prd_ac
  - _self_
name: prd_ppo
clip_epsilon: 0.2
epochs: 4
