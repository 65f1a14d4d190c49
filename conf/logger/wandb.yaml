backend: wandb
project: torchrl_prd
offline: true           # set false (and log in) to sync runs
