# PRD-AC and its baselines (Freed et al., RA-L 2022). `python examples/prd_ac.py` trains the
# small embedded task below; `+task=<name>` picks a paper task (conf/task/), `algorithm=<name>`
# a baseline or ablation (conf/algorithm/). Paper hyperparameters are the defaults.
defaults:
  - algorithm: prd_ac
  - logger: csv
  - _self_

seed: 0
device: cpu

task:                     # embedded default: 4 paired agents, short episodes
  name: paired_agents
  n_agents: 4
  max_steps: 25           # time limit (a truncation: values bootstrap)
  kwargs: {}              # extra scenario arguments (e.g. n_teams)

collector:
  num_envs: 32            # vectorised VMAS envs = episodes per iteration
  num_workers: 1          # > 1 switches to MultiSyncCollector (one process per worker)
  iterations: 300         # one update per collected batch

model:
  actor_cells: [128, 128]
  prd_critic:
    embed_dim: 128        # embeddings, keys, queries and values (paper: 128)
    hidden_dim: null      # null: the paper's linear output layer; N: an MLP with N hidden units
    null_attention: false # true: a null slot in each column's softmax (a stream may attend to nobody)
    qk_norm: true         # LayerNorm on keys and queries: no saturation onto one agent
    center_queries: true  # queries minus their mean over agents: no score shared by every column
    normalizer: softmax   # softmax | entmax15 | sparsemax (sparse: exact zeros in W)
  coma_critic:
    num_cells: [128, 128] # the COMA reference critic's MLP

optim:
  actor_lr: 1.0e-3
  critic_lr: 1.0e-2
  max_grad_norm: 0.5
  critic_minibatch_episodes: 2  # critic-only steps on minibatches of N episodes (0: none); paper: 1 step/episode

loss:
  gamma: 0.99
  entropy_coeff: 1.0e-3
  critic_coeff: 1.0

eval:
  interval: 20            # deterministic evaluation every N iterations (0: never)
  episodes: 16

checkpoint:
  interval: 50            # every N iterations (0: only at the end)
  dir: checkpoints

resume: null              # path to a checkpoint to continue from
progress_bar: true

hydra:
  run:
    dir: outputs/${task.name}/${algorithm.name}/seed${seed}_${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${task.name}/${algorithm.name}/seed${seed}
  job:
    chdir: true
