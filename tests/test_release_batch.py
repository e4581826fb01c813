"""The release's global batch (configs/coirl_release.yaml): one device x 8 samples makes the same
first update as 8 ranks x 1 sample (the release: 8 GPUs; DDP averages the ranks' gradients).

It holds because every loss term is a per-sample mean (``imitation_norm all``; docs/fidelity.md,
section 3, lists the terms), the clip acts on the averaged gradient, and AdamW then sees one gradient.
Compared: the gradient after the clip (AdamW's first moment ``exp_avg = 0.1 g``, and ``exp_avg_sq``)
and the weights after the step, for every parameter.

* One device: the module's own step (``CoIRLModule.training_step``: one backward, the clip of
  ``grad_clip`` over all parameters, the ``optimizer: single`` AdamW and its schedule) under a
  Lightning ``Trainer``, on one batch of 8.
* 8 ranks: simulated in-process (8 ranks on 2 CPU cores took 146 s with ``ddp_spawn``): the
  preset's AdamW from ``configure_optimizers``, 8 single-sample backward passes, their gradients
  averaged (DDP's all-reduce mean), one ``clip_grad_norm_``, one step.
* 2 ranks x 4 with real DDP (``ddp_spawn``, gloo): the same module step under DDP.

The 8 samples differ where a per-batch normaliser would show: valid future steps 6, 6, 3, 6, 1,
6, 4, 2 (``fut_valid_flag`` false below 6), 1 to 4 agents (padded per batch), all three commands.

Randomness: the group sampling draws ``eps [B, n, G, 2]`` from one stream, so a sample's groups
would depend on its place in the batch. Here every sample draws its groups from its own generator
seeded 0 (:func:`same_noise_step_aware`), identical in a batch of 8 and alone. The tiny model's
CNN has BatchNorm, which normalises over the device's batch (the release's Swin-T has LayerNorm
only): it runs on its running statistics (eval mode), a per-sample operation. Dropout is 0.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.strategies import DDPStrategy
from torch.utils.data import DataLoader

from coirl import objective
from coirl.datamodules.nuscenes import collate
from coirl.lightning_cli import compose
from coirl.module import CoIRLModule
from coirl.rl.sampling import step_aware_sample
from tests.batch_factory import make_batch
from tests.conftest import REPO, TINY_YAML

VALID_STEPS = (6, 6, 3, 6, 1, 6, 4, 2)  # per sample: a batch normaliser would weigh them unequally
STEP_AWARE = objective.SAMPLERS["step_aware"]
Update = dict[str, dict[str, torch.Tensor]]  # parameter name -> {"param", "exp_avg", "exp_avg_sq"}


def same_noise_step_aware(mu, sigma, group_size, generator=None, estimator="score_function") -> dict:
    """Step-aware group sampling, each sample from its own generator seeded 0: ``mu [B, n, 2]``,
    ``sigma [B, n]`` -> the sampler's dict with ``[B, ...]`` tensors, whatever the batch size."""
    outs = [step_aware_sample(mu[b:b + 1], sigma[b:b + 1], group_size, torch.Generator().manual_seed(0), estimator)
            for b in range(mu.shape[0])]
    return {k: outs[0][k] if k == "step" else torch.cat([o[k] for o in outs]) for k in outs[0]}


def per_sample_ops(module: torch.nn.Module) -> None:
    """BatchNorm layers on their running statistics (a per-sample op, as the Swin-T's LayerNorm)."""
    for m in module.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


class PerSample(pl.Callback):
    """In every process (``ddp_spawn`` ranks too): the per-sample noise, BatchNorm on running
    statistics, one thread; at the end, rank 0 saves the update (:func:`update_of`) to ``out``."""

    def __init__(self, out: str | None = None) -> None:
        self.out = out

    def setup(self, trainer, pl_module, stage) -> None:
        torch.set_num_threads(1)
        objective.SAMPLERS["step_aware"] = same_noise_step_aware

    def teardown(self, trainer, pl_module, stage) -> None:
        objective.SAMPLERS["step_aware"] = STEP_AWARE

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        per_sample_ops(pl_module)

    def on_train_end(self, trainer, pl_module) -> None:
        if self.out and trainer.is_global_zero:
            torch.save(update_of(pl_module, trainer.optimizers[0]), self.out)


@functools.cache
def release_model_options() -> dict:
    """The ``model:`` options of coirl_release.yaml at the tiny sizes, as the CLI composes them
    (``--data.synthesize true``: nothing is built, so no data root is checked)."""
    cfg = compose(["--config", str(REPO / "configs" / "coirl_release.yaml"), "--config", TINY_YAML,
                   "--data.synthesize", "true"])
    assert cfg["model"]["optimizer"] == "single" and cfg["model"]["imitation_norm"] == "all"
    return cfg["model"]


def release_module(**overrides) -> CoIRLModule:
    """The release preset's model at the tiny sizes (:func:`release_model_options`), seeded."""
    torch.manual_seed(0)
    return CoIRLModule(**{**copy.deepcopy(release_model_options()), **overrides})


def samples() -> list[dict]:
    """8 schema samples (no batch dimension) for :func:`coirl.datamodules.nuscenes.collate`."""
    b = make_batch(B=8, H=36, W=64, seed=3)
    b["ego_fut_cmd"] = torch.nn.functional.one_hot(torch.arange(8) % 3, 3).float()
    out = []
    for i, k in enumerate(VALID_STEPS):
        s = {key: v[i].clone() if torch.is_tensor(v) else v[i] for key, v in b.items() if key != "agent_valid"}
        s["ego_fut_masks"][k:] = 0
        s["ego_fut_masks_prev"][max(k - 1, 0):] = 0
        s["fut_valid_flag"] = torch.tensor(k == len(s["ego_fut_masks"]))
        for key in ("agent_boxes", "agent_fut_boxes", "agent_fut_masks", "agent_cls", "agent_num_pts", "agent_eval_mask"):
            s[key] = s[key][: i % 4 + 1]
        out.append(s)
    return out


