# PRD-AC whose relevant sets come from a test on actions (ActionTestRelevance): a running
# z-test of the pairwise advantage Â_ij on agent i's centred action, not the critic's attention
defaults:
  - prd_ac
  - _self_
name: prd_ac_action
relevance:
  estimator: action_test
