# PRD-AC: each agent keeps the reward streams j whose relevance r_ij > ε (paper, eq. 6, with the
# attention w_ij as r_ij) and, measured better here (docs/results.md), r_ij ≥ a fifth of stream
# j's largest; r_ij is a test of agent i's action on stream j (relevance.estimator).
# The PRD family (PRDLoss) inherits this file; shared keys are in conf/prd_ac.yaml's `algorithm`.
name: prd_ac
loss: prd               # PRDLoss (prd | coma | coma_indiv)
mode: prd               # the credit gate: prd | prd_soft | shared | greedy
team_reward: false      # true: every stream is the team reward (Global-GAE)
gae_lambda: 0.98        # λ of the pairwise GAE advantages Â_ij
clip_epsilon: null      # a float gives PPO-style ratio clipping
center_advantage: true  # A_i minus its mean over the batch: E_π[A_i | s] = 0, so the mean is
                        # the critic's error (factory prd_ppo: 5.93 -> 11.99, docs/results.md)
relevance_threshold:    # ε rises linearly from start to end over the first `episodes`
  start: 0.0
  end: 0.01
  episodes: 15000
  relative: 0.2         # ρ: j ∈ R_i also needs w_ij ≥ ρ max_k w_kj; 0: the paper's rule
relevance:               # the estimator of how much agent i's action matters to stream j
  estimator: action_test  # action_test: a running z-test of Â_ij against agent i's centred
                        # action (ActionTestRelevance; measured ahead of the attention on all six
                        # tasks and at M = 30) | attention: the critic's w_ij (the paper;
                        # algorithm=prd_ac_attention) | action_effect: a pairwise network's
                        # learned effect, tested on the next batch (ActionEffectRelevance)
  state_conditioned: true   # action_test: the action crossed with agent i's observation
  smoothing: 0.95       # action_test, action_effect: per-batch decay of the estimate (~20 batches)
  min_action_variance: 0.05  # action_test, action_effect: an agent's rows are frozen below it
  alpha: 0.05           # action_test, action_effect: family-wise level of the significance (M² pairs)
  hold: 1.0             # action_test, action_effect: the decay per batch of a found influence
                        # (1: it stays, measured better at M = 30; 0: the current evidence alone)
  width: 0.5            # action_test: the soft significance σ((z − z*) / width)'s width in z
                        # (0.5 and 4 critic steps: paired agents' precision 0.99; 1 and 16: 0.87)
  agent_fallback: true  # action_test: an agent none of whose influences is established yet
                        # keeps every stream that varies, as a stream with none keeps every agent
                        # (factory: every supplier found, prd_ppo 3.74 -> 8.56, 5 seeds)
  effect:               # action_effect: the effect network and its fit
    hidden: 64
    fit_steps: 16       # Adam steps per batch
    minibatch_pairs: 16384  # (frame, pair) samples per step: 256 frames at M = 8
    fit_lr: 0.003
    weight_decay: 0.0001
