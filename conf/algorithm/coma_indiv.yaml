# COMA-indiv: one counterfactual Q per reward stream, A_i = Σ_j [Q_j(a) − E_{b~π_i} Q_j(a^{-i}, b)]
defaults:
  - coma
  - _self_
name: coma_indiv
loss: coma_indiv
