"""The runner: each run of the selected experiments started, resumed or skipped in its folder
(a subprocess, with started.json and done.json), then OUT/RESULTS.md."""

from __future__ import annotations

import collections
import datetime
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

from experiments.reproduce.fingerprints import RUNNER_FILES, locate
from experiments.reproduce.parsers import read_json
from experiments.reproduce.report import render_results
from experiments.reproduce.suite import DONE, ROOT, STARTED, Experiment, Run, SuiteError
from phinav_jax import provenance
from phinav_jax.data.r2r_format import atomic_write_bytes, write_report


def device_name(workdir: Path) -> str:
    """The device the run used: the trainer's run.json where it wrote one, else the GPU that
    nvidia-smi names, else the CPU. (Not jax.devices(): the runner must not take the GPU.)"""
    rec = read_json(workdir / "run.json")
    if rec and rec.get("device"):
        return str(rec["device"])
    if shutil.which("nvidia-smi"):
        q = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                           capture_output=True, text=True)
        if q.returncode == 0 and q.stdout.strip():
            return q.stdout.strip().splitlines()[0]
    return f"cpu ({provenance.host_cpu()}, {os.cpu_count()} cores)"


def resolve_args(run: Run, folder: Path, folders: dict[str, Path]) -> list[str]:
    names = {"workdir": str(folder)}
    for key, ref in run.refs:
        if ref not in folders:
            raise SuiteError(f"run {run.name} needs {ref}, which is not in the selected suite "
                             f"(add its experiment to --only)")
        names[key] = str(folders[ref])
    out = []
    for a in run.args:  # plain replacement, not str.format: a `-c CODE` may hold braces
        for key, value in names.items():
            a = a.replace("{" + key + "}", value)
        out.append(a)
    return out


def _all_runs(experiments: list[Experiment], full: list[Experiment] | None) -> list[Run]:
    """The selected runs, preceded by the runs of other experiments that they reference."""
    selected = [r for e in experiments for r in e.runs]
    pool = {r.name: r for e in (full or experiments) for r in e.runs}
    needed: list[Run] = []
    seen: set[str] = set()

    def add(r: Run) -> None:
        if r.name in seen:
            return
        for _, ref in r.refs:
            if ref in pool:
                add(pool[ref])
        seen.add(r.name)
        needed.append(r)

    for r in selected:
        add(r)
    return needed


def run_suite(experiments: list[Experiment], out_dir: str | Path, *, dry_run: bool = False,
              full: list[Experiment] | None = None, log=print, header: str = "") -> dict:
    """Runs (or resumes, or skips) every run of `experiments`, then writes OUT/RESULTS.md.
    `full`: the whole suite, so that runs referenced from other experiments (the assets) are
    found, and so that RESULTS.md covers all of it: a suite run in parts (`--only=...` one call
    at a time) keeps the results of the parts finished before, read from the runs of this code
    and config already done in OUT, and shows what is not run yet. Returns {run name: record or
    None} of the selected runs."""
    out_dir = Path(out_dir)
    runs_dir = out_dir / "runs"
    this_commit, this_code = provenance.commit(), provenance.code_version(exclude=RUNNER_FILES)
    folders: dict[str, Path] = {}
    results: dict = {}
    failed = None
    for run in _all_runs(experiments, full):
        loc = locate(run, runs_dir, this_commit, this_code)
        folders[run.name] = loc.folder
        for w in loc.warnings:
            log(w)
        args = resolve_args(run, loc.folder, folders)
        # `python -m MODULE ...`; args that start with an option (`-c CODE`) are passed as they are
        cmd = [sys.executable, *([] if args[0].startswith("-") else ["-m"]), *args]
        shown = shlex.join(["python", *cmd[1:]])
        if dry_run:
            log(f"[{loc.state}] {run.name}: {shown}")
            continue
        if failed is None and loc.state != "done":
            log(f"[{'resume' if loc.state == 'resume' else 'run'}] {run.name}: {shown}")
            rc, wall = _execute(run, loc.folder, cmd, this_commit, this_code)
            if rc != 0:
                failed = f"{run.name} failed (exit {rc}); see {loc.folder / 'log.txt'}"
                log(f"error: {failed}; the runs after it are not started")
        elif loc.state == "done":
            log(f"[done] {run.name}: skipped ({loc.folder / DONE})")
        results[run.name] = run.parse(loc.folder) if run.parse else None
    if dry_run:
        for e in experiments:
            if e.skipped:
                log(f"[skipped] {e.name}: {e.skipped}")
    else:
        shown = dict(results)
        for e in full or ():  # earlier parts of the suite, finished in OUT
            for run in e.runs:
                if run.name not in shown and run.parse:
                    loc = locate(run, runs_dir, this_commit, this_code)
                    if loc.state == "done":
                        folders[run.name] = loc.folder
                        shown[run.name] = run.parse(loc.folder)
        done = [rec for n in shown if n in folders if (rec := read_json(folders[n] / DONE))]
        # the commits of the finished runs read, where other than this one (the same code)
        others = sorted({c for rec in done if (c := rec.get("commit")) and c != this_commit})
        header = header or (
            f"Written by commit {this_commit} (code {this_code}) on "
            f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC"
            + (f"; with runs of commits {', '.join(others)}, the same code" if others else "")
            + (f"; runs on {devices_text(done)}" if done else "")
            + (f"; {failed}" if failed else "") + ".")
        path = out_dir / "RESULTS.md"
        atomic_write_bytes(path, render_results(full or experiments, shown, header).encode())
        log(f"wrote {path}")
    if failed:
        raise RuntimeError(failed)
    return results


def devices_text(records: Sequence[dict]) -> str:
    """The devices of these done.json records, most runs first: 'H100 (5 runs), cpu (1 run)'."""
    counts = collections.Counter(str(rec.get("device") or "unknown device") for rec in records)
    return ", ".join(f"{d} ({k} run{'s' if k > 1 else ''})"
                     for d, k in sorted(counts.items(), key=lambda t: (-t[1], t[0])))


def _execute(run: Run, folder: Path, cmd: list[str], this_commit: str,
             this_code: str) -> tuple[int, float]:
    folder.mkdir(parents=True, exist_ok=True)
    rec = {"name": run.name, "command": shlex.join(cmd), "argv": cmd, "cwd": str(ROOT),
           "config_hash": run.config_hash(), "commit": this_commit, "code": this_code}
    if (folder / DONE).exists():  # a done.json of another run cannot be here (locate)
        raise RuntimeError(f"{folder / DONE} exists")
    write_report(folder / STARTED, rec | {"started": time.time()}, sort_keys=True)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))
    t0 = time.time()
    with open(folder / "log.txt", "a") as f:
        f.write(f"\n=== {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M:%S} UTC: "
                f"{rec['command']}\n")
        f.flush()
        rc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    wall = time.time() - t0
    if rc == 0:
        write_report(folder / DONE, rec | {"wall_s": wall, "device": device_name(folder),
                                           **provenance.host(), "finished": time.time()},
                     sort_keys=True)
    return rc, wall
