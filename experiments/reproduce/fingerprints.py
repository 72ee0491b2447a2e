"""Which code and config made a run folder: the code fingerprint the runner leaves itself out of,
and the folder of a run (its own, or a sibling `<name>.N` where another code or config wrote
the first), matched on its done.json or started.json."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from experiments.reproduce.parsers import read_json
from experiments.reproduce.suite import DONE, STARTED, Experiment, Run, SuiteError


# What the code fingerprint leaves out: this package (the runner), whose commands are in the
# config hash, and whose report may change without changing a run.
RUNNER_FILES = tuple(f"experiments/reproduce/{p.name}"
                     for p in sorted(Path(__file__).parent.glob("*.py")))


@dataclasses.dataclass
class Located:
    folder: Path
    state: str  # "done" (skip), "resume" (interrupted: run again), "new"
    warnings: list[str]


def run_folders(base: Path):
    """`base`, then its siblings `<name>.2` to `<name>.999`: where a run of `base`'s name may
    be (a folder of other code or another config is kept, and the run goes to the next)."""
    yield base
    for n in range(2, 1000):
        yield base.with_name(f"{base.name}.{n}")


def locate(run: Run, runs_dir: Path, this_commit: str, this_code: str) -> Located:
    """The folder of `run`: its own, or the first sibling `<name>.N` not written by other code or
    another config. A record without a code fingerprint (written before there was one) is
    matched on its commit instead."""
    base = runs_dir / run.name
    warnings = []
    for folder in run_folders(base):
        for marker, state in ((DONE, "done"), (STARTED, "resume")):
            rec = read_json(folder / marker)
            if rec is None:
                continue
            want = {"config_hash": run.config_hash()}
            want |= {"code": this_code} if "code" in rec else {"commit": this_commit}
            got = {k: rec.get(k) for k in want}
            if got == want:
                return Located(folder, state, warnings)
            diff = ", ".join(f"{k} {got[k]} (here {want[k]})" for k in want if got[k] != want[k])
            warnings.append(f"warning: {folder / marker} is of another {diff}: kept; this run "
                            f"goes to a sibling folder")
            break
        else:
            return Located(folder, "new", warnings)
    raise RuntimeError(f"over 999 folders of {base}")


def code_of(rec: dict) -> str:
    """A done.json's code fingerprint, or its commit where it predates the fingerprint."""
    return f"code {rec['code']}" if rec.get("code") else f"commit {rec.get('commit')}"


def one_code(e: Experiment, arms: dict[str, tuple[Path, dict]]) -> None:
    """Refuses an experiment whose claims would compare arms run by different code: every run
    its findings read must have one code fingerprint (`provenance.code_version()`; the commit
    for a record of before it). Their configs are this suite's already (`_finished`)."""
    codes: dict[str, tuple[str, Path]] = {}
    for name, (folder, rec) in sorted(arms.items()):
        codes.setdefault(code_of(rec), (name, folder))
    if len(codes) > 1:
        (c1, (n1, f1)), (c2, (n2, f2)) = list(codes.items())[:2]
        raise SuiteError(f"--collect: {e.name}'s claims would compare arms run by different "
                         f"code: {n1} ({c1}, {f1}) and {n2} ({c2}, {f2}); rerun one part at the "
                         "other's code, or collect them into separate reports")
