"""docs/fidelity.md cites our code by name, never by line number, so that its citations cannot
rot silently: every ``path.py::name`` (``name`` a function, class or module constant, or
``Class.member``) is defined there (read with ``ast``, nothing imported), every
``configs/x.yaml: a.b.c`` key is set in that file, every path of ours exists, and no line number
is attached to our code. Line numbers are the release's (``SEU-zxj/CoIRL-AD`` @ ``73dd67b``,
``BraveGroup/LAW`` @ ``b2f6a78``) and the paper's (``tex Lx``): each must follow one of them.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import yaml

from tests.conftest import REPO

DOC = REPO / "docs" / "fidelity.md"
OUR_DIRS = ("coirl", "callbacks", "datamodules", "configs", "tests", "benchmarks", "docs")
_DIRS = "|".join(OUR_DIRS)
CODE = re.compile(rf"`((?:{_DIRS})/[\w/.-]+\.py)::([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)?)`")
CONFIG = re.compile(r"`(configs/[\w/.-]+\.yaml): ([\w.]+(?:, [\w.]+)*)`")
PATH = re.compile(rf"`((?:{_DIRS})/[\w/.-]+)(?:::[\w.]+|: [\w., ]+)?`")
TOKEN_THEN_LINE = re.compile(r"`([^`\n]+)`\s+L\d")  # a token followed by a line number
LINE_RUN = re.compile(r"(`[^`\n]+`|\btex)\s+(L\d+(?:-\d+)?(?:,\s*L\d+(?:-\d+)?)*)")  # source + its lines
LINE_NUMBER = re.compile(r"\bL\d+(?:-\d+)?(?=[),;])")  # a line number where a citation has one
ALIAS = re.compile(r"`([\w.]+)` =\s")  # the release's abbreviations, defined under "Line references"
RELEASE_PATHS = ("projects/", "tools/")
COMMITS = ("`SEU-zxj/CoIRL-AD` @ `73dd67b`", "`BraveGroup/LAW` @ `b2f6a78`")


def definition(path: Path, name: str) -> ast.AST | None:
    """The top-level def, class or assignment ``name`` of ``path`` (``Class.member``: the member
    in that class's body), or None."""
    head, _, member = name.partition(".")
    node = _defined_in(ast.parse(path.read_text()).body, head)
    if node is None or not member:
        return node
    return _defined_in(node.body, member) if isinstance(node, ast.ClassDef) else None


def _defined_in(body: list[ast.stmt], name: str) -> ast.AST | None:
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == name:
            return node
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == name for t in node.targets):
            return node
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id == name:
            return node
    return None


def missing_code(text: str) -> list[str]:
    """The ``path.py::name`` citations of ``text`` whose file or definition does not exist."""
    return [f"{p}::{n}" for p, n in CODE.findall(text) if not (REPO / p).is_file() or definition(REPO / p, n) is None]


def missing_keys(text: str) -> list[str]:
    """The ``configs/x.yaml: a.b`` citations of ``text`` naming a key that file does not set."""
    out = []
    for path, keys in CONFIG.findall(text):
        doc = yaml.safe_load((REPO / path).read_text()) if (REPO / path).is_file() else None
        for key in keys.split(", "):
            node = doc
            for part in key.split("."):
                node = node.get(part) if isinstance(node, dict) and part in node else KeyError
            if node is KeyError or doc is None:
                out.append(f"{path}: {key}")
    return out


def our_names() -> set[str]:
    """Every path of ours a citation could name, and each file's bare name (``terms.py``)."""
    files = [p for d in OUR_DIRS for p in (REPO / d).rglob("*") if p.is_file()]
    return {str(p.relative_to(REPO)) for p in files} | {p.name for p in files} | {"README.md", "pyproject.toml"}


def lines_of_ours(text: str) -> list[str]:
    """Citations of our code by line number: a token naming a file of ours, then ``L<digits>``."""
    ours = our_names()
    return [t for t in TOKEN_THEN_LINE.findall(text) if re.split(r"::|: ", t)[0] in ours]


def release_abbreviations(text: str) -> set[str]:
    """The abbreviations the paragraph "**Citations.**" defines (```WQD` = ...``)."""
    start = text.find("**Citations.**")
    return set(ALIAS.findall(text[start:text.find("\n\n", start)])) if start >= 0 else set()


def unattributed_lines(text: str) -> list[str]:
    """Line numbers that follow neither the paper (``tex``) nor a release file or abbreviation."""
    release = release_abbreviations(text)
    bad = []
    for n, line in enumerate(text.splitlines(), 1):
        covered: list[tuple[int, int]] = []
        for m in LINE_RUN.finditer(line):
            source = m.group(1).strip("`")
            if source == "tex" or source in release or source.startswith(RELEASE_PATHS):
                covered.append(m.span(2))
            else:
                bad.append(f"line {n}: {m.group(0)}")
        bad += [f"line {n}: {m.group(0)} (no source)" for m in LINE_NUMBER.finditer(line)
                if not any(a <= m.start() < b for a, b in covered)]
    return bad


def test_every_code_citation_names_a_definition():
    text = DOC.read_text()
    assert len(set(CODE.findall(text))) >= 60  # the document cites our code this way
    assert missing_code(text) == []


def test_every_config_citation_names_a_key_of_that_file():
    text = DOC.read_text()
    assert len(CONFIG.findall(text)) >= 20
    assert missing_keys(text) == []


def test_every_cited_path_of_ours_exists():
    paths = {p.rstrip(".") for p in PATH.findall(DOC.read_text())}
    assert len(paths) >= 30
    assert sorted(p for p in paths if not (REPO / p).exists()) == []


def test_no_citation_of_our_code_by_line_number():
    text = DOC.read_text()
    assert lines_of_ours(text) == []
    assert unattributed_lines(text) == []


def test_the_release_references_keep_their_commits_and_abbreviations():
    text = DOC.read_text()
    assert all(c in text for c in COMMITS)
    release = release_abbreviations(text)
    assert {"WQD", "CoIRL.py", "CLM", "RF", "CFG", "LWQD", "LCFG"} <= release
    assert not release & our_names()  # an abbreviation never shadows a file of ours
    assert len(LINE_RUN.findall(text)) >= 80  # the release's lines are still cited


def test_the_checks_see_what_they_guard():
    """The checkers on made-up text: each finds the one broken citation."""
    text = ("`coirl/objective.py::rl_objective`, `coirl/objective.py::no_such_function`, "
            "`coirl/module.py::CoIRLModule._step`, `coirl/module.py::CoIRLModule.no_such_method`, "
            "`coirl/rewards/terms.py::RewardConfig.map`")
    assert missing_code(text) == ["coirl/objective.py::no_such_function", "coirl/module.py::CoIRLModule.no_such_method"]
    assert missing_keys("`configs/coirl.yaml: model.reward.map, model.reward.nope`") == ["configs/coirl.yaml: model.reward.nope"]
    assert lines_of_ours("(`coirl/objective.py` L97-98; `terms.py` L62; `CFG` L45)") == ["coirl/objective.py", "terms.py"]
    assert unattributed_lines("**Citations.** `CFG` = x.\n\n(`CFG` L45, L50; tex L12) and (L86-93; x), `a.b` = 1, `a.b` L3"
                              ) == ["line 3: `a.b` L3", "line 3: L86-93 (no source)"]
