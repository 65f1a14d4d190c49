# Shared-AC-MC: Shared-AC with Monte-Carlo advantages (GAE λ = 1 against the learned baseline)
defaults:
  - prd_ac
  - _self_
name: shared_ac_mc
mode: shared
gae_lambda: 1.0
