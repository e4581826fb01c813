"""Every config in configs/ instantiates and runs one optimisation step (tiny sizes, tiny world)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import copy

import lightning.pytorch as pl
import pytest
import torch
import yaml

from coirl.cli import run as main
from coirl.config import config_bases
from tests.conftest import REPO, TINY_YAML, cli_args, composed_config
from tests.step_fingerprint import compare, fingerprint, load_reference


def _is_plan(path: Path) -> bool:
    """Experiment plans (coirl experiments) are not trainer configs."""
    return "runs" in (yaml.safe_load(path.read_text()) or {})


CONFIGS = sorted(
    str(p.relative_to(REPO)) for p in (REPO / "configs").rglob("*.yaml") if "pieces" not in p.parts and not _is_plan(p)
)


PLANS = sorted(str(p.relative_to(REPO)) for p in (REPO / "configs").rglob("*.yaml") if _is_plan(p))
GROUPS = ("causal_mask", "ema_critic", "competition", "diagnostics")


def _leaves(d: dict, prefix: tuple = ()) -> dict[tuple, object]:
    """Leaf paths of a nested dict (lists are leaves)."""
    out: dict[tuple, object] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_leaves(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = v
    return out


def _own(config: str) -> dict:
    return yaml.safe_load((REPO / config).read_text()) or {}


def test_every_config_is_listed():
    """Every YAML under configs/ is a piece (read only as a base), a plan, or a config of the
    one-step test; every config a plan names is one of them."""
    every = {str(p.relative_to(REPO)) for p in (REPO / "configs").rglob("*.yaml")}
    pieces = {c for c in every if c.startswith("configs/pieces/")}
    assert every == pieces | set(PLANS) | set(CONFIGS) and not set(CONFIGS) & (pieces | set(PLANS))
    for plan in PLANS:
        doc = _own(plan)
        named = [r["config"] for r in doc["runs"]] + list(doc.get("common", []))
        assert set(named) <= set(CONFIGS), plan
        rows = {r["name"] for r in doc["runs"]}
        compared = [*(c[k] for c in doc.get("claims", []) for k in ("model", "baseline")),
                    *(a[k] for a in doc.get("ablations", []) for k in ("full", "ablated")),
                    *(doc.get("baselines") or {}), *(n for v in (doc.get("baselines") or {}).values() for n in v)]
        assert set(compared) <= rows, plan  # the report compares rows the plan has


OVERLAYS = [c for c in CONFIGS if len(config_bases(str(REPO / c))) > 1]


@pytest.mark.parametrize("config", OVERLAYS)
def test_overlay_changes_only_its_own_keys(config):
    """An overlay's composed config differs from its base's in the keys the overlay sets, and
    every key it sets has its value there (a group overlay that silently dropped would fail)."""
    chain = config_bases(str(REPO / config))
    base = composed_config(*(str(Path(c).relative_to(REPO)) for c in chain[:-1]))
    mine = composed_config(config)
    own = {k: v for k, v in _leaves(_own(config)).items()}
    changed = {k for k in set(_leaves(base)) | set(_leaves(mine)) if _leaves(base).get(k) != _leaves(mine).get(k)}
    assert all(any(k[: len(o)] == o for o in own) for k in changed), (config, changed - set(own))
    mine_leaves = _leaves(mine)
    for key, value in own.items():
        got = mine_leaves.get(key, _get(mine, key))
        assert _same(got, value), (config, key, got, value)


def _same(got, want) -> bool:
    """``want`` (a config file's value) holds in ``got`` (the composed one); for a list of
    class_path/init_args items, each item's init_args are a subset of the composed item's."""
    if isinstance(want, list) and want and all(isinstance(w, dict) and "class_path" in w for w in want):
        return isinstance(got, list) and len(got) == len(want) and all(
            g["class_path"] == w["class_path"] and all(g["init_args"].get(k) == v for k, v in w.get("init_args", {}).items())
            for g, w in zip(got, want))
    return got == want


def _get(cfg: dict, key: tuple):
    for k in key:
        cfg = cfg.get(k) if isinstance(cfg, dict) else None
    return cfg


def _took_effect(cli, config: str, extra: list[str]) -> None:
    """The instantiated module, data module and callbacks carry the values the config's files set
    (the last file of its chain that sets a key wins; keys of the tiny overlay and of the
    command line are the test's own)."""
    from coirl import callbacks as cb

    final: dict[tuple, object] = {}
    for path in dict.fromkeys(config_bases(str(REPO / config))):  # read once, where first named (as the CLI)
        final.update(_leaves(yaml.safe_load(Path(path).read_text()) or {}))
    skip = set(_leaves(yaml.safe_load(Path(TINY_YAML).read_text()))) | {
        tuple(a[2:].split(".")) for a in extra if a.startswith("--")} | {("data", "dataroot")}
    classes = {"ema_critic": cb.EMACritic, "competition": cb.Competition, "diagnostics": cb.CompetitionDiagnostics}
    checked = 0
    for key, value in final.items():
        if key in skip or len(key) != 2:
            continue
        if key[0] in ("model", "data"):
            obj = cli.model if key[0] == "model" else cli.datamodule
            have = obj.hparams[key[1]] if key[1] in obj.hparams else getattr(obj, key[1])  # evaluation options
            assert have == _as(value, have), (config, key)
        elif key[0] == "causal_mask" and key[1] in cli.model.actors:
            assert cli.model.actors[key[1]].mask == value, (config, key)
        elif key[0] in classes:
            found = [c for c in cli.trainer.callbacks if type(c) is classes[key[0]]]
            assert len(found) == 1 and getattr(found[0], key[1]) == value, (config, key)
        else:
            continue
        checked += 1
    # a budget overlay sets only trainer keys, which the tiny overlay's one step overrides
    budget_only = all(k[0] == "trainer" for k in _leaves(_own(config)))
    assert checked > 0 or config.startswith("configs/ablations/longtail") or budget_only


def _as(value, like):
    """A YAML value as the type the object holds (lists for tuples)."""
    return list(value) if isinstance(value, (list, tuple)) and isinstance(like, list) else \
        tuple(value) if isinstance(value, list) and isinstance(like, tuple) else value


class HandCheck(pl.Callback):
    """Before the one step: the IL actor's plan on the step's batch, from a copy of the planner
    (batch-norm statistics and the RNG of the real step untouched), and the batch's labels."""

    def __init__(self) -> None:
        self.plan: list | None = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.plan is not None or "il" not in pl_module.planner.actors:
            return
        with torch.random.fork_rng(), torch.no_grad():
            mu = copy.deepcopy(pl_module.planner).plan_batch(batch)["il"]
        self.plan = mu.tolist()
        self.expert = batch["ego_fut_trajs"].tolist()
        self.mask = batch["ego_fut_masks"].tolist()


def hand_imitation_l1(plan: list, expert: list, mask: list, norm: str) -> float:
    """L_imi written out (paper s.3.1: the masked L1 of the 6 x 2 displacements): the sum of
    |plan - expert| over valid steps, divided by the valid entries (``valid``) or all B x 6 x 2
    (``all``, the release's mmdet L1Loss)."""
    total, valid, entries = 0.0, 0.0, 0
    for p_b, e_b, m_b in zip(plan, expert, mask):
        for p_t, e_t, m_t in zip(p_b, e_b, m_b):
            for p, e in zip(p_t, e_t):
                total += abs(p - e) * m_t
                valid += m_t
                entries += 1
    return total / (entries if norm == "all" else max(valid, 1.0))


@pytest.mark.parametrize("config", CONFIGS)
def test_config_runs_one_step(config, tiny_world, tmp_path, capsys):
    """One step of ``config``: its logged L_imi equals :func:`hand_imitation_l1` of the plan (a
    value checked by hand, independent of the reference file), and the step's fingerprint equals
    tests/reference/one_step.json within :data:`tests.step_fingerprint.TOLERANCE`."""
    extra = ["--trainer.default_root_dir", str(tmp_path), "--test_after_fit", "false",
             "--trainer.callbacks+=tests.test_configs.HandCheck"]
    if config == "configs/ddp.yaml":  # DDP itself is tested with 2 CPU ranks in test_ddp.py
        extra += ["--trainer.accelerator", "cpu", "--trainer.devices", "1", "--trainer.strategy", "auto",
                  "--trainer.precision", "32-true"]
    if "longtail" in config:  # the token file restricts the test split only; fit must not need it
        extra += ["--data.token_file", str(tmp_path / "missing_tokens.txt")]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the reference was written with one intra-op thread
    try:
        cli = main(["fit", *cli_args(tiny_world, config, extra=tuple(extra))])
    finally:  # process-wide switches a config may set (the 8-GPU overlay: TF32, deterministic algorithms)
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(False)
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = True  # torch's default
    assert cli.trainer.global_step == 1
    assert all(torch.isfinite(p).all() for p in cli.model.parameters())
    assert cli.trainer.callback_metrics, "nothing was logged"
    _took_effect(cli, config, extra)
    check = next(c for c in cli.trainer.callbacks if isinstance(c, HandCheck))
    if check.plan is not None:  # every config with an IL actor (pure RL has none)
        want_imi = hand_imitation_l1(check.plan, check.expert, check.mask, cli.model.hparams.imitation_norm)
        assert float(cli.trainer.callback_metrics["train/loss_imi"]) == pytest.approx(want_imi, rel=1e-5, abs=1e-7)
    else:
        assert "il" not in cli.model.planner.actors
    got = fingerprint(cli)
    out = os.environ.get("COIRL_WRITE_REFERENCE")
    if out:  # python3 -m tests.step_fingerprint --write (serial)
        ref = load_reference()
        ref[config] = got
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(ref, indent=1, sort_keys=True) + "\n")
        return
    want = load_reference().get(config)
    assert want is not None, f"{config}: no reference step in tests/reference/one_step.json"
    assert compare(got, want, lr=float(cli.model.hparams.lr)) == []


def test_fingerprint_tolerance_is_per_loss_and_counts_adam_sign_flips():
    """The one-step comparison's tolerances, on constructed fingerprints: 1e-4 relative for a loss,
    1e-2 for the RL actor's (a difference of z-score-weighted terms: tests/step_fingerprint.py), and
    10 sign flips of Adam's first step (4 lr each) for a parameter sum; the count exactly."""
    from tests.step_fingerprint import EXACT, compare

    want = {"losses": {"train/loss": 2.0, "train/loss_act": 0.04}, "params": {"count": 10, "sum": 1.0}}

    def got(loss=2.0, act=0.04, count=10, total=1.0):
        return {"losses": {"train/loss": loss, "train/loss_act": act}, "params": {"count": count, "sum": total}}

    lr = 1e-3
    if EXACT:  # COIRL_EXACT_REFERENCE=1: to the bit, every loss and sum
        assert compare(got(), want, lr) == []
        assert [d.split(":")[0] for d in compare(got(act=0.04 + 1e-12, total=1.0 + 1e-12), want, lr)] == [
            "losses.train/loss_act", "params.sum"]
        return
    assert compare(got(loss=2.0 * (1 + 9e-5), act=0.04 * (1 + 9e-3), total=1.0 + 39 * lr), want, lr) == []
    assert [d.split(":")[0] for d in compare(got(loss=2.0 * (1 + 2e-4)), want, lr)] == ["losses.train/loss"]
    assert [d.split(":")[0] for d in compare(got(act=0.04 * (1 + 2e-2)), want, lr)] == ["losses.train/loss_act"]
    assert [d.split(":")[0] for d in compare(got(act=-0.04), want, lr)] == ["losses.train/loss_act"]
    assert [d.split(":")[0] for d in compare(got(total=1.0 + 41 * lr), want, lr)] == ["params.sum"]
    assert [d.split(":")[0] for d in compare(got(count=11), want, lr)] == ["params.count"]


@pytest.mark.parametrize("plan", PLANS)
def test_every_plan_passes_the_plan_checks(plan):
    """Each stored plan loads through coirl.experiments.plan's checks (rows, comparisons, worlds,
    reuse, choices), so a plan that would be refused at its first run is caught here."""
    from coirl.experiments.plan import load_plan, plan_jobs

    doc = load_plan(str(REPO / plan))
    assert len(plan_jobs(doc)) >= len(doc["runs"]) >= 1
