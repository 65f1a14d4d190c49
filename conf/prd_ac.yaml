# PRD-AC and its baselines (Freed et al., RA-L 2022). `python examples/prd_ac.py` trains the
# small embedded task below; `+task=<name>` picks a paper task (conf/task/), a VMAS built-in
# scenario (`+task=vmas/<scenario>`) or a PettingZoo env (`+task=pettingzoo/<env>`, e.g.
# simple_spread from mpe2), `algorithm=<name>` a baseline or ablation (conf/algorithm/). Paper hyperparameters are the defaults.
# Each section is read by one builder of torchrl_prd.training (named beside it).
defaults:
  - _self_                # first: the algorithm and task files below override these values
  - algorithm: prd_ac
  - logger: csv

seed: 0
device: cpu

task:                     # the environment (make_task_env); embedded default: 4 paired agents
  name: paired_agents
  n_agents: 4             # null: the scenario's own default
  max_steps: 25           # time limit (a truncation: values bootstrap)
  kwargs: {}              # extra scenario arguments (e.g. n_teams)
  continuous_actions: false  # true: forces 5u, u in [-1, 1]^2 (built-in tasks; PRD and PPO families)

collector:                # make_collector
  num_envs: 32            # vectorised VMAS envs = episodes per iteration
  num_workers: 1          # > 1 switches to MultiSyncCollector (one process per worker)
  iterations: 300         # one update per collected batch

model:                    # the networks (make_actor, make_loss's critic)
  actor_cells: [128, 128]
  prd_critic:
    embed_dim: 128        # embeddings, keys, queries and values (paper: 128)
    hidden_dim: null      # null: the paper's linear output layer; N: an MLP with N hidden units
    null_attention: true  # a null slot in each column's normaliser (a stream may attend to nobody)
    qk_norm: true         # LayerNorm on keys and queries: no saturation onto one agent
    center_queries: true  # queries minus their mean over agents: no score shared by every column
    normalizer: entmax15  # entmax15 | sparsemax (sparse: exact zeros in W) | softmax (paper)
    null_floor: 1.0e-3    # sparse: the null's score is capped so a column's best agent keeps this
                          # weight (and a gradient); 0: the null can take a column for good
  coma_critic:
    num_cells: [128, 128] # the COMA reference critic's MLP
  ppo_critic:
    num_cells: [128, 128] # MAPPO / IPPO's MultiAgentMLP critic

algorithm:                # the loss, its value estimator and its update per batch: what every
  gamma: 0.99             # algorithm shares; conf/algorithm/<name>.yaml adds keys (make_loss)
  critic_lambda: 0.8      # λ of the critic's TD(λ) targets
  entropy_coeff: 1.0e-3
  critic_coeff: 1.0
  epochs: 1               # optimisation passes over each collected batch
  minibatches: 1          # random minibatches of frames per pass (> 1: advantages fixed per batch)
  critic_minibatch_episodes: 8  # then critic-only steps on minibatches of N episodes (0: none): 4
                          # per batch; paper: 1 joint step per episode (docs/results.md)
  critic_in_joint_step: true  # the joint step steps the critic too; false: the actor alone, the
                          # critic in its own steps only

optim:                    # the per-batch update's optimisers: ActorCriticUpdater (make_updater)
  actor_lr: 1.0e-3
  critic_lr: 1.0e-2
  max_grad_norm: 0.5
  precision: fp32         # fp32 | bf16: matrix products in bf16 under autocast (fp32 weights, losses, GAE)

eval:
  interval: 20            # deterministic evaluation every N iterations (0: never)
  episodes: 16

checkpoint:
  interval: 50            # every N iterations (0: only at the end)
  dir: checkpoints

distributed:              # torchrun --nproc-per-node N examples/prd_ac.py ...: N ranks share each
  timeout_s: 300          # batch (training/distributed.py); a collective waiting longer fails

resume: null              # a checkpoint (or run directory) to continue, in its own run directory
progress_bar: true

hydra:
  run:                    # a resumed run continues in the directory it was started in ...
    dir: ${resumed_run_dir_or:outputs/${task.name}/${algorithm.name}/seed${seed}_${now:%Y-%m-%d_%H-%M-%S}}
  output_subdir: ${unless_resuming:.hydra}  # ... whose .hydra/ keeps the config it started with
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${task.name}/${algorithm.name}/seed${seed}
  job:
    chdir: true
