"""What every subcommand shares about configs and user errors (one floor below ``cli``,
``experiments`` and ``sim``, so none of them imports another).

* :class:`UserError`: an error in the user's command line, config or input files. ``coirl``
  prints it as one line ``coirl: error: ...`` and exits 2; any other exception is a bug and
  keeps its traceback.
* The ``# base:`` chain: a config whose first comment lines say ``# base: <path>`` is read on
  top of that base (paths relative to the config), so one ablation file is one paper row.
"""

from __future__ import annotations

import re
from pathlib import Path

BASE_RE = re.compile(r"^#\s*base:\s*(\S+)\s*$")


class UserError(ValueError):
    """An error the user can fix (option value, missing file, empty data root): one printed line.

    A ``ValueError``, so code that validates its arguments can raise it where a caller
    expects a ``ValueError``.
    """


def check_choice(option: str, value: str, allowed: tuple[str, ...]) -> None:
    """Raise :class:`UserError` naming ``option`` when ``value`` is not one of ``allowed``."""
    if value not in allowed:
        raise UserError(f"{option}={value!r} is not one of {', '.join(allowed)}")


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
    """Replace each ``--config FILE`` by its base chain (``--config`` per file).

    A file already read earlier on the command line is not read again: ``--config
    ablations/coirl_wo_wm.yaml --config coirl_release.yaml`` applies the release's keys on top of
    the ablation, instead of re-reading coirl.yaml (the release preset's base) over it.
    """
    out: list[str] = []
    seen: set[str] = set()
    i = 0
    while i < len(argv):
        arg = argv[i]
        path = argv[i + 1] if arg == "--config" and i + 1 < len(argv) else (
            arg.split("=", 1)[1] if arg.startswith("--config=") else None)
        if path is None:
            out.append(arg)
            i += 1
            continue
        for c in config_bases(path):
            key = str(Path(c).resolve())
            if key not in seen:
                seen.add(key)
                out += ["--config", c]
        i += 2 if arg == "--config" else 1
    return out
