"""``coirl fit|validate|test|predict``: LightningCLI (parser_mode omegaconf) over
:class:`~coirl.module.CoIRLModule` and :class:`~coirl.datamodules.NuScenesDataModule`.

Beside ``model:``, ``data:`` and ``trainer:``, a config has one group per CoIRL-AD callback, so
that an overlay changes one value without restating the callback list:

==============  ==========================================  =================================
group           callback                                    default
==============  ==========================================  =================================
causal_mask     :class:`coirl.callbacks.CausalMask`         il none, rl inverse
ema_critic      :class:`coirl.callbacks.EMACritic`          decay 0.9 (inert without a critic)
competition     :class:`coirl.callbacks.Competition`        mode exchange (inert with one actor)
diagnostics     :class:`coirl.callbacks.CompetitionDiagnostics`  every 10 iterations
==============  ==========================================  =================================

Linked options (set the source, never the target): ``causal_mask.il`` / ``causal_mask.rl`` ->
``model.il_mask`` / ``model.rl_mask`` (the actors are built with their masks), and
``data.num_past_frames`` -> ``model.num_past_frames`` (the model reads the frames the data loads).

Without a logger (``--trainer.logger false``) ``fit`` drops the callbacks that only log
(:data:`NEEDS_LOGGER`), and every run writes its outputs (config.yaml, checkpoints,
test_results.json) to ``--trainer.default_root_dir``, or beside ``--ckpt_path``'s run folder, never
silently to the current folder (:func:`output_folder`); each change is one printed note.
"""

from __future__ import annotations

import os
from typing import Optional

from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.utilities import rank_zero_info

from coirl.callbacks import CausalMask, Competition, CompetitionDiagnostics, EMACritic
from coirl.config import UserError
from coirl.datamodules import NuScenesDataModule
from coirl.module import CoIRLModule

CALLBACK_GROUPS = {"causal_mask": CausalMask, "ema_critic": EMACritic, "competition": Competition,
                   "diagnostics": CompetitionDiagnostics}  # in this order after trainer.callbacks
LINKS = (("causal_mask.il", "model.il_mask"), ("causal_mask.rl", "model.rl_mask"),
         ("data.num_past_frames", "model.num_past_frames"))


# Library messages that say nothing about the user's run, silenced by message (no library warning
# is printed with a code example). Each: (regex, category, why harmless).
QUIET_WARNINGS: tuple[tuple[str, type[Warning], str], ...] = (
    (r"'set_vital' is deprecated", UserWarning,
     "torchdata's StatefulDataLoader calls a torch telemetry API that torch deprecated; the "
     "warning prints that library's source line and has no effect on loading"),
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning,
     "Lightning's own pytree helper uses a torch class torch deprecated; nothing the user can change"),
    (r"Using ModelCheckpoint with manual optimization and every_n_train_steps, but no pre-optimization state "
     r"was saved", UserWarning,
     "Lightning 2.6's ModelCheckpoint says this at every every_n_train_steps save of a manually optimised "
     "module (CoIRLModule steps its optimisers itself). Its 'pre-optimization state' is a hook for a module "
     "with a `layer` submodule and a `saved_models` dict, whose older weights it loads before saving. "
     "CoIRLModule saves after the step, as automatic optimisation does: weights, optimiser moments and "
     "global_step of the same step, what exact resume needs (tests/test_resume.py); older weights beside "
     "newer moments would break it"),
)
# Lightning's advertisements, logged at INFO on every run: not about the run.
QUIET_LOG_PREFIXES: tuple[str, ...] = ("\N{ELECTRIC LIGHT BULB} Tip:",)


def quiet_libraries() -> None:
    """Install the filters of :data:`QUIET_WARNINGS` and :data:`QUIET_LOG_PREFIXES` (idempotent)."""
    import logging
    import warnings

    for regex, category, _why in QUIET_WARNINGS:
        warnings.filterwarnings("ignore", message=regex, category=category)
    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")  # where rank_zero_info logs
    if not any(isinstance(f, DropPrefixes) for f in log.filters):
        log.addFilter(DropPrefixes(QUIET_LOG_PREFIXES))


