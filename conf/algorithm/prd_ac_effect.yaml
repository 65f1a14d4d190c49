# PRD-AC whose relevant sets come from a regression on actions (ActionEffectRelevance): a
# pairwise network fitted to the pairwise advantage Â_ij against agent i's centred action
defaults:
  - prd_ac
  - _self_
name: prd_ac_effect
relevance:
  estimator: action_effect
