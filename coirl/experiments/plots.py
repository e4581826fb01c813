"""The PNG plots of a results document (seed means per row): validation L2, the competition's
wins and score gap, the critic's value of imagined states, the IL-RL trajectory gap."""

from __future__ import annotations

import os
import statistics
from pathlib import Path

from coirl.experiments.aggregate import ACTOR_LABEL


def _save(fig, out_dir: Path, name: str) -> str:
    import matplotlib.pyplot as plt

    tmp = out_dir / f".tmp-{name}"
    fig.savefig(tmp, dpi=90, format="png")
    os.replace(tmp, out_dir / name)  # atomic: a reader never sees half a picture
    plt.close(fig)
    return name


def _mean_series(runs: list[dict], get) -> tuple[list[float], list[float]]:
    """Seed mean of a per-step series over the steps every seed has."""
    per = [dict(get(r)) for r in runs]
    steps = sorted(set.intersection(*(set(p) for p in per))) if per else []
    return steps, [statistics.mean(p[s] for p in per) for s in steps]


def write_plots(results: list[dict], out_dir: Path) -> list[str]:
    """PNG plots (seed means per run): validation L2, competition wins and score gap, the critic's
    value of imagined states V_ref(s'_hat), the IL-RL trajectory gap. Returns the file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["name"] for r in results))
    by_name = {n: [r for r in results if r["name"] == n] for n in names}
    files: list[str] = []
    if any(r.get("val_curve") for r in results):
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
        for ax, actor in zip(axes, ("il", "rl")):
            for n, runs in by_name.items():
                runs = [r for r in runs if (r.get("val_curve") or {}).get(actor)]
                if runs:
                    steps, ys = _mean_series(runs, lambda r, a=actor: [tuple(p) for p in r["val_curve"][a]])
                    ax.plot(steps, ys, marker="o", ms=3, label=n)
            ax.set_title(f"{ACTOR_LABEL[actor]}: validation L2 avg (seed mean)")
            ax.set_xlabel("iteration")
        axes[0].set_ylabel("m")
        axes[0].legend(fontsize=6)
        fig.tight_layout()
        files.append(_save(fig, out_dir, "val_l2.png"))
    comp = [r for r in results if (r.get("competition") or {}).get("history")]
    if comp:
        fig, axes = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
        for r in comp:
            h = r["competition"]["history"]
            steps = [x["step"] for x in h]
            wins_rl = [sum(1 for y in h[: i + 1] if y["winner"] == "rl") for i in range(len(h))]
            axes[0].plot(steps, wins_rl, marker="o", ms=3, label=f"{r['name']} s{r['seed']}")
            axes[1].plot(steps, [x["score_il"] - x["score_rl"] for x in h], marker="o", ms=3,
                         label=f"{r['name']} s{r['seed']}")
        axes[0].set_ylabel("accumulated RL wins")
        axes[1].set_ylabel("score IL - RL")
        axes[1].set_xlabel("iteration")
        axes[0].legend(fontsize=5)
        fig.tight_layout()
        files.append(_save(fig, out_dir, "competition_wins.png"))
    for key, fname, ylabel in (("v_ref_next", "critic_imagined_value.png", "mean V_ref(s'_hat)"),
                               ("il_rl_gap", "il_rl_gap.png", "L2 gap IL vs RL mean trajectory (m)")):
        series = {n: [r for r in runs if any(key in d for d in r.get("diagnostics", []))] for n, runs in by_name.items()}
        series = {n: runs for n, runs in series.items() if runs}
        if not series:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for n, runs in series.items():
            steps, ys = _mean_series(runs, lambda r, k=key: [(d["step"], d[k]) for d in r["diagnostics"] if k in d])
            ax.plot(steps, ys, label=n)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel + " (seed mean)")
        ax.legend(fontsize=6)
        fig.tight_layout()
        files.append(_save(fig, out_dir, fname))
    return files
