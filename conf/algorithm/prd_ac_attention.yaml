# PRD-AC as the paper reads its relevant sets: the critic's attention w_ij (AttentionRelevance),
# which says whose state predicts stream j, not whose action moves it (docs/results.md)
defaults:
  - prd_ac
  - _self_
name: prd_ac_attention
relevance:
  estimator: attention
