"""The reproduce suite's types: a Run (one command of an existing script, with the runs it
references) and an Experiment (the runs of one table or figure, and how its results render), and
the markers of a run's folder."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[2]
SUITES = ("paper",)
PRESETS = ("small", "r2r")
DONE, STARTED = "done.json", "started.json"


class SuiteError(ValueError):
    """A suite, preset or experiment name that does not exist."""


@dataclasses.dataclass(frozen=True)
class Run:
    """One command of an existing script. `args` follow `python -m` (or `python` where the first
    starts with "-", as `-c CODE` in the tests); in them `{workdir}` is this
    run's folder and `{NAME}` for NAME in `refs` the folder of the earlier run `refs[NAME]`."""
    name: str  # e.g. "table1/cma_d/seed0"; its folder is OUT/runs/<name>
    args: tuple[str, ...]
    refs: tuple[tuple[str, str], ...] = ()
    parse: Callable[[Path], dict] | None = None  # the run's result files -> a record

    def config_hash(self) -> str:
        # a path inside the checkout counts relative to it: the same run in another copy (the
        # device machine's) has the same hash
        args = [a.replace(str(ROOT), "{root}") for a in self.args]
        text = json.dumps({"args": args, "refs": self.refs})
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    runs: tuple[Run, ...] = ()
    # {run name: record or None} -> the Markdown table and the findings
    render: Callable[[dict], str] | None = None
    findings: Callable[[dict], list[str]] | None = None
    skipped: str = ""  # non-empty: not run, and why
