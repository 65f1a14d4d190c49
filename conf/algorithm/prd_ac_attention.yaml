# PRD-AC as the paper reads its relevant sets: the critic's attention w_ij (AttentionRelevance),
# which says whose state predicts stream j, not whose action moves it (docs/results.md)
defaults:
  - prd_ac
  - _self_
name: prd_ac_attention
critic_minibatch_episodes: 2  # 16 critic-only steps per batch: the attention must leave uniform
                        # (with 4, collision v2 and v3 and factory lose; docs/results.md)
center_advantage: false  # measured without it (today's default was measured with the action test)
relevance:
  estimator: attention
