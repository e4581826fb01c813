"""A small mutation runner: break one line of the package in a copy and run named tests on it.

The working tree is never touched (tests run in parallel under xdist): :func:`package_copy`
lays the package out in a temporary folder as ``pip install`` would (``[tool.setuptools]``
``package-dir`` and ``packages`` of pyproject.toml: ``coirl/`` from ``coirl/``,
``coirl/callbacks/`` from ``callbacks/``, ...) beside a copy of ``tests/``, ``configs/`` and
pyproject.toml; :func:`mutate` replaces one exact text (found exactly once, else an error, so
a mutation whose line moved fails loudly); :func:`run_jobs` runs pytest on copies, each job in a
process of its own forked from one driver subprocess that has loaded the third-party modules
(:data:`PRELOAD`) but no coirl module; the child puts its copy's package first on ``sys.path``
(what ``PYTHONPATH`` does; the editable install's finder sits at the end of ``sys.meta_path``,
so the copy wins) and checks, after the tests, that every imported ``coirl`` module came from
the copy, exiting with :data:`WRONG_PACKAGE` otherwise.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WRONG_PACKAGE = 99  # a job imported coirl from somewhere else than its copy
# The third-party modules the package imports, loaded once by the driver before it forks a child per
# job (about 10 s on 2 shared cores: once for every job instead of once per job). No coirl module
# is imported before the fork: each child imports its own copy.
PRELOAD = ("numpy", "torch", "torchvision", "lightning.pytorch", "torchmetrics", "torchdata", "shapely", "pytest")
_DRIVER = r"""
import importlib, json, os, sys, time
jobs = json.loads(open(sys.argv[1]).read())
for name in json.loads(sys.argv[2]):
    importlib.import_module(name)
assert not any(n == "coirl" or n.startswith(("coirl.", "tests.")) for n in sys.modules), "coirl imported before the fork"
results = {}
for job in jobs:
    log = os.path.join(job["repo"], f"mutation_runner_{len(results)}.log")
    pid = os.fork()
    if pid == 0:  # the child: this job's copy first on sys.path, pytest in its repo, output to the log
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        code = 1
        try:
            import torch
            torch.set_num_threads(1)
            site = job["site"]
            sys.path.insert(0, site)
            os.chdir(job["repo"])
            import pytest
            code = int(pytest.main(["-x", "-p", "no:xdist", "-p", "no:cacheprovider", *job["tests"]]))
            wrong = sorted(n for n, m in list(sys.modules.items()) if (n == "coirl" or n.startswith("coirl."))
                           and not str(getattr(m, "__file__", None) or "").startswith(site))
            import coirl
            print(f"mutation_runner: coirl from {coirl.__file__}; modules from elsewhere: {wrong}")
            if wrong or not coirl.__file__.startswith(site):
                code = 99
        except BaseException as e:  # noqa: BLE001 - any failure of the runner itself is reported as such
            print(f"mutation_runner: the job failed to run: {e!r}")
            code = 98
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    deadline = time.time() + job["timeout"]
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            code = os.waitstatus_to_exitcode(status)
            break
        if time.time() > deadline:
            os.kill(pid, 9)
            os.waitpid(pid, 0)
            code = 124
            break
        time.sleep(0.05)
    results[job["name"]] = {"returncode": code, "log": log, "seconds": round(time.time() - deadline + job["timeout"], 2)}
