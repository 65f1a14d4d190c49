# COMA (Foerster et al. 2018): team reward, counterfactual baseline from a Q critic
name: coma
loss: coma
target_update_tau: 0.01 # COMA's TD(λ) targets come from a target critic, soft-updated per critic step
