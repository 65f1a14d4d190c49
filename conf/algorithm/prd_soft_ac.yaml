# PRD-soft (beyond the paper): Â_ij weighted by w_ij / max_k w_kj instead of a hard threshold
defaults:
  - prd_ac
  - _self_
name: prd_soft_ac
mode: prd_soft
critic_minibatch_episodes: 2  # the attention's 16 critic steps per batch (prd_ac_attention)
center_advantage: false  # measured without it (today's default was measured with the action test)
relevance:
  estimator: attention  # the soft gate was measured on the attention's weights
