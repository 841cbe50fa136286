"""The Ant study's evals after the failure, kept against empty memory: one panel per failure and method, each seed's
distance as a fraction of its team's pre-failure test (D0), thin, and the median over the seeds, thick; the dashed
line is the strict rule's 0.9 × D0.

    python results/at_failure/figure.py [OUT]  # writes results/at_failure/fig_ant_study.png (or OUT) from the logs
"""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ant_study import FAILURES, METHODS, PROTOCOLS, ROOT, SEEDS, measures  # noqa: E402

COLOURS = {"kept": "tab:orange", "empty": "tab:blue"}
LABELS = {"A": "agent_0 + agent_3 locked", "B": "agent_0 + agent_1 locked"}


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "fig_ant_study.png"
    fig, axes = plt.subplots(len(FAILURES), len(METHODS), figsize=(10, 6.5), sharex=True, sharey=True)
    for row, fail in enumerate(FAILURES):
        for col, (m, name) in enumerate(METHODS.items()):
            ax = axes[row, col]
            for proto, path in PROTOCOLS.items():
                runs = [measures(ROOT / path.format(f=FAILURES[fail], m=m, s=s)) for s in SEEDS]
                curves = [
                    (np.array([e for e, _ in r["evals"]]), np.array([d for _, d in r["evals"]]) / r["D0"])
                    for r in runs
                    if r
                ]
                for x, y in curves:
                    ax.plot(x, y, color=COLOURS[proto], alpha=0.3, linewidth=0.8)
                if curves:  # every run of a protocol evaluates at the same episodes
                    median = np.median(np.stack([y for _, y in curves]), axis=0)
                    ax.plot(curves[0][0], median, color=COLOURS[proto], linewidth=2.2, label=f"{proto} memory, median")
            ax.axhline(0.9, color="black", linestyle="--", linewidth=0.8)
            ax.set_title(f"{name}, {LABELS[fail]}", fontsize=10)
            ax.grid(alpha=0.3)
            if row == len(FAILURES) - 1:
                ax.set_xlabel("episodes since the failure")
            if col == 0:
                ax.set_ylabel("eval distance / D0")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    title = "Teams 4–8 after two legs lock at episodes 8000, 8001 (thin: each seed; dashed: 0.9 × D0)"
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
