# PRD-AC whose relevant sets come from a learned action effect (ActionEffectRelevance): a pairwise
# network fitted to Â_ij against agent i's centred action, its predictions tested on the next batch
defaults:
  - prd_ac
  - _self_
name: prd_ac_effect
critic_minibatch_episodes: 2  # 16 critic steps per batch, as its results were measured (not 4)
center_advantage: false  # measured without it (today's default was measured with the action test)
relevance:
  estimator: action_effect
