# Greedy-AC: every agent is credited with its own reward stream only
defaults:
  - prd_ac
  - _self_
name: greedy_ac
mode: greedy
