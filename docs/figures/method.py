"""Draw the method figure of the README: one CoIRL-AD training step as a block diagram.

    python docs/figures/method.py            # writes docs/figures/method.png (1400 x 600 px)

The blocks follow the data flow of a step (see coirl/module.py and the paper's overview
figure): six cameras -> shared encoder -> latent state; the IL actor plans and trains the
latent world model; the RL actor samples a group of trajectories, which the world model rolls
forward in imagination, the rewards score and the critic turns into advantages; every k
iterations the competition compares the two actors and exchanges modules. No data are read.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

OUT = Path(__file__).with_suffix(".png")
W, H, DPI = 14.0, 6.0, 100  # inches at 100 dpi: 1400 x 600 px

SHARED, IL, RL, WM, CRITIC, COMP = "#e6e6e6", "#cfe2f3", "#fde2c4", "#d9ead3", "#e4d7f0", "#fff2b3"
EDGE = "#404040"


def box(ax, x, y, w, h, title, body="", color=SHARED, size=13):
    """A rounded block with a bold title and an optional second line; returns its centre and size."""
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.12",
                                fc=color, ec=EDGE, lw=1.4))
    if body:
        ax.text(x + w / 2, y + h * 0.66, title, ha="center", va="center", fontsize=size, weight="bold")
        ax.text(x + w / 2, y + h * 0.30, body, ha="center", va="center", fontsize=size - 2, linespacing=1.25)
    else:
        ax.text(x + w / 2, y + h / 2, title, ha="center", va="center", fontsize=size, weight="bold")
    return (x, y, w, h)


def arrow(ax, p, q, label="", style="-|>", color=EDGE, ls="-", rad=0.0, lpos=0.5, loff=(0, 0.18), size=11):
    ax.add_patch(FancyArrowPatch(p, q, arrowstyle=style, mutation_scale=16, lw=1.5, color=color,
                                 linestyle=ls, connectionstyle=f"arc3,rad={rad}", shrinkA=2, shrinkB=2))
    if label:
        mx, my = p[0] + (q[0] - p[0]) * lpos + loff[0], p[1] + (q[1] - p[1]) * lpos + loff[1]
        ax.text(mx, my, label, ha="center", va="center", fontsize=size, color=color, style="italic")


def right(b, f=0.5):
    return (b[0] + b[2], b[1] + b[3] * f)


def left(b, f=0.5):
    return (b[0], b[1] + b[3] * f)


def top(b, f=0.5):
    return (b[0] + b[2] * f, b[1] + b[3])


def bottom(b, f=0.5):
    return (b[0] + b[2] * f, b[1])


def main() -> None:
    fig = plt.figure(figsize=(W, H), dpi=DPI)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(0, W)
    ax.set_ylim(0, H)
    ax.axis("off")

    # inputs: six camera views (two rows of three), frames T and T-3
    cams = box(ax, 0.25, 2.3, 1.75, 1.9, "", color="white")
    for i in range(6):
        cx, cy = 0.42 + (i % 3) * 0.5, 3.27 - (i // 3) * 0.52
        ax.add_patch(FancyBboxPatch((cx, cy), 0.4, 0.32, boxstyle="round,pad=0.01,rounding_size=0.04",
                                    fc="#9fb7d0", ec=EDGE, lw=0.8))
    ax.text(1.125, 3.93, "6 cameras", ha="center", va="center", fontsize=13, weight="bold")
    ax.text(1.125, 2.53, "frames T, T-3", ha="center", va="center", fontsize=11)

    enc = box(ax, 2.45, 2.3, 2.0, 1.9, "shared encoder", "backbone +\nview queries\n-> latent state s", SHARED)

    il = box(ax, 5.3, 4.45, 2.3, 1.35, "IL actor", "plan a_IL (6 steps)\nL_IL: imitation", IL)
    rl = box(ax, 5.3, 0.7, 2.3, 1.35, "RL actor", "mean mu, sigma per step\nL_bc (beta) to the expert", RL)
    comp = box(ax, 5.05, 2.5, 2.8, 1.5, "competition", "every k iterations:\ncompare scores, merge or\nreplace queries / decoders",
               COMP, size=12)

    wm = box(ax, 8.7, 2.5, 2.2, 1.5, "latent world model", "(s, trajectory)\n-> next state s'", WM)
    grp = box(ax, 8.45, 0.7, 2.7, 1.35, "group sampling", "G trajectories per sample\n(step-aware)", RL)
    rew = box(ax, 11.6, 0.7, 2.0, 1.35, "rewards", "imitation,\ncollision, map", RL)
    crit = box(ax, 11.6, 2.5, 2.0, 1.5, "critic", "V(s') + EMA ref.\n-> advantages\n-> L_RL", CRITIC, size=13)
    out = box(ax, 8.7, 4.6, 2.2, 1.05, "deployed plan", "3 s, 6 waypoints", IL, size=12)

    arrow(ax, right(cams), left(enc))
    arrow(ax, right(enc, 0.8), left(il, 0.5), "s", rad=-0.15, loff=(-0.05, 0.3))
    arrow(ax, right(enc, 0.2), left(rl, 0.5), "s", rad=0.15, loff=(-0.05, -0.3))
    arrow(ax, right(il, 0.7), left(out, 0.5))
    arrow(ax, right(il, 0.25), top(wm, 0.3), rad=-0.2)
    ax.text(9.5, 4.27, "trains it (L_wm)", ha="left", va="center", fontsize=11, color=EDGE, style="italic")
    arrow(ax, right(rl, 0.5), left(grp, 0.5))
    arrow(ax, top(grp, 0.5), bottom(wm, 0.5), "imagine", loff=(0.48, 0.0))
    arrow(ax, right(grp, 0.5), left(rew, 0.5))
    arrow(ax, right(wm, 0.5), left(crit, 0.5), "s'", loff=(0.0, 0.2))
    arrow(ax, top(rew, 0.5), bottom(crit, 0.5), "r", loff=(0.18, 0.0))
    # the policy gradient goes back to the RL actor, under the bottom row
    grad = "#9a5b13"
    x0, y0 = right(crit, 0.5)
    path_x, path_y = [x0, 13.8, 13.8, 6.45], [y0, y0, 0.3, 0.3]
    ax.plot(path_x, path_y, color=grad, lw=1.5, ls="--")
    arrow(ax, (6.45, 0.3), bottom(rl, 0.5), color=grad)
    ax.text(10.1, 0.16, "advantages -> policy gradient (L_RL)", ha="center", va="center", fontsize=11,
            color=grad, style="italic")
    # the competition exchanges modules between the two actors
    arrow(ax, top(comp, 0.5), bottom(il, 0.5), style="<|-|>", color="#8a6d00")
    arrow(ax, bottom(comp, 0.5), top(rl, 0.5), style="<|-|>", color="#8a6d00")

    fig.savefig(OUT, dpi=DPI)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
