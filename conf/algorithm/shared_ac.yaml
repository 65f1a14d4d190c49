# Shared-AC (-GAE): every agent is credited with every reward stream
defaults:
  - prd_ac
  - _self_
name: shared_ac
mode: shared
