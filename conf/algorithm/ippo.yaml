# IPPO (de Witt et al. 2020): MAPPO with a decentralised critic, agent i's value from its own
# observation (one MLP shared by every agent, as in TorchRL's multi-agent PPO)
defaults:
  - mappo
  - _self_
name: ippo
centralised_critic: false
share_critic_params: true
