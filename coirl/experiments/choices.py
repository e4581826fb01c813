"""A plan's record of its choices: what was chosen, from what, and which worlds and splits were
read to choose it. The document states which choice read which world from this record only::

    choices:
      - chose: the stage-2 row combination (what helped in stage 1)
        rows: [combination]            # rows of the plan the choice made (optional)
        from: seeds 0-1 of the mechanism rows, while they ran
        read: [validation, test_world]  # keys of READS
        note: ...                      # optional
"""

from __future__ import annotations

from coirl.config import UserError

READS = {
    "train": "the training world's train split",
    "holdout": "the held-out train scenes the competition scores on",
    "validation": "the training world's validation split",
    "test": "the training world's test split",
    "test_world": "the test world",
}


def validate(path: str, plan: dict) -> None:
    """UserError naming the file and field for a malformed ``choices`` list."""
    choices = plan.get("choices")
    if choices is None:
        return
    if not isinstance(choices, list):
        raise UserError(f"{path}: choices: a list of {{chose, from, read}}")
    names = {r["name"] for r in plan["runs"]}
    for i, c in enumerate(choices):
        where = f"{path}: choices[{i}]"
        if not isinstance(c, dict) or not isinstance(c.get("chose"), str) or not isinstance(c.get("from"), str):
            raise UserError(f"{where}: needs `chose` and `from` (text)")
        read = c.get("read")
        if not isinstance(read, list) or not read or not set(read) <= set(READS):
            raise UserError(f"{where}: read {read!r}: a non-empty list of {', '.join(READS)}")
        if "test_world" in read and not plan.get("test_world"):
            raise UserError(f"{where}: reads test_world, but the plan has no test_world")
        unknown = [r for r in c.get("rows", []) if r not in names]
        if unknown:
            raise UserError(f"{where}: rows {unknown} are not runs of the plan")


def reading(plan: dict, what: str) -> list[dict]:
    """The plan's choices that read ``what`` (a key of :data:`READS`)."""
    return [c for c in plan.get("choices") or [] if what in c["read"]]


def chosen_rows(plan: dict, what: str) -> set[str]:
    """The rows made by a choice that read ``what``."""
    return {row for c in reading(plan, what) for row in c.get("rows", [])}


def statement(plan: dict, what: str) -> str:
    """What the record says of ``what``: the choices that read it, or that none of the recorded
    ones did, or that the plan records none."""
    if plan.get("choices") is None:
        return f"The plan records no choices (no `choices:`), so this document cannot say whether {READS[what]} was read for one."
    hits = reading(plan, what)
    n = len(plan["choices"])
    if not hits:
        return f"None of the plan's {n} recorded choices read {READS[what]}."
    which = "; ".join(c["chose"] + (f" (rows: {', '.join(c['rows'])})" if c.get("rows") else "") for c in hits)
    return f"{READS[what].capitalize()} was read for {len(hits)} of the plan's {n} recorded choices (Choices): {which}."


def section(doc: dict, ctx: dict) -> list[str]:
    """``## Choices``: every recorded choice and what it read."""
    plan = doc["plan"]
    if plan.get("choices") is None:
        return []
    lines = ["## Choices", "", "What was chosen while this plan ran, and what was read to choose it (the plan's `choices`).", ""]
    for c in plan["choices"]:
        rows = f" (rows: {', '.join(c['rows'])})" if c.get("rows") else ""
        reads = ", ".join(READS[r] for r in c["read"])
        lines.append(f"- {c['chose']}{rows}. From: {c['from']}. Read: {reads}." + (f" {c['note'].strip()}" if c.get("note") else ""))
    return [*lines, ""]
