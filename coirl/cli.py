"""The ``coirl`` command.

* ``coirl fit|validate|test|predict --config FILE [--config OVERLAY ...]``:
  LightningCLI (parser_mode omegaconf) over :class:`CoIRLModule` and
  :class:`NuScenesDataModule`. A config whose first lines say
  ``# base: <path>`` is read on top of that base (paths relative to the
  config), so one ablation file is one paper row.
* ``coirl data synth|prepare|longtail``: the data tools.
* ``coirl experiments --plan PLAN --out DIR``: seeds x configs -> results JSON, Markdown, plots.
* ``coirl export`` (the deployed planner alone) and ``coirl sim`` (closed-loop evaluation in the
  synthetic world, :mod:`coirl.sim`).

Errors the user can fix (unknown key, missing file, empty dataroot) print one
line ``coirl: error: ...`` and exit 2; ``COIRL_DEBUG=1`` shows the traceback.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path
from typing import Optional

BASE_RE = re.compile(r"^#\s*base:\s*(\S+)\s*$")


class UserError(Exception):
    """An error caused by the command line or the input files: printed as one line."""


def config_bases(path: str, seen: tuple[str, ...] = ()) -> list[str]:
    """The chain of configs to read for ``path``: its ``# base:`` ancestors first, then itself."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"config file not found: {path}")
    key = str(p.resolve())
    if key in seen:
        raise UserError(f"config {path}: '# base:' chain loops back to itself")
    chain: list[str] = []
    with p.open() as f:
        for line in f:
            if not line.startswith("#"):
                break
            m = BASE_RE.match(line.strip())
            if m:
                chain += config_bases(str(p.parent / m.group(1)), (*seen, key))
    return [*chain, str(p)]


