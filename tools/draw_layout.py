"""Draw a grid-world layout with each agent's name on its square (the colours are the env's, which the
report's curves use too): python tools/draw_layout.py --out docs/gridworld.png"""

import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import envs  # noqa: E402


@dataclass
class Args:
    layout: str = envs.DEFAULT_LAYOUT
    """the ASCII layout (rows split by /)"""
    out: str = "docs/gridworld.png"
    """the PNG to write"""


def draw(layout: str, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = envs.GridWorld(layout=layout, render_mode="rgb_array")
    env.reset(seed=0)
    cell = 32  # gridworld_render.rgb's cell size in pixels
    fig, ax = plt.subplots(figsize=(env.n_cols * 0.9, env.n_rows * 0.9), dpi=100)
    ax.imshow(env.render())
    for name, (r, c) in zip(env.possible_agents, (divmod(p, env.n_cols) for p in env._pos), strict=True):
        ax.text(
            (c + 0.5) * cell,
            (r + 0.5) * cell,
            name,
            ha="center",
            va="center",
            fontsize=7,
            color="white",
            fontweight="bold",
        )
    ax.set_axis_off()
    fig.tight_layout(pad=0.1)
    fig.savefig(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    import cli  # tools/cli.py, beside this file

    cli.run(lambda args: draw(args.layout, args.out), Args)
