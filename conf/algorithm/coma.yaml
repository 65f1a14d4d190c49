# COMA (Foerster et al. 2018): team reward, counterfactual baseline from a Q critic
defaults:
  - prd_ac
  - _self_
name: coma
loss: coma
mode: null
target_update_tau: 0.01