print(json.dumps(results))
"""


@dataclass(frozen=True)
class Copy:
    """A copied tree: ``site`` (the importable package, for PYTHONPATH) and ``repo`` (tests,
    configs, pyproject.toml: the folder pytest runs in; it has no ``coirl/`` to shadow the copy)."""

    site: Path
    repo: Path


def package_dirs(pyproject: Path = REPO / "pyproject.toml") -> dict[str, Path]:
    """Each installed package of pyproject.toml -> its source folder in the repository."""
    tool = tomllib.loads(pyproject.read_text())["tool"]["setuptools"]
    explicit = tool.get("package-dir", {})
    out: dict[str, Path] = {}
    for pkg in tool["packages"]:
        if pkg in explicit:
            out[pkg] = REPO / explicit[pkg]
        else:
            parent, _, leaf = pkg.rpartition(".")
            if parent not in out:
                raise ValueError(f"pyproject.toml: package {pkg!r} has no source folder (parent {parent!r} unknown)")
            out[pkg] = out[parent] / leaf
    return out


def package_copy(dest: Path) -> Copy:
    """Copy the package (laid out as installed), tests/, configs/ and pyproject.toml under ``dest``."""
    site, repo = dest / "site", dest / "repo"
    for pkg, src in package_dirs().items():
        target = site.joinpath(*pkg.split("."))
        target.mkdir(parents=True, exist_ok=True)
        files = sorted(src.glob("*.py"))
        if not files:
            raise ValueError(f"package {pkg!r}: no .py files in {src}")
        for f in files:
            shutil.copy2(f, target / f.name)  # copy2 keeps the mtime: the bytecode below stays valid
        if (src / "__pycache__").is_dir():  # saves compiling every module in every copy
            shutil.copytree(src / "__pycache__", target / "__pycache__", dirs_exist_ok=True)
    ignore = shutil.ignore_patterns(".pytest_cache")
    for folder in ("tests", "configs"):
        shutil.copytree(REPO / folder, repo / folder, ignore=ignore)
    shutil.copy2(REPO / "pyproject.toml", repo / "pyproject.toml")
    return Copy(site, repo)


def source_file(copy: Copy, module_path: str) -> Path:
    """The copied file of a repository path (``callbacks/competition.py`` -> ``site/coirl/callbacks/competition.py``)."""
    src = (REPO / module_path).resolve()
    for pkg, folder in sorted(package_dirs().items(), key=lambda kv: -len(str(kv[1]))):
        if src.parent == folder.resolve():
            return copy.site.joinpath(*pkg.split("."), src.name)
    raise ValueError(f"{module_path} is not a module of an installed package (pyproject.toml packages)")


def mutate(copy: Copy, module_path: str, old: str, new: str) -> Path:
    """Replace ``old`` by ``new`` in the copy of ``module_path``; ``old`` must occur exactly once."""
    path = source_file(copy, module_path)
    text = path.read_text()
    count = text.count(old)
    if count != 1:
        raise AssertionError(f"mutation of {module_path}: {old!r} occurs {count} times (want exactly 1): "
                             "the code moved, update the mutation")
    path.write_text(text.replace(old, new))
    for stale in (path.parent / "__pycache__").glob(f"{path.stem}.*.pyc"):
        stale.unlink()
    return path


@dataclass(frozen=True)
class Result:
    """A job's outcome: pytest's exit code (0 passed, 1 some test failed; :data:`WRONG_PACKAGE`,
    98 the runner failed, 124 timed out), its output and its wall time."""

    returncode: int
    output: str
    seconds: float


def run_jobs(jobs: dict[str, tuple[Copy, list[str]]], timeout: float = 120.0) -> dict[str, Result]:
    """Run each job ``name -> (copy, pytest node ids relative to the copy's repo)``, one after the
    other, each in a process of its own forked from one driver subprocess (``-x``, no xdist, no
    cache; pytest's own summary line). ``timeout``: seconds per job."""
    import json

    if not jobs:
        return {}
    spec = [{"name": name, "site": str(c.site), "repo": str(c.repo), "tests": list(tests), "timeout": timeout}
            for name, (c, tests) in jobs.items()]
    first = next(iter(jobs.values()))[0]
    spec_path = first.repo.parent / "mutation_jobs.json"
    spec_path.write_text(json.dumps(spec))
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "OMP_NUM_THREADS": "1"}
    for key in ("PYTEST_XDIST_WORKER", "PYTEST_XDIST_WORKER_COUNT", "PYTEST_ADDOPTS", "PYTHONPATH"):
        env.pop(key, None)
    proc = subprocess.run([sys.executable, "-c", _DRIVER, str(spec_path), json.dumps(PRELOAD)], env=env,
                          capture_output=True, text=True, timeout=60 + timeout * len(jobs), cwd=first.repo.parent)
    if proc.returncode != 0:
        raise RuntimeError(f"mutation runner: the driver failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return {name: Result(r["returncode"], Path(r["log"]).read_text(), r["seconds"]) for name, r in out.items()}
