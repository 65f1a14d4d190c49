# PRD-AC that always credits each agent with its own reward stream (g_ii = 1), whatever its
# self-attention (the research code gates it like any other stream; see docs/results.md)
defaults:
  - prd_ac
  - _self_
name: prd_ac_self
keep_own_stream: true