class DropPrefixes:
    """A logging filter that drops the records whose message starts with one of ``prefixes``."""

    def __init__(self, prefixes: tuple[str, ...]) -> None:
        self.prefixes = prefixes

    def filter(self, record) -> bool:
        return not str(record.getMessage()).startswith(self.prefixes)


class CoIRLCLI(LightningCLI):
    """LightningCLI with the callback groups, the links, ``--test_after_fit``, ``--num_threads`` and ``--tf32``."""

    def add_arguments_to_parser(self, parser) -> None:
        parser.add_argument("--test_after_fit", type=bool, default=False, help="after fit, test the final weights")
        parser.add_argument("--num_threads", type=Optional[int], default=None,
                            help="torch intra-op CPU threads (torch.set_num_threads); null: torch's default, one "
                                 "per core. 1 avoids OpenMP threads spinning against other processes on shared cores")
        parser.add_argument("--tf32", type=bool, default=False,
                            help="float32 matmuls and cuDNN convolutions in TF32 on Ampere and later GPUs "
                                 "(torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32). false: "
                                 "both in full float32. The release's torch 1.9 had both on by default (its 8-GPU "
                                 "overlay, configs/coirl_release_8gpu.yaml, sets true); no effect on the CPU")
        for key, callback in CALLBACK_GROUPS.items():
            parser.add_lightning_class_args(callback, key)
        for source, target in LINKS:
            parser.link_arguments(source, target, apply_on="parse")

    def parse_arguments(self, parser, args) -> None:
        """Parse, then check the inputs before anything is built or printed (one error line).

        ``coirl test`` prints our results table only: Lightning's metric box (``verbose``) repeats
        it as 40 unsorted lines; ``--verbose true`` brings it back."""
        parser.set_defaults({"test.verbose": False})
        self.config = parser.parse_args(args)
        cfg = self.config[self.config.subcommand] if self.config.get("subcommand") else self.config
        check_inputs(cfg)
        set_threads(cfg.get("num_threads"))
        set_tf32(bool(cfg.get("tf32")))

    def before_instantiate_classes(self) -> None:
        """Without a logger: drop the callbacks that need one (:func:`drop_logger_callbacks`) and
        write the outputs to a named folder, never silently the current one (:func:`output_folder`)."""
        cfg = self.config[self.subcommand]
        absolute_paths(cfg)
        if self.subcommand == "fit":
            drop_logger_callbacks(cfg.trainer)
        folder, note = output_folder(cfg.trainer, cfg.get("ckpt_path"), self.subcommand)
        if folder is None:
            return
        cfg.trainer.default_root_dir = folder
        rank_zero_info(note)
        if not cfg.trainer.get("fast_dev_run") and self.subcommand != "fit":  # in the checkpoint's run folder:
            # beside the fit's config.yaml, not over it
            self.save_config_kwargs = {**self.save_config_kwargs, "config_filename": f"{self.subcommand}_config.yaml"}

    def before_fit(self) -> None:
        """Checkpoints are written atomically (:class:`coirl.checkpoint_io.AtomicCheckpointIO`)
        unless the config chose its own checkpoint plugin."""
        from lightning.pytorch.plugins.io import TorchCheckpointIO

        from coirl.checkpoint_io import AtomicCheckpointIO

        strategy = self.trainer.strategy
        if type(strategy.checkpoint_io) is TorchCheckpointIO:
            strategy.checkpoint_io = AtomicCheckpointIO()

    def after_fit(self) -> None:
        if self.config[self.subcommand].get("test_after_fit"):  # our table only, as `coirl test`
            self.trainer.test(self.model, datamodule=self.datamodule, verbose=False)


