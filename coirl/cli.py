"""The ``coirl`` command: a thin dispatcher.

Every subcommand lives in its own module; ``coirl --help`` lists them. Errors the user can fix
(:class:`coirl.config.UserError`, an unknown or badly typed option, a missing file, bad data)
print one line ``coirl: error: ...`` and exit 2; anything else is a bug and keeps its traceback
(``COIRL_DEBUG=1`` shows the traceback of user errors too).
"""

from __future__ import annotations

import importlib
import os
import sys

# name -> (module, function, one line of help). fit/validate/test/predict go to LightningCLI.
SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "fit": ("coirl.lightning_cli", "lightning_main", "train (LightningCLI: --config FILE [--config OVERLAY ...])"),
    "validate": ("coirl.lightning_cli", "lightning_main", "validate a checkpoint (--ckpt_path)"),
    "test": ("coirl.lightning_cli", "lightning_main", "the paper's table for both actors and the baselines (--ckpt_path)"),
    "predict": ("coirl.lightning_cli", "lightning_main", "per-sample plans of the deployed actor"),
    "data": ("coirl.datamodules.cli", "data_main", "synthetic world, cache preparation, long-tail subsets, ceilings"),
    "sim": ("coirl.sim.cli", "sim_main", "closed-loop evaluation of a checkpoint in the synthetic world"),
    "export": ("coirl.export", "export_main", "the deployed planner alone, as an ExportedProgram or ONNX"),
    "experiments": ("coirl.experiments.runner", "experiments_main", "a plan of configs x seeds -> results JSON and Markdown"),
}
LIGHTNING = ("fit", "validate", "test", "predict")


def usage() -> str:
    width = max(map(len, SUBCOMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {help_}" for name, (_, _, help_) in SUBCOMMANDS.items())
    return (f"usage: coirl SUBCOMMAND [options]   (coirl SUBCOMMAND --help for its options)\n\n"
            f"CoIRL-AD and LAW: training, evaluation and tools.\n\nsubcommands:\n{rows}\n")


def main(argv: list[str] | None = None) -> None:
    """The console script: returns nothing, so the exit status is 0 on success."""
    run(argv)


def run(argv: list[str] | None = None):
    """Run the command in-process; returns what the subcommand returns (the LightningCLI object
    for fit/validate/test/predict)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), end="")
        return None
    if argv[0] not in SUBCOMMANDS:
        return _fail(f"unknown subcommand {argv[0]!r}; one of {', '.join(SUBCOMMANDS)} (coirl --help)")
    module, fn, _ = SUBCOMMANDS[argv[0]]
    try:
        from coirl.config import expand_configs

        entry = getattr(importlib.import_module(module), fn)
        return entry(expand_configs(argv)) if argv[0] in LIGHTNING else entry(argv[1:])
    except Exception as err:  # noqa: BLE001 - user errors become one line below, bugs re-raise
        if os.environ.get("COIRL_DEBUG", "") not in ("", "0") or not is_user_error(err):
            raise
        return _fail(" ".join(str(err).split()))


def _fail(message: str):
    print(f"coirl: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def is_user_error(err: BaseException) -> bool:
    """Whether ``err`` is the user's to fix: our UserError, jsonargparse's ArgumentError (unknown or
    badly typed options), a missing file, or bad data (DataError)."""
    from jsonargparse import ArgumentError

    from coirl.config import UserError
    from coirl.datamodules.cache import DataError

    return isinstance(err, (UserError, ArgumentError, FileNotFoundError, DataError))


if __name__ == "__main__":
    main()
