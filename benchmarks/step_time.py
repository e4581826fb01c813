"""Training-step time CoIRL-AD / LAW on the same model sizes, measured in one run.

Interleaves LAW and CoIRL-AD steps (so machine noise hits both), reports the
median step time of each, a profile of one CoIRL-AD step (backbone, world-model
imagination, critic, rewards) and the deployed-planner latency ratio.
Paper: 2.0 (Table "Training time"); target: at most 1.3.

    python benchmarks/step_time.py [--sizes demo paper] [--steps 5]

On CPU the paper config runs at a reduced image size (--paper-image WxH,
default 320x192): stated in the output. Last line: ``step_time_ratio_paper: <value>``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from coirl.module import CoIRLModule  # noqa: E402
from tests.batch_factory import make_batch  # noqa: E402

SIZES = {
    "demo": dict(backbone="small_cnn", small_cnn_channels=(16, 32, 64, 96), embed_dims=64, num_heads=4, ffn_dims=128,
                 dropout=0.0, queries_per_view=4, depth_bins=8, group_size=32),
    "paper": dict(backbone="swin_t", embed_dims=256, num_heads=8, ffn_dims=1024, dropout=0.1, queries_per_view=6,
                  depth_bins=64, group_size=32),
}


DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")


def sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def one_step(m: CoIRLModule, opts: list[torch.optim.Optimizer], batch: dict) -> None:
    parts, _, _ = m.compute_losses(batch, step=0)
    for o in opts:
        o.zero_grad(set_to_none=True)
    sum(parts.values()).backward()
    for o in opts:
        o.step()
    sync()


def build(kind: str, size: dict) -> tuple[CoIRLModule, list]:
    torch.manual_seed(0)
    m = CoIRLModule(strategy="pure_il" if kind == "law" else "decoupled", **size).to(DEVICE)
    opts, _ = m.configure_optimizers()
    return m, opts


def profile_coirl(m: CoIRLModule, batch: dict) -> dict[str, float]:
    """Wall time of the parts of one CoIRL-AD forward (no backward), seconds."""
    from coirl.rewards import compute_rewards
    from coirl.rl.sampling import step_aware_sample

    t: dict[str, float] = {}
    t0 = time.perf_counter()
    feats, hw = m.encoder(batch["img"])
    m.encoder(batch["img_prev"])
    t["backbone (2 frames)"] = time.perf_counter() - t0
    h_w = tuple(batch["img"].shape[-2:])
    t0 = time.perf_counter()
    outs = {}
    for n in m.actors:
        tok = m.actors[n].encode(feats, hw, batch["lidar2img"], h_w)
        outs[n] = dict(m.actors[n].plan(tok, batch["ego_fut_cmd"]), tokens=tok)
    t["actors (latent + planning)"] = time.perf_counter() - t0
    rl = outs["rl"]
    s = step_aware_sample(rl["mu"], rl["sigma"], m.hparams.group_size)
    B, K, G, n, _ = s["actions"].shape
    t0 = time.perf_counter()
    compute_rewards(s["actions"].reshape(B, K * G, n, 2), batch, m.reward_cfg)
    t["rewards"] = time.perf_counter() - t0
    state = rl["tokens"].detach()
    t0 = time.perf_counter()
    with torch.no_grad():
        nxt = m.world_model(state[:, None, None].expand(B, K, G, *state.shape[1:]), s["actions"])
    t["world-model imagination"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    with torch.no_grad():
        m.reference_critic(nxt)
    m.critic(state)
    t["critic (V(s) + V_ref(s'))"] = time.perf_counter() - t0
    return t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="+", default=["demo", "paper"], choices=list(SIZES))
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--demo-image", default="192x112")
    ap.add_argument("--paper-image", default="320x192")
    ap.add_argument("--demo-batch", type=int, default=8)
    args = ap.parse_args()
    torch.set_flush_denormal(True)  # as CoIRLModule.setup does
    ratios = {}
    for size in args.sizes:
        w, h = map(int, (args.demo_image if size == "demo" else args.paper_image).split("x"))
        bsz = args.demo_batch if size == "demo" else 1
        batch = {k: v.to(DEVICE) if torch.is_tensor(v) else v for k, v in make_batch(B=bsz, A=16, H=h, W=w).items()}
        law, law_opt = build("law", SIZES[size])
        coirl, coirl_opt = build("coirl", SIZES[size])
        for m, o in ((law, law_opt), (coirl, coirl_opt)):
            one_step(m, o, batch)  # warm-up
        times = {"law": [], "coirl": []}
        for _ in range(args.steps):
            for name, (m, o) in (("law", (law, law_opt)), ("coirl", (coirl, coirl_opt))):
                t0 = time.perf_counter()
                one_step(m, o, batch)
                times[name].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) for k, v in times.items()}
        ratios[size] = med["coirl"] / med["law"]
        print(f"[{size}] batch {bsz}, images {w}x{h}, {args.steps} interleaved steps on {DEVICE.type}")
        print(f"[{size}] LAW step {med['law'] * 1e3:.1f} ms, CoIRL-AD step {med['coirl'] * 1e3:.1f} ms, ratio {ratios[size]:.3f}")
        coirl.eval()
        law.eval()
        with torch.no_grad():
            prof = profile_coirl(coirl, batch)
            # deployed planner: one actor; interleaved, median of 10, after a warm-up of each
            law(batch)
            coirl(batch)
            ts: dict[str, list[float]] = {"law": [], "coirl": []}
            for _ in range(10):
                for name, m in (("law", law), ("coirl", coirl)):
                    t0 = time.perf_counter()
                    m(batch)
                    sync()
                    ts[name].append(time.perf_counter() - t0)
            lat = {k: statistics.median(v) for k, v in ts.items()}
        total = sum(prof.values())
        print(f"[{size}] CoIRL-AD forward profile ({total * 1e3:.1f} ms):")
        for k, v in sorted(prof.items(), key=lambda kv: -kv[1]):
            print(f"    {k:<28} {v * 1e3:8.1f} ms  {100 * v / total:5.1f}%")
        print(f"[{size}] deployed planner latency CoIRL-AD / LAW: {lat['coirl'] / lat['law']:.3f}")
    for size, r in ratios.items():
        print(f"step_time_ratio_{size}: {r:.3f}")



if __name__ == "__main__":
    main()
