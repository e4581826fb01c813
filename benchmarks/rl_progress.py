"""Does the RL actor learn? A 300-step demo-config run: all losses finite, and the RL actor's
mean training reward over the last 50 steps against the first 50.

    python benchmarks/rl_progress.py [--steps 300] [--dataroot data/synth-demo]

Last line: ``rl_reward_gain: <end - start>``.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from coirl.cli import run as coirl_main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--dataroot", default=str(ROOT / "data/synth-demo"))
    ap.add_argument("--window", type=int, default=50)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cli = coirl_main([
            "fit", "--config", str(ROOT / "configs/demo.yaml"), "--data.dataroot", args.dataroot,
            "--trainer.max_steps", str(args.steps), "--trainer.val_check_interval", str(args.steps),
            "--trainer.limit_val_batches", "0", "--trainer.default_root_dir", tmp, "--test_after_fit", "false",
            "--trainer.logger.init_args.save_dir", tmp, "--trainer.enable_progress_bar", "false",
            "--model.nan_policy", "raise",  # a non-finite loss would stop the run with an error
        ])
        diag = next(c for c in cli.trainer.callbacks if type(c).__name__ == "CompetitionDiagnostics")
        losses = {k: float(v) for k, v in cli.trainer.callback_metrics.items() if k.startswith("train/loss")}
    rows = [r for r in diag.history if "reward_mean" in r]
    rewards = [r["reward_mean"] for r in rows]
    w = max(1, min(args.window // diag.every_n_steps, len(rewards) // 2))
    start, end = sum(rewards[:w]) / w, sum(rewards[-w:]) / w
    finite = all(math.isfinite(v) for v in losses.values()) and all(math.isfinite(x) for x in rewards)
    print(f"steps: {cli.trainer.global_step}; final losses {losses}; all finite: {finite}")
    print(f"RL actor mean return of its sampled groups (sum of 6 step rewards), steps {rows[0]['step']:.0f}-"
          f"{rows[w - 1]['step']:.0f}: {start:.4f}; steps {rows[-w]['step']:.0f}-{rows[-1]['step']:.0f}: {end:.4f}")
    print(f"rl_reward_gain: {end - start:.4f}")


if __name__ == "__main__":
    main()
