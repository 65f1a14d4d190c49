#!/usr/bin/env bash
# The CUDA path, checked in one short run on a GPU machine; prints one table.
#
#   bash benchmarks/gpu_check.sh            # from the repository root, after the README's install
#
# 1. the training example on the GPU (paired agents M = 30, 5 batches of 32 episodes), fp32 and
#    bf16 autocast: env-steps/s of the last batch and the final reward (finite = it ran);
# 2. PRDCritic forward + backward on one 50-step episode at M = 30, 128, 256 (fp32, bf16):
#    milliseconds (best of 5, synchronised) and peak GPU memory;
# 3. with 2 or more GPUs: a 2-rank torchrun job on NCCL (2 batches), which must finish.
# About 2-4 minutes on one GPU. Nothing here is a test: CI has no GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT

python - <<'EOF'
import torch
assert torch.cuda.is_available(), "no CUDA device: nothing to check"
print(f"torch {torch.__version__}, CUDA {torch.version.cuda}, {torch.cuda.device_count()} x "
      f"{torch.cuda.get_device_name(0)}")
EOF

printf '\n%-34s %-5s %12s %10s\n' "example (paired agents, M = 30)" prec env-steps/s reward
for precision in fp32 bf16; do
  python examples/prd_ac.py +task=paired_agents task.n_agents=30 device=cuda \
    optim.precision=$precision collector.iterations=5 eval.interval=0 checkpoint.interval=0 \
    progress_bar=false hydra.run.dir="$out/$precision" > "$out/$precision.log" 2>&1 \
    || { tail -20 "$out/$precision.log"; exit 1; }
  scalars=$(echo "$out/$precision"/logs/*/scalars/train)
  printf '%-34s %-5s %12.0f %10.3f\n' "" $precision \
    "$(tail -1 "$scalars/env_steps_per_s.csv" | cut -d, -f2)" \
    "$(tail -1 "$scalars/episode_reward.csv" | cut -d, -f2)"
done

python - <<'EOF'
import time
import torch
from torchrl_prd import PRDCritic
from torchrl_prd.precision import autocast

print(f"\n{'PRDCritic fwd+bwd (T = 50)':<34} {'prec':<5} {'M':>4} {'ms':>8} {'peak MiB':>9}")
for M in (30, 128, 256):
    for precision in ("fp32", "bf16"):
        torch.manual_seed(0)
        net = PRDCritic(M, 8, 5).module.cuda()
        obs = torch.randn(50, M, 8, device="cuda")
        action = torch.nn.functional.one_hot(torch.randint(0, 5, (50, M), device="cuda"), 5).float()
        probs = torch.softmax(torch.randn(50, M, 5, device="cuda"), -1)

        def step():
            with autocast(precision, "cuda"):
                value = net(obs, action, probs)[0]
            value.float().sum().backward()

        step()
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        times = []
        for _ in range(5):
            start = time.perf_counter()
            step()
            torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
        peak = (torch.cuda.max_memory_allocated() - base) / 2**20
        print(f"{'':<34} {precision:<5} {M:>4} {1e3 * min(times):>8.2f} {peak:>9.1f}")
EOF

if [ "$(python -c 'import torch; print(torch.cuda.device_count())')" -ge 2 ]; then
  python -m torch.distributed.run --standalone --nproc-per-node 2 examples/prd_ac.py \
    +task=paired_agents task.n_agents=30 device=cuda collector.iterations=2 eval.interval=0 \
    checkpoint.interval=0 progress_bar=false hydra.run.dir="$out/nccl" > "$out/nccl.log" 2>&1 \
    && echo -e "\n2-rank NCCL job: ok" || { tail -20 "$out/nccl.log"; exit 1; }
else
  echo -e "\n2-rank NCCL job: skipped (one GPU)"
fi
