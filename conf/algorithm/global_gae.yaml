# Global-GAE: the team reward (sum of all agents' rewards), a value baseline, GAE
defaults:
  - prd_ac
  - _self_
name: global_gae
mode: greedy
team_reward: true
