"""Policy-gradient estimator variance of PRD-AC vs Shared-AC along one run (paper, Fig. 4).

    python examples/prd_ac.py +task=paired_agents algorithm=shared_ac hydra.run.dir=runs/shared
    python examples/grad_variance.py runs/shared --episodes 100 --threshold 0.01

At every checkpoint of the run, the actor and critic parameters are loaded once and used for
both estimators (only the credit gate differs); ``--episodes`` independent episodes give as
many gradient estimates, and the variance is the trace of their covariance. Writes
``grad_variance.csv`` (iteration, training episodes, var_prd, var_shared, ratio =
var_shared / var_prd, PRD's mean relevant-set size, estimates, ε) and ``grad_variance.png``
(both curves, log scale, and the ratio) to ``--out`` (default: ``RUN_DIR/grad_variance``).
"""
from __future__ import annotations

import argparse
import csv
from pathlib import Path

from torchrl_prd.analysis import checkpoint_gradient_variance


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="a run directory of examples/prd_ac.py")
    parser.add_argument("--episodes", type=int, default=100, help="estimates per checkpoint")
    parser.add_argument(
        "--threshold", type=float, default=0.01,
        help="ε of the PRD relevant set (w_ij > ε; the run's relative threshold ρ applies too)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seeds the measured episodes")
    parser.add_argument("--out", type=Path, default=None, help="output folder")
    return parser.parse_args(argv)


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["episodes"] for r in rows]
    fig, (ax_var, ax_ratio) = plt.subplots(
        2, 1, sharex=True, figsize=(6, 6), gridspec_kw={"height_ratios": [2, 1]}
    )
    ax_var.plot(x, [r["var_shared"] for r in rows], "o-", label="Shared-AC")
    ax_var.plot(x, [r["var_prd"] for r in rows], "o-", label="PRD-AC")
    ax_var.set_yscale("log")
    ax_var.set_ylabel("gradient variance  tr Cov(g)")
    ax_var.set_title(title)
    ax_var.legend()
    ax_ratio.plot(x, [r["ratio"] for r in rows], "o-", color="k")
    ax_ratio.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax_ratio.set_yscale("log")
    ax_ratio.set_ylabel("Shared / PRD")
    ax_ratio.set_xlabel("training episodes at checkpoint")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv=None) -> None:
    args = parse_args(argv)
    out = args.out if args.out is not None else args.run_dir / "grad_variance"
    out.mkdir(parents=True, exist_ok=True)
    measured = checkpoint_gradient_variance(
        args.run_dir,
        episodes=args.episodes,
        relevance_threshold=args.threshold,
        modes=("prd", "shared"),
        seed=args.seed,
        verbose=True,
    )
    rows = []
    for point in measured:
        prd, shared = point.results["prd"], point.results["shared"]
        rows.append(
            {
                "iteration": point.iteration,
                "episodes": point.episodes,
                "var_prd": prd.trace_covariance,
                "var_shared": shared.trace_covariance,
                "ratio": shared.trace_covariance / prd.trace_covariance
                if prd.trace_covariance > 0
                else float("nan"),
                "prd_relevant_set_size": prd.relevant_set_size,
                "estimates": prd.num_estimates,
                "threshold": prd.relevance_threshold,
            }
        )
    write_csv(rows, out / "grad_variance.csv")
    plot(rows, out / "grad_variance.png", f"{args.run_dir.name}: {args.episodes} episodes")
    print(f"wrote {out / 'grad_variance.csv'} and {out / 'grad_variance.png'}")


if __name__ == "__main__":
    main()
