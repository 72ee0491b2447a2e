"""One RESULTS.md from the runs finished in several suite folders (a suite run in parts at several
commits), running nothing."""

from __future__ import annotations

import datetime
import os
import re
from pathlib import Path
from typing import Sequence

from experiments.reproduce.fingerprints import one_code, run_folders
from experiments.reproduce.parsers import read_json
from experiments.reproduce.report import render_results
from experiments.reproduce.runner import devices_text
from experiments.reproduce.suite import DONE, Experiment, Run, SuiteError
from phinav_jax import provenance
from phinav_jax.data.r2r_format import atomic_write_bytes

SEED = re.compile(r"/seed(\d+)$")


def _finished(source: Path, run: Run) -> tuple[Path, dict] | None:
    """The folder of `source` holding `run` finished with this suite's command (its own or a
    sibling `<name>.N`; the one finished last where several are), and its done.json."""
    found = []
    for folder in run_folders(source / "runs" / run.name):
        if not folder.exists():
            break
        rec = read_json(folder / DONE)
        if rec and rec.get("config_hash") == run.config_hash():
            found.append((rec.get("finished", 0.0), folder, rec))
    if not found:
        return None
    _, folder, rec = max(found, key=lambda t: t[0])
    return folder, rec


def collect(full: list[Experiment], sources: Sequence[str | Path], out_dir: str | Path,
            log=print) -> dict:
    """Writes OUT/RESULTS.md from runs already finished in the suite folders `sources` (runs
    nothing). A suite run in parts at several commits leaves one folder per part; this puts
    them in one report. A run is read only where its done.json holds this suite's command
    (config hash); its commit and code may be any. For each experiment, each of its own runs is
    read from the first source (in the order given) that has it; a run it shares with another
    experiment (Table 5's TIAW-dagger row is Table 1's ETP-SS w/ Phi-Nav run) is read from the
    source of the experiment's own runs of the same seed where that source has it, so a table's
    rows of one seed come from one folder, else from the first source. Cross-experiment reads
    (the ETP-vs-CMA finding, the figures) take the first source's. RESULTS.md ends with where
    each experiment's runs came from (folder, commits). An experiment with findings whose runs
    were made by different code (fingerprint, else commit) is refused: its claims would compare
    arms of different code (`SuiteError`). Returns {run name: folder}."""
    out_dir = Path(out_dir)
    srcs = [Path(d) for d in sources]
    for d in srcs:
        if not (d / "runs").is_dir():
            raise SuiteError(f"--collect: {d} is not a suite folder (no {d / 'runs'})")
    runs = {r.name: r for e in full for r in e.runs}
    found = {name: [(i, *hit) for i, d in enumerate(srcs) if (hit := _finished(d, r))]
             for name, r in runs.items()}
    for name, r in runs.items():
        for d in srcs:
            rec = read_json(d / "runs" / name / DONE)
            if rec and not any(f == d / "runs" / name for _, f, _ in found[name]) and \
                    rec.get("config_hash") != r.config_hash():
                log(f"warning: {d / 'runs' / name / DONE} is of another config "
                    f"({rec.get('config_hash')}, this suite's {r.config_hash()}): not read")

    def parsed(name: str, folder: Path) -> dict | None:
        rec = runs[name].parse(folder) if runs[name].parse else None
        if rec and "png_path" in rec:  # a figure: its path relative to RESULTS.md
            rec = rec | {"png_path": os.path.relpath(rec["png_path"], out_dir)}
        return rec

    first = {name: hits[0] for name, hits in found.items() if hits}
    results = {name: parsed(name, f) for name, (_, f, _) in first.items()}
    per_experiment, picked, lines = {}, {}, []
    for e in full:
        if e.skipped:
            continue
        own = [r for r in e.runs if r.name.startswith(e.name + "/")]
        chosen = {r.name: first[r.name] for r in own if r.name in first}
        for r in e.runs:
            if r in own or not found[r.name]:
                continue
            seed = SEED.search(r.name)
            mates = {chosen[o.name][0] for o in own if o.name in chosen and seed
                     and SEED.search(o.name) and SEED.search(o.name)[1] == seed[1]}
            chosen[r.name] = next((h for h in found[r.name] if h[0] in mates), first[r.name])
        if e.findings:
            one_code(e, {n: (f, rec) for n, (_, f, rec) in chosen.items() if runs[n].parse})
        per_experiment[e.name] = results | {n: parsed(n, f) for n, (_, f, _) in chosen.items()}
        picked |= {n: f for n, (_, f, _) in chosen.items()}
        by_src: dict[int, set] = {}
        for _, (i, _, rec) in chosen.items():
            by_src.setdefault(i, set()).add(str(rec.get("commit")))
        where = "; ".join(f"`{srcs[i]}` (commit {', '.join(sorted(c))})"
                          for i, c in sorted(by_src.items())) or "none"
        devices = devices_text([rec for _, _, rec in chosen.values()]) or "-"
        lines.append(f"| {e.name} | {len(chosen)}/{len(e.runs)} | {where} | {devices} |")
    commit = provenance.commit()
    header = (f"Collected by commit {commit} on "
              f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC from the "
              f"runs finished in {len(srcs)} suite folders (`reproduce --collect`; no run was "
              "made): each was run with this suite's command, but the parts ran at different "
              "commits (Sources, at the end); the runs a table's claims compare share one "
              "code fingerprint (checked), so compare rows within a table.")
    tail = "\n".join(["## Sources", "", "| experiment | runs read | from (commit) | devices |",
                      "| --- | --- | --- | --- |", *lines])
    path = out_dir / "RESULTS.md"
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, render_results(full, results, header, per_experiment,
                                            tail).encode())
    log(f"wrote {path}")
    return picked