def expand_configs(argv: list[str]) -> list[str]:
    """Replace each ``--config FILE`` by its base chain (``--config`` per file)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--config" and i + 1 < len(argv):
            for c in config_bases(argv[i + 1]):
                out += ["--config", c]
            i += 2
            continue
        if arg.startswith("--config="):
            for c in config_bases(arg.split("=", 1)[1]):
                out += ["--config", c]
            i += 1
            continue
        out.append(arg)
        i += 1
    return out


# Library messages that say nothing about the user's run, silenced by message (issue 14:
# "no library warning is printed with a code example"). Each: (regex, category, why harmless).
QUIET_WARNINGS: tuple[tuple[str, type[Warning], str], ...] = (
    (r"'set_vital' is deprecated", UserWarning,
     "torchdata's StatefulDataLoader calls a torch telemetry API that torch deprecated; the "
     "warning prints that library's source line and has no effect on loading"),
    (r"`isinstance\(treespec, LeafSpec\)` is deprecated", FutureWarning,
     "Lightning's own pytree helper uses a torch class torch deprecated; nothing the user can change"),
)
# Lightning's advertisements, logged at INFO on every run: not about the run.
QUIET_LOG_PREFIXES: tuple[str, ...] = ("\N{ELECTRIC LIGHT BULB} Tip:",)


def _quiet_libraries() -> None:
    """Install the filters of :data:`QUIET_WARNINGS` and :data:`QUIET_LOG_PREFIXES` (idempotent)."""
    import logging
    import warnings

    for regex, category, _why in QUIET_WARNINGS:
        warnings.filterwarnings("ignore", message=regex, category=category)
    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")  # where rank_zero_info logs
    if not any(isinstance(f, _DropPrefixes) for f in log.filters):
        log.addFilter(_DropPrefixes(QUIET_LOG_PREFIXES))


class _DropPrefixes:
    """A logging filter that drops the records whose message starts with one of ``prefixes``."""

    def __init__(self, prefixes: tuple[str, ...]) -> None:
        self.prefixes = prefixes

    def filter(self, record) -> bool:
        return not str(record.getMessage()).startswith(self.prefixes)


def _results_progress_bar():
    """Lightning's tqdm bar, but the test bar ends its line when the test epoch ends.

    ``CoIRLModule.on_test_epoch_end`` prints the results table; callbacks' epoch-end hooks
    run before the module's, so closing the bar there puts the table's header on a line of
    its own (otherwise it follows ``Testing DataLoader 0: 100%|...`` on the same line).
    """
    from lightning.pytorch.callbacks import TQDMProgressBar

    class ResultsProgressBar(TQDMProgressBar):
        def on_test_epoch_end(self, trainer, pl_module) -> None:
            if self._test_progress_bar is not None:
                self._test_progress_bar.close()  # on_test_end closes it again: a no-op in tqdm

    return ResultsProgressBar()


def _lightning_cli(argv: list[str]):
    from lightning.pytorch.callbacks import ProgressBar
    from lightning.pytorch.cli import LightningCLI

    from coirl.datamodules import NuScenesDataModule
    from coirl.module import CoIRLModule

    _quiet_libraries()

    class CoIRLCLI(LightningCLI):
        def add_arguments_to_parser(self, parser) -> None:
            parser.add_argument("--test_after_fit", type=bool, default=False, help="after fit, test the final weights")
            parser.add_argument("--num_threads", type=Optional[int], default=None,
                                help="torch intra-op CPU threads (torch.set_num_threads); null: torch's default, one "
                                     "per core. 1 avoids OpenMP threads spinning against other processes on shared cores")

        def _prepare_subcommand_parser(self, klass, subcommand: str, **kwargs):
            """``coirl test`` prints our results table only: Lightning's metric box (``verbose``)
            repeats it as 40 unsorted lines. ``--verbose true`` brings it back."""
            parser = super()._prepare_subcommand_parser(klass, subcommand, **kwargs)
            if subcommand == "test":
                parser.set_defaults(verbose=False)
            return parser

        def _instantiate_trainer(self, config: dict, callbacks: list):
            """The default progress bar is :func:`_results_progress_bar` (one the config names wins)."""
            given = config.get("callbacks") or []
            named = [*callbacks, *(given if isinstance(given, list) else [given])]
            if config.get("enable_progress_bar") is not False and not any(isinstance(c, ProgressBar) for c in named):
                callbacks = [*callbacks, _results_progress_bar()]
            return super()._instantiate_trainer(config, callbacks)

        def _set_seed(self) -> None:  # runs first after parsing: check inputs before anything prints
            cfg = self.config[self.subcommand] if self.subcommand else self.config
            _check_inputs(cfg)
            _set_threads(cfg.get("num_threads"))
            super()._set_seed()

        def after_fit(self) -> None:
            if self.config[self.subcommand].get("test_after_fit"):  # our table only, as `coirl test`
                self.trainer.test(self.model, datamodule=self.datamodule, verbose=False)

    saved, sys.argv = sys.argv, sys.argv[:1]  # the expanded args replace the command line
    try:
        return CoIRLCLI(
            CoIRLModule,
            NuScenesDataModule,
            args=argv,
            parser_kwargs={"parser_mode": "omegaconf", "exit_on_error": False},
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )
    finally:
        sys.argv = saved


def _set_threads(n: int | None) -> None:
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


def _check_inputs(cfg) -> None:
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


def _data_cli(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="coirl data", description="synthetic world, preparation, long-tail subsets")
    sub = parser.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synth", help="write a synthetic world in the nuScenes format")
    s.add_argument("--out", required=True)
    s.add_argument("--preset", default="demo", choices=["demo", "bench"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--scenes", type=int, default=None)
    s.add_argument("--image-size", default=None, help="WxH, e.g. 400x224")
    s.add_argument("--version", default="v1.0-synth")
    s.add_argument("--workers", type=int, default=None)
    s.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("prepare", help="build the per-sample cache through nuscenes-devkit")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=None)
    lt = sub.add_parser("longtail", help="the paper's symmetric long-tail subsets from prediction files")
    lt.add_argument("--pred", action="append", required=True, help="prediction JSON written by `coirl test` (repeat)")
    lt.add_argument("--kind", required=True, choices=["l2", "collision"])
    lt.add_argument("--out", required=True)
    lt.add_argument("--actor", default="il")
    c = sub.add_parser("ceilings", help="predictability ceilings of a world: simple predictors' val L2")
    c.add_argument("--dataroot", required=True)
    c.add_argument("--version", default="v1.0-synth")
    c.add_argument("--train-split", default="train")
    c.add_argument("--val-split", default="val")
    c.add_argument("--holdout-scenes", type=int, default=0, help="as --data.holdout_scenes of the run compared")
    args = parser.parse_args(argv)
    if args.cmd == "synth":
        from coirl.datamodules.synth import synthesize

        size = None
        if args.image_size:
            m = re.fullmatch(r"(\d+)x(\d+)", args.image_size)
            if not m:
                raise UserError(f"--image-size {args.image_size!r}: expected WxH, e.g. 400x224")
            size = (int(m.group(1)), int(m.group(2)))
        kw = {"overwrite": True} if args.overwrite else {}
        out = synthesize(args.out, preset=args.preset, seed=args.seed, scenes=args.scenes, image_size=size,
                         version=args.version, workers=args.workers, **kw)
        print(f"synthetic world written to {out}")
    elif args.cmd == "prepare":
        from coirl.datamodules import prepare

        out = prepare(args.dataroot, args.version, args.out, num_workers=args.workers)
        print(f"cache written to {out}")
    elif args.cmd == "ceilings":
        from coirl.ceilings import ceilings, format_ceilings
        from coirl.datamodules import NuScenesDataModule

        dm = NuScenesDataModule(dataroot=args.dataroot, version=args.version, train_split=args.train_split,
                                val_split=args.val_split, holdout_scenes=args.holdout_scenes, image_cache=False)
        train, val = dm.indices("train"), dm.indices("val")  # loads (and if needed builds) the cache
        print(format_ceilings(ceilings(dm.cache.arrays, train, val)))
    else:
        from coirl.datamodules import build_longtail

        tokens = build_longtail(args.pred, args.kind, args.out, actor=args.actor)
        print(f"{len(tokens)} tokens written to {args.out}")


def main(argv: list[str] | None = None) -> None:
    """The console script: returns nothing, so the exit status is 0 on success."""
    run(argv)


def run(argv: list[str] | None = None):
    """Run the command in-process; returns the LightningCLI object (None for ``data``/``experiments``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = os.environ.get("COIRL_DEBUG", "") not in ("", "0")
    try:
        if argv and argv[0] == "data":
            _data_cli(argv[1:])
            return None
        if argv and argv[0] == "experiments":
            from coirl.experiments import experiments_main

            experiments_main(argv[1:])
            return None
        if argv and argv[0] == "export":
            from coirl.export import export_main

            export_main(argv[1:])
            return None
        if argv and argv[0] == "sim":
            from coirl.sim.cli import sim_main

            sim_main(argv[1:])
            return None
        return _lightning_cli(expand_configs(argv))
    except Exception as err:  # noqa: BLE001 - turned into one line below
        if debug or not _is_user_error(err):
            raise
        msg = " ".join(str(err).split())
        print(f"coirl: error: {msg}", file=sys.stderr)
        raise SystemExit(2) from None


def _is_user_error(err: BaseException) -> bool:
    from jsonargparse import ArgumentError

    try:
        from coirl.datamodules.cache import DataError
    except ImportError:  # pragma: no cover
        DataError = ()  # type: ignore[assignment]
    return isinstance(err, (UserError, ArgumentError, FileNotFoundError, DataError)) or type(err) is ValueError


if __name__ == "__main__":
    main()