def lightning_main(argv: list[str]) -> CoIRLCLI:
    """Run a Lightning subcommand with ``argv`` (the ``# base:`` chains already expanded)."""
    quiet_libraries()
    return CoIRLCLI(CoIRLModule, NuScenesDataModule, args=argv,
                    parser_kwargs={"parser_mode": "omegaconf", "exit_on_error": False},
                    save_config_kwargs={"overwrite": True}, auto_configure_optimizers=False)


def compose(argv: list[str]) -> dict:
    """The config ``coirl fit ARGV`` composes (``--print_config``; no class is built), as plain
    data, with the linked targets filled in (``model.il_mask`` from ``causal_mask.il``, ...), so
    ``compose(...)["model"]`` are :class:`CoIRLModule`'s keyword arguments."""
    import contextlib
    import io

    import yaml

    from coirl.config import expand_configs

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        lightning_main(["fit", *expand_configs(list(argv)), "--print_config"])
    cfg = yaml.safe_load(out.getvalue())
    for source, target in LINKS:
        (sg, sk), (tg, tk) = source.split("."), target.split(".")
        cfg[tg][tk] = cfg[sg][sk]
    return cfg


# Lightning callbacks that raise at the start of fit when the trainer has no logger.
NEEDS_LOGGER = ("lightning.pytorch.callbacks.LearningRateMonitor", "lightning.pytorch.callbacks.DeviceStatsMonitor")


def has_logger(trainer) -> bool:
    """Whether ``trainer`` (the parsed ``trainer:`` group) has a logger: ``logger: null`` (or
    ``true``) is Lightning's default TensorBoard logger; ``false`` or ``[]`` is none."""
    logger = trainer.get("logger")
    return logger is None or logger is True or (logger is not False and logger != [])


def drop_logger_callbacks(trainer) -> list[str]:
    """Without a logger, remove from ``trainer.callbacks`` (parsed, not built: ``class_path`` and
    ``init_args``) the callbacks of :data:`NEEDS_LOGGER` or their subclasses: they only log, and
    would stop fit at its start. Prints one note naming them; returns their class names. Only
    ``fit`` runs them (their hooks are training's)."""
    callbacks = trainer.get("callbacks")
    if has_logger(trainer) or not callbacks:
        return []
    callbacks = callbacks if isinstance(callbacks, list) else [callbacks]
    needs = tuple(import_class(path) for path in NEEDS_LOGGER)
    dropped = [c for c in callbacks if issubclass(import_class(c.class_path), needs)]
    if dropped:
        trainer.callbacks = [c for c in callbacks if c not in dropped]
        names = ", ".join(c.class_path.rpartition(".")[2] for c in dropped)
        rank_zero_info(f"no logger: {names} dropped (it only logs; --trainer.logger to keep it)")
    return [c.class_path for c in dropped]


def import_class(path: str) -> type:
    import importlib

    module, _, name = path.rpartition(".")
    return getattr(importlib.import_module(module), name)