def update_of(module: CoIRLModule, opt: torch.optim.Optimizer) -> Update:
    """Every parameter after the step with AdamW's moments (the clipped gradient's trace)."""
    state = opt.state
    return {n: {"param": p.detach().clone(), "exp_avg": state[p]["exp_avg"].clone(),
                "exp_avg_sq": state[p]["exp_avg_sq"].clone()} for n, p in module.named_parameters() if p in state}


def trainer_update(module: CoIRLModule, devices: int, tmp_path: Path) -> Update:
    """One training step of ``module`` (a copy) on the 8 samples, ``8 / devices`` per device."""
    out = str(tmp_path / f"update_{devices}.pt")
    strategy = DDPStrategy(start_method="spawn") if devices > 1 else "auto"
    trainer = pl.Trainer(accelerator="cpu", devices=devices, strategy=strategy, max_steps=1, limit_val_batches=0,
                         logger=False, enable_progress_bar=False, enable_model_summary=False,
                         enable_checkpointing=False, default_root_dir=str(tmp_path), callbacks=[PerSample(out)])
    loader = DataLoader(samples(), batch_size=8 // devices, collate_fn=collate)  # DDP: rank r gets r, r + 2, ...
    trainer.fit(copy.deepcopy(module), train_dataloaders=loader)
    return torch.load(out)


def simulated_ranks(module: CoIRLModule, monkeypatch) -> tuple[Update, float]:
    """8 ranks at batch 1: per-sample gradients averaged, clipped once, one step of the module's
    own AdamW. Returns the update and the gradient norm before the clip."""
    monkeypatch.setattr(objective, "SAMPLERS", {**objective.SAMPLERS, "step_aware": same_noise_step_aware})
    m = copy.deepcopy(module)
    m.train()
    per_sample_ops(m)
    opts, _ = m.configure_optimizers()
    assert len(opts) == 1  # optimizer: single, one AdamW over every parameter
    params = [p for g in opts[0].param_groups for p in g["params"]]
    total = [torch.zeros_like(p) for p in params]
    batches = [collate([s]) for s in samples()]
    for batch in batches:
        m.zero_grad(set_to_none=True)
        parts, _, _ = m.losses(batch, 0)
        sum(parts.values()).backward()
        for acc, p in zip(total, params):
            if p.grad is not None:
                acc += p.grad
    for acc, p in zip(total, params):
        p.grad = acc / len(batches)
    norm = float(torch.nn.utils.clip_grad_norm_(params, m.hparams.grad_clip))
    opts[0].step()
    return update_of(m, opts[0]), norm


def differences(a: Update, b: Update) -> list[str]:
    """The parameters whose update differs beyond float tolerance: moments to 1e-5 of their
    largest entry over the model (rtol 1e-3; measured: under 2e-7 of it), weights to 2e-6 (the
    step is lr / 3 = 1.7e-5; AdamW's g / (|g| + eps) moves with rounding where |g| ~ eps:
    measured 5e-7)."""
    assert a.keys() == b.keys() and len(a) > 50
    scale = {k: max(float(u[k].abs().max()) for u in a.values()) for k in ("exp_avg", "exp_avg_sq")}
    bad = []
    for name in a:
        for k, atol in (("exp_avg", 1e-5 * scale["exp_avg"]), ("exp_avg_sq", 1e-5 * scale["exp_avg_sq"]), ("param", 2e-6)):
            if not torch.allclose(a[name][k], b[name][k], rtol=1e-3, atol=atol):
                bad.append(f"{name}.{k}: max diff {float((a[name][k] - b[name][k]).abs().max()):.3g}")
    return bad


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("overrides", [
    {},  # the preset: its clip of 35 does not act at this size (gradient norm ~0.8)
    {"grad_clip": 0.1, "pg_estimator": "score_function"},  # a clip that acts, and a nonzero policy gradient
], ids=["preset", "clipped_score_function"])
def test_one_device_at_batch_8_makes_the_update_of_8_ranks_at_batch_1(overrides, tmp_path, monkeypatch):
    module = release_module(**overrides)
    one_device = trainer_update(module, 1, tmp_path)
    ranks, norm = simulated_ranks(module, monkeypatch)
    assert (norm > module.hparams.grad_clip) == bool(overrides)  # the case tested: the clip acts, or not
    assert differences(one_device, ranks) == []
    moved = [n for n in one_device if not torch.equal(one_device[n]["param"], module.get_parameter(n).detach())]
    assert len(moved) == len(one_device)  # a real step of every parameter


def test_a_batch_normaliser_breaks_it(tmp_path, monkeypatch):
    """``imitation_norm valid`` divides by the valid entries of the batch, not of each sample:
    with these samples' different valid counts, batch 8 and 8 ranks then differ (docs/fidelity.md)."""
    module = release_module(imitation_norm="valid")
    bad = differences(trainer_update(module, 1, tmp_path), simulated_ranks(module, monkeypatch)[0])
    assert any("planner.actors.il." in b for b in bad)


@pytest.mark.timeout(600)
def test_two_ranks_at_batch_4_make_the_update_of_one_device_at_batch_8(tmp_path):
    """The module's own step under DDP (ddp_spawn, gloo): the ranks' gradients averaged before
    the clip and the step, as the release's 8 GPUs (measured 37-52 s on 2 shared cores: two
    spawned processes importing torch and Lightning)."""
    module = release_module(grad_clip=0.1)
    assert differences(trainer_update(module, 2, tmp_path), trainer_update(module, 1, tmp_path)) == []