def output_folder(trainer, ckpt_path: str | None, subcommand: str) -> tuple[str | None, str]:
    """Where a run without a logger writes (config.yaml, checkpoints, test_results.json, ...),
    and the one-line note that says so; ``(None, "")`` where Lightning's own choice stands (the
    logger's folder, or the user's ``--trainer.default_root_dir``).

    Without a logger Lightning writes into ``trainer.default_root_dir``, whose default is the
    current folder. Instead, in this order:

    1. ``--trainer.default_root_dir`` when given;
    2. under ``--trainer.fast_dev_run`` (a smoke run: Lightning swaps any logger for a dummy and
       suppresses checkpoints), a fresh temporary folder;
    3. with ``--ckpt_path .../RUN/checkpoints/X.ckpt``, the checkpoint's run folder ``RUN``
       (``coirl test`` then saves its config as ``test_config.yaml`` there, beside the fit's
       ``config.yaml``);
    4. otherwise a :class:`UserError` naming ``--trainer.default_root_dir``.
    """
    fast_dev_run = trainer.get("fast_dev_run")
    if trainer.get("default_root_dir") is not None or (has_logger(trainer) and not fast_dev_run):
        return None, ""
    if fast_dev_run:
        import tempfile

        folder = tempfile.mkdtemp(prefix="coirl-fast_dev_run-")
        return folder, f"fast_dev_run: outputs go to the temporary folder {folder} (--trainer.default_root_dir to keep them)"
    if ckpt_path and os.path.isfile(ckpt_path):
        folder = os.path.dirname(os.path.normpath(ckpt_path))  # as given: relative stays relative
        if os.path.basename(os.path.abspath(folder)) == "checkpoints":
            run = os.path.dirname(folder) or "."
            return run, f"no logger: outputs go to {run}, the checkpoint's run folder (--trainer.default_root_dir to choose)"
    raise UserError(f"coirl {subcommand} without a logger (--trainer.logger false) writes its outputs (config.yaml, "
                    "checkpoints, test_results.json) to --trainer.default_root_dir: name that folder, or pass a "
                    "--ckpt_path inside a run's checkpoints/ folder to write beside it")


def absolute_paths(cfg) -> None:
    """``--data.dataroot`` and ``--data.cache_dir`` made absolute (from the current folder), so
    the run's saved ``config.yaml`` names its world: ``coirl test --config runs/.../config.yaml``
    then reads the same data from any folder instead of synthesising a new world there."""
    data = cfg.get("data")
    for key in ("dataroot", "cache_dir"):
        value = data.get(key) if data is not None else None
        if isinstance(value, str) and value and "://" not in value:
            data[key] = os.path.abspath(os.path.expanduser(value))


def set_threads(n: int | None) -> None:
    """``--num_threads``: torch's intra-op threads for this process (None: leave torch's default).

    Measured on 2 shared cores (benchmarks/step_time.py --sizes demo): with other processes
    running, the default 2 OpenMP threads spin-wait for each other and a demo step took 6-7x
    longer than with 1 thread.
    """
    if n is None:
        return
    if n < 1:
        raise UserError(f"--num_threads must be >= 1 or null, got {n}")
    import torch

    torch.set_num_threads(n)


def set_tf32(on: bool) -> None:
    """``--tf32``: TF32 for float32 matmuls and cuDNN convolutions, both on or both off.

    torch 1.9 (the release's) had both on by default; torch >= 1.12 keeps matmuls in full float32
    and still allows TF32 in cuDNN, so one flag sets the two together: ``false`` is float32
    throughout. Set per process from its own command line: every rank that Lightning's ``ddp``
    launcher, ``torchrun`` or SLURM starts parses it (a ``ddp_spawn`` child would not).
    """
    import torch

    torch.backends.cuda.matmul.allow_tf32 = on
    torch.backends.cudnn.allow_tf32 = on


def check_inputs(cfg) -> None:
    """Fail before anything is built (one error line): missing checkpoint, backbone weights
    not available, dataroot without data.

    With a checkpoint file the backbone starts from random weights (``backbone_weights``
    set to null): the checkpoint's weights replace them, so testing or resuming needs no
    ImageNet download.
    """
    ckpt = cfg.get("ckpt_path")
    if ckpt and ckpt not in ("last", "best", "hpc", "registry") and not os.path.isfile(ckpt):
        raise UserError(f"checkpoint not found: {ckpt} (--ckpt_path)")
    model = cfg.get("model")
    if model is not None and "backbone_weights" in model:
        if ckpt and os.path.isfile(ckpt):
            model.backbone_weights = None
        else:
            from coirl.model.perception import resolve_backbone_weights

            resolve_backbone_weights(model.get("backbone"), model.get("backbone_weights"))
    data = cfg.get("data")
    if data is not None and not data.get("synthesize"):
        from coirl.datamodules.prepare import validate_dataroot

        validate_dataroot(data.get("dataroot"), data.get("version"))
