"""The fault-injection suite (issue 39): kills, SIGTERMs, damaged checkpoints, full and read-only
disks and mutated datasets, each checked against an uninterrupted run; its table is
docs/reliability.md.

  python -m experiments.fault_injection --data_dir=D --out_dir=O --trials=20 \
      --variants=dagger,dagger_phinav,ss,ss_phinav,reproduce

Per variant (CMA DAgger and scheduled sampling, each with and without Phi-Nav's narrator cycle,
and `reproduce` over a two-run suite) one uninterrupted reference run, then `--trials` kill trials:
`experiments.train` (or `experiments.reproduce`'s runner) as a subprocess in its own process group,
SIGKILLed at a seeded uniform moment between its start and the reference's wall time, killed again
with probability 0.3, then resumed to the end. A trial passes where the final checkpoint's leaves
(parameters, optimizer state, buffers, counters) are bit-identical to the reference's
(`np.array_equal` leaf by leaf) and metrics.jsonl and hindsight.jsonl hold the reference's records,
none lost or doubled (matched on their step keys, wall-clock fields left out). Then SIGTERM trials
(exit status 143 after a checkpoint, then an identical resume), a truncated and a corrupt latest
checkpoint (a one-line warning, the step before restored, an identical end), a full disk (a tmpfs
filled to its size) and a read-only workdir (a tmpfs remounted read-only): a one-line `error:`,
no traceback, the earlier checkpoints intact. `--mutations` datasets made from `--data_dir` by
code (missing fields, wrong types, NaN positions, starts inside walls, unreachable goals, unknown
scenes, empty instructions, duplicate ids, ...) must each give a `DatasetError` naming the file.

Writes O/trials.json (every trial) and O/reliability_table.md. Trials run round-robin over the
variants, and the JSON is rewritten after each, so a cut-short run reports what it finished.
"""

from __future__ import annotations

import copy
import dataclasses
import errno
import gzip
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PREEMPTED = 143  # loops.PREEMPTED_EXIT (not imported: this module starts no JAX)
# Wall-clock fields of metrics.jsonl (the trainers' `*_s` keys: collect_s, host_s, update_s, ...):
# they differ between any two runs, so the record comparison leaves them out.
TIME_KEYS = ("seconds",)


def is_time_key(key: str) -> bool:
    return key in TIME_KEYS or key.endswith("_s")

# Each variant: the train config and its overrides (the tiny sizes; no evaluation).
COMMON = ("--config.trainer.progress_bar=False", "--config.eval.splits=()")
NARRATOR = ("--config.phinav.speaker=narrator", "--config.phinav.scorer=none",
            "--config.phinav.lambda_mode=fixed", "--config.phinav.fixed_lambda=0.5")
SS = ("--config.trainer.updates=4", "--config.trainer.log_every=1")
VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "dagger": ("cma_dagger.py:tiny", ()),
    "dagger_phinav": ("cma_dagger_phinav.py:tiny", NARRATOR),
    "ss": ("cma_scheduled_sampling.py:tiny", SS),
    "ss_phinav": ("cma_scheduled_sampling_phinav.py:tiny", SS + NARRATOR),
}
REPRODUCE = "reproduce"


class FaultError(RuntimeError):
    """The suite itself cannot go on (a reference run failed)."""


# --- runs ----------------------------------------------------------------------------------------

def train_cmd(variant: str, data_dir: Path, workdir: Path) -> list[str]:
    """The `experiments.train` command of a variant."""
    config, extra = VARIANTS[variant]
    return [sys.executable, "-m", "experiments.train",
            f"--config={ROOT / 'experiments' / 'configs' / config}", f"--workdir={workdir}",
            f"--config.data_dir={data_dir}", *COMMON, *extra]


def reproduce_cmd(data_dir: Path, out: Path) -> list[str]:
    """This script as `experiments.reproduce`'s runner of a two-run suite (see `_reproduce`)."""
    return [sys.executable, "-m", "experiments.fault_injection", "--reproduce_child",
            f"--data_dir={data_dir}", f"--out_dir={out}"]


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])))
    env.setdefault("JAX_COMPILATION_CACHE_DIR", "/work/jaxcache")
    return env


@dataclasses.dataclass
class Proc:
    rc: int | None
    wall_s: float
    signalled: bool  # the signal was sent while it ran
    log: str


def run_proc(cmd: list[str], log: Path, after: float | None = None, sig: int = signal.SIGKILL,
             when: Callable[[], bool] | None = None, timeout: float = 3600.0) -> Proc:
    """Runs `cmd` in its own process group; `after` s from its start (after `when()` first holds,
    where given) sends `sig` to the group (SIGKILL) or the process (others). Waits for the end."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n=== {' '.join(cmd)}\n")
        f.flush()
        t0 = time.time()
        p = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=f, stderr=subprocess.STDOUT,
                             start_new_session=True)
        signalled = False
        if after is not None:
            start = t0
            while when is not None and p.poll() is None and not when():
                time.sleep(0.05)
                start = time.time()
            while p.poll() is None and time.time() - start < after:
                time.sleep(0.02)
            if p.poll() is None:  # to the whole group, as a scheduler or a terminal sends it
                signalled = True
                os.killpg(p.pid, sig)
        try:
            rc = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            rc = p.wait()
        if signalled:
            _wait_group(p.pid)  # reproduce's train run may outlive the runner
    return Proc(rc, time.time() - t0, signalled, log.read_text())


def _wait_group(pgid: int, timeout: float = 600.0) -> None:
    """Waits until no process of group `pgid` is left (SIGKILLs what is left after `timeout`)."""
    t0 = time.time()
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        if time.time() - t0 > timeout:
            os.killpg(pgid, signal.SIGKILL)
        time.sleep(0.1)


# --- what a run left -----------------------------------------------------------------------------

def checkpoint_steps(workdir: Path) -> list[int]:
    d = workdir / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


def load_leaves(workdir: Path, step: int | None = None) -> tuple[int, dict[str, np.ndarray]]:
    """(step, {leaf path: array}) of a checkpoint of `workdir` (the latest by default), read
    back by orbax without a template."""
    import jax
    import orbax.checkpoint as ocp

    steps = checkpoint_steps(workdir)
    if not steps:
        raise FaultError(f"{workdir}/checkpoints holds no checkpoint")
    step = steps[-1] if step is None else step
    tree = ocp.PyTreeCheckpointer().restore(workdir / "checkpoints" / str(step) / "default")
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return step, {jax.tree_util.keystr(k): np.asarray(v) for k, v in flat}


def compare_leaves(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> list[str]:
    """The leaves that differ (names, shapes or bytes; NaN equal to NaN)."""
    bad = sorted(set(a) ^ set(b))
    for k in sorted(set(a) & set(b)):
        x, y = a[k], b[k]
        if x.shape != y.shape or x.dtype != y.dtype or not np.array_equal(
                x, y, equal_nan=x.dtype.kind in "fc"):
            bad.append(k)
    return bad


def read_records(path: Path) -> list[dict]:
    """A jsonl file's records (an absent file: none)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def record_key(rec: dict) -> tuple:
    """A record's step keys: DAgger's (iteration, epoch), scheduled sampling's update,
    hindsight.jsonl's (seed, step, episode_index)."""
    if "episode_index" in rec:
        return ("hindsight", rec.get("seed"), tuple(rec.get("step", ())), rec["episode_index"])
    return tuple((k, rec[k]) for k in ("iteration", "epoch", "update") if k in rec)


def _strip(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if not is_time_key(k)}


def compare_records(ref: list[dict], got: list[dict]) -> dict:
    """{lost, duplicated, differing}: record counts against the reference, by step key."""
    rk, gk = Counter(map(record_key, ref)), Counter(map(record_key, got))
    ref_by = {record_key(r): _strip(r) for r in ref}
    differing = sum(1 for r in got if record_key(r) in ref_by
                    and json.dumps(_strip(r), sort_keys=True)
                    != json.dumps(ref_by[record_key(r)], sort_keys=True))
    return {"lost": sum((rk - gk).values()), "duplicated": sum((gk - rk).values()),
            "differing": differing}


def compare_run(ref: Path, got: Path) -> dict:
    """Leaves of the final checkpoints and the jsonl records of `got` against `ref`."""
    out: dict[str, Any] = {}
    try:
        rs, rl = load_leaves(ref)
        gs, gl = load_leaves(got)
        out.update(step=gs, ref_step=rs, leaves=len(rl), differing_leaves=compare_leaves(rl, gl))
    except Exception as e:  # a run that left no readable checkpoint
        out.update(step=None, differing_leaves=[f"unreadable: {type(e).__name__}: {e}"])
    for name in ("metrics.jsonl", "hindsight.jsonl"):
        out[name] = compare_records(read_records(ref / name), read_records(got / name))
    out["identical"] = (out.get("step") == out.get("ref_step") and not out["differing_leaves"]
                        and all(out[n] == {"lost": 0, "duplicated": 0, "differing": 0}
                                for n in ("metrics.jsonl", "hindsight.jsonl")))
    return out


def error_line(text: str) -> tuple[str | None, bool]:
    """(the first `error: ` line, whether the log holds a traceback)."""
    err = next((ln for ln in text.splitlines() if ln.startswith("error: ")), None)
    return err, "Traceback (most recent call last)" in text


# --- the trials ----------------------------------------------------------------------------------

class Suite:
    """The reference runs and the trials of one `--out_dir`; `results` is trials.json."""

    def __init__(self, data_dir: Path, out_dir: Path, seed: int = 0, log=print):
        self.data_dir, self.out, self.log = data_dir.resolve(), out_dir.resolve(), log
        self.seed = seed
        self.refs: dict[str, tuple[Path, float]] = {}
        self.results: list[dict] = []
        self.datasets: list[dict] = []
        self.lock = threading.Lock()
        self.out.mkdir(parents=True, exist_ok=True)

    def rng(self, fault: str, variant: str, trial: int) -> np.random.Generator:
        """The moments of one trial: a pure function of (seed, fault, variant, trial)."""
        tag = [ord(c) for c in f"{fault}/{variant}"]
        return np.random.default_rng([self.seed, trial, *tag])

    def _cmd(self, variant: str, folder: Path) -> list[str]:
        if variant == REPRODUCE:
            return reproduce_cmd(self.data_dir, folder)
        return train_cmd(variant, self.data_dir, folder)

    def workdir(self, variant: str, folder: Path) -> Path:
        """Where the training run's checkpoints are (reproduce: its train run's folder)."""
        return folder / "runs" / "train" if variant == REPRODUCE else folder

    def _fresh(self, folder: Path) -> Path:
        if folder.exists():  # a trial folder of an earlier call of this script
            shutil.rmtree(folder)
        return folder

    def reference(self, variant: str) -> tuple[Path, float]:
        """The uninterrupted run of `variant` (made once, kept in OUT/<variant>/reference)."""
        if variant not in self.refs:
            folder = self.out / variant / "reference"
            meta = folder.parent / "reference.json"
            if not (meta.exists() and (json.loads(meta.read_text()).get("rc") == 0)):
                self._fresh(folder)
                p = run_proc(self._cmd(variant, folder), folder.parent / "reference.log")
                meta.write_text(json.dumps({"rc": p.rc, "wall_s": p.wall_s}))
                if p.rc != 0:
                    raise FaultError(f"the reference run of {variant} failed (exit {p.rc}); see "
                                     f"{folder.parent / 'reference.log'}")
                self.log(f"{variant}: reference in {p.wall_s:.1f} s")
            self.refs[variant] = (folder, json.loads(meta.read_text())["wall_s"])
        return self.refs[variant]

    def _record(self, rec: dict) -> dict:
        with self.lock:
            self.results.append(rec)
            self.write()
        self.log(f"{rec['fault']} {rec['variant']} #{rec['trial']}: {rec['outcome']}")
        return rec

    def write(self) -> None:
        """trials.json and reliability_table.md, as far as the trials have come."""
        (self.out / "trials.json").write_text(json.dumps(
            {"trials": self.results, "datasets": self.datasets}, indent=1) + "\n")
        (self.out / "reliability_table.md").write_text(
            table(self.results, self.datasets) + "\n" + dataset_table(self.datasets))

    def _finish(self, variant: str, folder: Path, log: Path) -> Proc:
        return run_proc(self._cmd(variant, folder), log)

    def _check(self, variant: str, folder: Path) -> dict:
        ref, _ = self.reference(variant)
        cmp = compare_run(self.workdir(variant, ref), self.workdir(variant, folder))
        if variant == REPRODUCE:
            for name in ("train", "check"):
                cmp[f"{name}_done"] = (folder / "runs" / name / "done.json").exists()
            got = read_records(folder / "runs" / "check" / "result.jsonl")
            want = read_records(ref / "runs" / "check" / "result.jsonl")
            cmp["check_result_equal"] = got == want
            cmp["identical"] = cmp["identical"] and cmp["train_done"] and cmp["check_done"] \
                and cmp["check_result_equal"]
        return cmp

    def kill_trial(self, variant: str, trial: int) -> dict:
        """SIGKILL at a uniform moment of (0, reference wall), again with probability 0.3,
        then a resume to the end, compared with the reference."""
        _, wall = self.reference(variant)
        folder = self._fresh(self.out / variant / f"kill_{trial:03d}")
        log = folder.parent / f"kill_{trial:03d}.log"
        log.unlink(missing_ok=True)
        kills, rng = [], self.rng("kill", variant, trial)
        for k in range(2):
            if k == 1 and rng.uniform() >= 0.3:
                break
            at = float(rng.uniform(0, wall))
            p = run_proc(self._cmd(variant, folder), log, after=at)
            kills.append({"at_s": round(at, 2), "killed": p.signalled, "rc": p.rc,
                          "steps_then": checkpoint_steps(self.workdir(variant, folder))})
        p = self._finish(variant, folder, log)
        cmp = self._check(variant, folder) if p.rc == 0 else {"identical": False}
        outcome = ("resumed identical" if p.rc == 0 and cmp["identical"]
                   else f"MISMATCH (exit {p.rc})")
        return self._record({"fault": "kill -9", "variant": variant, "trial": trial,
                             "kills": kills, "final_rc": p.rc, "compare": cmp,
                             "outcome": outcome})

    def sigterm_trial(self, variant: str, trial: int) -> dict:
        """SIGTERM a uniform moment (0, wall / 4) after the first checkpoint appears: exit 143
        after a checkpoint (or 0 where it finished first), then an identical resume."""
        _, wall = self.reference(variant)
        folder = self._fresh(self.out / variant / f"sigterm_{trial:03d}")
        log = folder.parent / f"sigterm_{trial:03d}.log"
        log.unlink(missing_ok=True)
        at = float(self.rng("sigterm", variant, trial).uniform(0, wall / 4))
        wd = self.workdir(variant, folder)
        p = run_proc(self._cmd(variant, folder), log, after=at, sig=signal.SIGTERM,
                     when=lambda: bool(checkpoint_steps(wd)))
        text = p.log
        if variant == REPRODUCE:  # the runner dies of the signal; its train run checkpoints
            child = folder / "runs" / "train" / "log.txt"
            text += child.read_text() if child.exists() else ""
        stopped = "SIGTERM: stopped after checkpoint" in text
        # -15: the signal came outside the training loop (start-up, or after the last
        # checkpoint), where the default action ends the process; the resume then shows that
        # nothing was lost
        clean = p.rc in (0, -signal.SIGTERM) or (stopped and (p.rc == PREEMPTED
                                                              or variant == REPRODUCE))
        err, tb = error_line(text)
        steps = checkpoint_steps(wd)
        q = self._finish(variant, folder, log)
        cmp = self._check(variant, folder) if q.rc == 0 else {"identical": False}
        ok = clean and not tb and q.rc == 0 and cmp["identical"]
        return self._record({"fault": "SIGTERM", "variant": variant, "trial": trial,
                             "at_s_after_first_checkpoint": round(at, 2), "rc": p.rc,
                             "signalled": p.signalled, "steps_then": steps, "traceback": tb,
                             "final_rc": q.rc, "compare": cmp,
                             "outcome": (("checkpointed, exit 143" if stopped else
                                          "outside the loop, exit -15" if p.rc else
                                          "finished before the signal")
                                         + "; resumed identical")
                             if ok else f"FAILED (exit {p.rc}, resume {q.rc})"})

    def damaged_trial(self, variant: str, trial: int, how: str) -> dict:
        """The reference's folder copied, its latest checkpoint truncated or corrupted
        (`how`), then the run again: a warning, the step before restored, an identical end."""
        ref, _ = self.reference(variant)
        folder = self._fresh(self.out / variant / f"{how}_{trial:03d}")
        shutil.copytree(ref, folder)
        wd = self.workdir(variant, folder)
        if variant == REPRODUCE:  # so that the suite runs both runs again
            (folder / "runs" / "train" / "done.json").unlink()
            (folder / "runs" / "check" / "done.json").unlink()
            (folder / "runs" / "check" / "result.jsonl").unlink()  # the copy's, made again
        last = checkpoint_steps(wd)[-1]
        files = sorted((p for p in (wd / "checkpoints" / str(last)).rglob("*")
                        if p.is_file() and p.name != "phinav_sha256.txt"),
                       key=lambda p: p.stat().st_size)
        if how == "truncated":  # every data file of the step cut to half
            for f in files:
                if f.stat().st_size > 64 and "ocdbt" in str(f.relative_to(wd)) or "/d/" in str(f):
                    data = f.read_bytes()
                    f.write_bytes(data[: len(data) // 2])
        else:  # bytes flipped in the middle of the largest data file
            target = [f for f in files if "/d/" in str(f)][-1] if any(
                "/d/" in str(f) for f in files) else files[-1]
            data = bytearray(target.read_bytes())
            mid = len(data) // 2
            for i in range(mid, min(mid + 64, len(data))):
                data[i] ^= 0xFF
            target.write_bytes(bytes(data))
        log = folder.parent / f"{how}_{trial:03d}.log"
        log.unlink(missing_ok=True)
        p = self._finish(variant, folder, log)
        text = p.log
        if variant == REPRODUCE:  # the train run's output is in its own log.txt
            text += (folder / "runs" / "train" / "log.txt").read_text()
        warned = [ln for ln in text.splitlines() if ln.startswith("warning: checkpoint")]
        cmp = self._check(variant, folder) if p.rc == 0 else {"identical": False}
        ok = p.rc == 0 and len(warned) == 1 and cmp["identical"]
        return self._record({"fault": f"{how} latest checkpoint", "variant": variant,
                             "trial": trial, "step": last, "rc": p.rc, "warning": warned,
                             "compare": cmp,
                             "outcome": "warned, fell back, resumed identical" if ok
                             else f"FAILED (exit {p.rc}, {len(warned)} warnings)"})

    def disk_trial(self, variant: str, how: str) -> dict:
        """A copy of the reference with its last checkpoint left out, on a tmpfs that is full
        (`how` "full": filled to its size) or read-only ("read-only": remounted so): the
        resume must fail with one `error:` line, no traceback, the earlier checkpoints as they
        were; then (full) with the space freed, it must end identical."""
        ref, _ = self.reference(variant)
        base = self._fresh(self.out / variant / f"disk_{how}")
        mnt = base / "mnt"
        mnt.mkdir(parents=True)
        size_mb = 16
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(mnt)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            return self._record({"fault": f"{how} disk", "variant": variant, "trial": 0,
                                 "outcome": f"NOT RUN (mount: {r.stderr.strip()})"})
        try:
            folder = mnt / "run"
            shutil.copytree(ref, folder)
            wd = self.workdir(variant, folder)
            if variant == REPRODUCE:
                (folder / "runs" / "train" / "done.json").unlink()
                (folder / "runs" / "check" / "done.json").unlink()
            steps = checkpoint_steps(wd)
            shutil.move(str(wd / "checkpoints" / str(steps[-1])), str(base / "set_aside"))
            kept = {s: load_leaves(wd, s)[1] for s in steps[:-1]}
            if how == "full":  # the filler leaves 64 KiB: less than a checkpoint
                filler = mnt / "filler"
                with open(filler, "wb") as f:
                    try:
                        while True:
                            f.write(b"\0" * (1 << 16))
                            f.flush()
                    except OSError as e:
                        if e.errno != errno.ENOSPC:
                            raise
                os.truncate(filler, max(0, filler.stat().st_size - (1 << 16)))
            else:
                subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
            log = base / "run.log"
            p = run_proc(self._cmd(variant, folder), log)
            err, tb = error_line(p.log)
            if variant == REPRODUCE:  # the runner prints the train run's exit; its log has it
                child = folder / "runs" / "train" / "log.txt"
                if child.exists():
                    err2, tb2 = error_line(child.read_text())
                    err, tb = err2 or err, tb or tb2
            intact = all(not compare_leaves(kept[s], load_leaves(wd, s)[1]) for s in kept)
            rec = {"fault": f"{how} disk", "variant": variant, "trial": 0, "rc": p.rc,
                   "error": err, "traceback": tb, "earlier_checkpoints_intact": intact,
                   "kept_steps": list(kept)}
            ok = p.rc not in (0, None) and err is not None and not tb and intact
            if how == "full" and ok:
                (mnt / "filler").unlink()
                q = run_proc(self._cmd(variant, folder), log)
                rec["after_freeing"] = self._check(variant, folder) if q.rc == 0 else {
                    "identical": False, "rc": q.rc}
                ok = ok and rec["after_freeing"]["identical"]
            rec["outcome"] = ("clear error, earlier checkpoints kept"
                              + ("; resumed identical once freed" if how == "full" else "")
                              if ok else "FAILED")
            return self._record(rec)
        finally:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


# --- reproduce's tiny suite ----------------------------------------------------------------------

CHECK_CODE = (
    "import json,sys,pathlib;w=pathlib.Path(sys.argv[1]);t=pathlib.Path(sys.argv[2]);"
    "s=max(int(p.name) for p in (t/'checkpoints').iterdir() if p.name.isdigit());"
    "d=(t/'checkpoints'/str(s)/'phinav_sha256.txt').read_text().strip();"
    "w.mkdir(parents=True,exist_ok=True);"
    "open(w/'result.jsonl','a').write(json.dumps({'step':s,'sha256':d})+'\\n')")


def reproduce_suite(data_dir: Path):
    """Two runs for `experiments.reproduce`'s runner: the tiny DAgger training and a check that
    reads its final checkpoint's digest (a run that refers to another)."""
    from experiments.reproduce.suite import Experiment, Run

    train = Run("train", tuple(train_cmd("dagger", data_dir, Path("{workdir}"))[2:]))
    check = Run("check", ("-c", CHECK_CODE, "{workdir}", "{train}"), refs=(("train", "train"),))
    return [Experiment("faults", "Fault injection", (train, check), lambda r: "", lambda r: [])]


def _reproduce(data_dir: Path, out: Path) -> None:
    from experiments.reproduce.runner import run_suite

    try:
        run_suite(reproduce_suite(data_dir), out)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


# --- mutated datasets ----------------------------------------------------------------------------

def split_file(data_dir: Path, split: str, gt: bool = False) -> Path:
    """The episodes (or ground-truth) file of `split` in `data_dir`'s layout
    (`r2r_format.split_files`: VLN-CE's `{split}/{split}.json.gz`, or version 1's flat one)."""
    from phinav_jax.data import r2r_format

    return r2r_format.split_files(data_dir, split)[1 if gt else 0]


def _navigable(data_dir: Path, scene_id: str):
    from phinav_jax.data.dataset import load_house

    return load_house(data_dir, scene_id).grid


def _cell_world(grid, r: int, c: int) -> list[float]:
    """The world (x, y) of cell (r, c)'s centre."""
    return [float(v) for v in grid.cell_to_world(np.array([r, c]))]


def mutations(data_dir: Path) -> list[tuple[str, Callable[[dict, dict, Path], None]]]:
    """(name, mutate(episodes blob, gt blob, dataset copy)) for each mutation of one dataset: the
    train split's first episode (or its files) made bad in one way each."""
    from phinav_jax.scenes.occupancy import largest_component

    eps = json.loads(gzip.decompress(split_file(data_dir, "train").read_bytes()))["episodes"]
    grid = _navigable(data_dir, eps[0]["scene_id"])
    wall = np.argwhere(~grid.navigable)
    free = grid.navigable & ~largest_component(grid.navigable)
    pocket = np.argwhere(free)
    out: list[tuple[str, Callable]] = []

    def ep0(f):
        return lambda b, g, d: f(b["episodes"][0])

    for field in ("episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation",
                  "goals", "instruction", "reference_path", "info"):
        out.append((f"missing {field}", ep0(lambda e, k=field: e.pop(k))))
    sets = {
        "scene_id is a number": ("scene_id", 7),
        "scene_id empty": ("scene_id", ""),
        "unknown scene": ("scene_id", "scenes/no_such_house.xml"),
        "scene outside the dataset": ("scene_id", "../../etc/hostname"),
        "start_position a string": ("start_position", "0,0,0"),
        "start_position 2 numbers": ("start_position", [1.0, 2.0]),
        "start_position holds a bool": ("start_position", [True, 0.0, 0.0]),
        "start_rotation 3 numbers": ("start_rotation", [0.0, 0.0, 1.0]),
        "start_rotation all zero": ("start_rotation", [0.0, 0.0, 0.0, 0.0]),
        "goals empty": ("goals", []),
        "goals an object": ("goals", {"position": [0, 0, 0], "radius": 3.0}),
        "instruction a string": ("instruction", "go to the kitchen"),
        "reference_path empty": ("reference_path", []),
        "info not an object": ("info", 3),
        "episode_id a list": ("episode_id", [1]),
        "episode_id null": ("episode_id", None),
    }
    for name, (k, v) in sets.items():
        out.append((name, ep0(lambda e, k=k, v=v: e.__setitem__(k, copy.deepcopy(v)))))
    nan, inf = float("nan"), float("inf")

    def setter(path: tuple, v):
        def f(e):
            obj = e
            for p in path[:-1]:
                obj = obj[p]
            obj[path[-1]] = v
        return ep0(f)

    more = {
        "NaN start x": (("start_position", 0), nan),
        "inf start y": (("start_position", 2), inf),
        "NaN start rotation": (("start_rotation", 3), nan),
        "NaN goal": (("goals", 0, "position", 0), nan),
        "goal position missing": (("goals", 0, "position"), None),
        "goal radius a string": (("goals", 0, "radius"), "3"),
        "NaN goal radius": (("goals", 0, "radius"), nan),
        "negative goal radius": (("goals", 0, "radius"), -1.0),
        "NaN reference point": (("reference_path", 0, 1), nan),
        "reference point 2 numbers": (("reference_path", 0), [0.0, 0.0]),
        "instruction_text null": (("instruction", "instruction_text"), None),
        "empty instruction": (("instruction", "instruction_text"), ""),
        "blank instruction": (("instruction", "instruction_text"), "   "),
        "no instruction tokens": (("instruction", "instruction_tokens"), []),
        "instruction_tokens a string": (("instruction", "instruction_tokens"), "1 2 3"),
        "instruction token a string": (("instruction", "instruction_tokens", 0), "go"),
        "instruction token a float": (("instruction", "instruction_tokens", 0), 1.5),
        "negative instruction token": (("instruction", "instruction_tokens", 0), -3),
        "instruction token past the vocabulary": (("instruction", "instruction_tokens", 0),
                                                  10 ** 6),
        "geodesic_distance a string": (("info", "geodesic_distance"), "4.2"),
        "NaN geodesic_distance": (("info", "geodesic_distance"), nan),
        "negative geodesic_distance": (("info", "geodesic_distance"), -2.0),
        "start outside the house": (("start_position", 0), 1e6),
    }
    for name, (path, v) in more.items():
        out.append((name, setter(path, v)))
    if len(wall):
        r, c = wall[len(wall) // 2]
        xy = _cell_world(grid, int(r), int(c))
        out.append(("start inside a wall", ep0(lambda e, xy=xy: e["start_position"].__setitem__(
            slice(0, 2), xy))))
        out.append(("goal inside a wall", ep0(lambda e, xy=xy: e["goals"][0]["position"]
                                              .__setitem__(slice(0, 2), xy))))
    if len(pocket):
        r, c = pocket[0]
        xy = _cell_world(grid, int(r), int(c))
        out.append(("unreachable goal (a closed-off pocket)", ep0(
            lambda e, xy=xy: e["goals"][0]["position"].__setitem__(slice(0, 2), xy))))

    def dup_id(b, g, d):
        b["episodes"][1]["episode_id"] = b["episodes"][0]["episode_id"]

    def dup_episode(b, g, d):
        b["episodes"].append(copy.deepcopy(b["episodes"][0]))

    def dup_id_as_str(b, g, d):
        b["episodes"][1]["episode_id"] = str(b["episodes"][0]["episode_id"])

    out += [("duplicate episode_id", dup_id), ("duplicate episode", dup_episode),
            ("duplicate episode_id, one a string", dup_id_as_str)]
    whole = {
        "episodes not a list": lambda b, g, d: b.__setitem__("episodes", {}),
        "no episodes": lambda b, g, d: b.__setitem__("episodes", []),
        "episode not an object": lambda b, g, d: b["episodes"].__setitem__(0, [1, 2]),
        "missing instruction_vocab": lambda b, g, d: b.pop("instruction_vocab"),
        "instruction_vocab a number": lambda b, g, d: b.__setitem__("instruction_vocab", 5),
        "ground truth without the episode": lambda b, g, d: g.pop(
            str(b["episodes"][0]["episode_id"])),
        "ground-truth action 9": lambda b, g, d: g[str(b["episodes"][0]["episode_id"])][
            "actions"].__setitem__(0, 9),
        "ground-truth locations a number": lambda b, g, d: g[str(b["episodes"][0]["episode_id"])]
        .__setitem__("locations", 3),
        "ground-truth location 2 numbers": lambda b, g, d: g[str(b["episodes"][0]["episode_id"])][
            "locations"].__setitem__(0, [0.0, 0.0]),
        "NaN ground-truth location": lambda b, g, d: g[str(b["episodes"][0]["episode_id"])][
            "locations"][0].__setitem__(0, nan),
        "ground truth not an object": lambda b, g, d: (g.clear(), g.__setitem__("_list", None)),
    }
    out += list(whole.items())

    def files(kind):
        def f(b, g, d):
            path = split_file(d, "train")
            scene = d / json.loads(gzip.decompress(path.read_bytes()))["episodes"][0]["scene_id"]
            if kind == "truncated gzip":
                data = path.read_bytes()
                path.write_bytes(data[: len(data) // 2])
            elif kind == "not gzip":
                path.write_bytes(b"{\"episodes\": []}")
            elif kind == "malformed JSON":
                path.write_bytes(gzip.compress(b"{\"episodes\": [1, 2,"))
            elif kind == "missing manifest":
                (d / "dataset.json").unlink()
            elif kind == "malformed manifest":
                (d / "dataset.json").write_text("{\"preset\": ")
            elif kind == "missing scene grids":
                scene.with_suffix(".npz").unlink()
            elif kind == "corrupt scene grids":
                scene.with_suffix(".npz").write_bytes(b"PK\x03\x04broken")
            elif kind == "malformed scene metadata":
                scene.with_suffix(".json").write_text("{")
            elif kind == "missing ground-truth file":
                split_file(d, "train", gt=True).unlink()
        return f

    for kind in ("truncated gzip", "not gzip", "malformed JSON", "missing manifest",
                 "malformed manifest", "missing scene grids", "corrupt scene grids",
                 "malformed scene metadata", "missing ground-truth file"):
        out.append((kind, files(kind)))
    return out


FILE_MUTATIONS = ("truncated gzip", "not gzip", "malformed JSON", "missing manifest",
                  "malformed manifest", "missing scene grids", "corrupt scene grids",
                  "malformed scene metadata", "missing ground-truth file")


def mutate_and_load(data_dir: Path, dest: Path, name: str, mutate: Callable) -> dict:
    """Copies the dataset to `dest`, applies `mutate`, loads its train split: the outcome."""
    from phinav_jax.data.dataset import load_split
    from phinav_jax.data.r2r_format import DatasetError

    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(data_dir, dest)
    ep_path, gt_path = split_file(dest, "train"), split_file(dest, "train", gt=True)
    if name not in FILE_MUTATIONS:
        blob = json.loads(gzip.decompress(ep_path.read_bytes()))
        gt = json.loads(gzip.decompress(gt_path.read_bytes()))
        mutate(blob, gt, dest)
        ep_path.write_bytes(gzip.compress(json.dumps(blob).encode()))
        gt_path.write_bytes(gzip.compress(json.dumps(gt).encode()))
    else:
        mutate(None, None, dest)
    try:
        split = load_split(dest, "train")
    except DatasetError as e:
        msg = str(e)
        named = str(dest) in msg
        return {"mutation": name, "outcome": "named error" if named else "UNNAMED error",
                "message": msg.replace(str(dest), "D")}
    except Exception as e:  # a crash: what the suite is for
        return {"mutation": name, "outcome": f"CRASH ({type(e).__name__})",
                "message": f"{type(e).__name__}: {e}"[:300]}
    skipped = getattr(split, "skipped", None)
    if skipped:
        return {"mutation": name, "outcome": "counted skip", "message": str(skipped)}
    return {"mutation": name, "outcome": "ACCEPTED", "message": f"loaded {len(split)} episodes"}


def dataset_trials(data_dir: Path, out: Path, limit: int = 0, log=print) -> list[dict]:
    """Every mutation of `mutations` (the first `limit` where > 0) loaded: the outcomes."""
    results = []
    muts = mutations(data_dir)
    for k, (name, f) in enumerate(muts[:limit] if limit else muts):
        rec = mutate_and_load(data_dir, out / "mutated" / f"m{k:03d}", name, f)
        log(f"mutated dataset {k}: {name}: {rec['outcome']}: {rec['message'][:120]}")
        results.append(rec)
    shutil.rmtree(out / "mutated", ignore_errors=True)
    return results


# --- the table -----------------------------------------------------------------------------------

def _kill_note(rs: list[dict]) -> str:
    """Where the kills of these kill trials landed."""
    killed = [r for r in rs if any(k["killed"] for k in r["kills"])]
    after = [r for r in killed if any(k["killed"] and k["steps_then"] for k in r["kills"])]
    twice = [r for r in rs if sum(k["killed"] for k in r["kills"]) > 1]
    return (f"{len(killed)} killed ({len(after)} with a checkpoint on disk, {len(twice)} killed "
            f"twice), {len(rs) - len(killed)} finished before the kill moment")


def table(results: list[dict], datasets: list[dict]) -> str:
    """docs/reliability.md's table: fault, variant, trials, outcomes."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in results:
        groups.setdefault((r["fault"], r["variant"]), []).append(r)
    lines = ["| fault | run | trials | outcome | notes |", "|---|---|---:|---|---|"]
    order = {f: i for i, f in enumerate(("reference run", "kill -9", "SIGTERM",
                                         "truncated latest checkpoint",
                                         "corrupt latest checkpoint", "full disk",
                                         "read-only disk"))}
    for (fault, variant), rs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 9),
                                                                       kv[0][1])):
        outcomes = Counter(r["outcome"] for r in rs)
        text = "; ".join(f"{n} {o}" for o, n in outcomes.most_common())
        note = _kill_note(rs) if fault == "kill -9" else "; ".join(sorted({
            (r.get("error") or (r.get("warning") or [""])[0])[:110].replace("|", "/")
            for r in rs} - {""}))
        lines.append(f"| {fault} | {variant} | {len(rs)} | {text} | {note} |")
    if datasets:
        outcomes = Counter(r["outcome"] for r in datasets)
        text = "; ".join(f"{n} {o}" for o, n in outcomes.most_common())
        lines.append(f"| mutated dataset | `load_split` | {len(datasets)} | {text} | one per "
                     "mutation, listed below |")
    return "\n".join(lines) + "\n"


def dataset_table(datasets: list[dict]) -> str:
    lines = ["| mutation | outcome | message |", "|---|---|---|"]
    for r in datasets:
        msg = r["message"].replace("|", "\\|").replace("\n", " ")[:140]
        lines.append(f"| {r['mutation']} | {r['outcome']} | {msg} |")
    return "\n".join(lines) + "\n"


def plan(suite: Suite, variants: list[str], trials: int, faults: list[str],
         trial_from: int = 0) -> list[Callable]:
    """The trials in the order they run: round t holds kill trial t of every variant; the
    SIGTERM, damaged-checkpoint and disk trials are spread over the first rounds, so that a run
    cut short has some of every kind."""
    extra: list[list[Callable]] = [[] for _ in range(max(trials, 3))]
    if "sigterm" in faults:
        for v in variants:
            extra[0].append(lambda v=v: suite.sigterm_trial(v, 0))
            extra[2].append(lambda v=v: suite.sigterm_trial(v, 1))
    if "checkpoint" in faults:
        for v in variants:
            extra[1].append(lambda v=v: suite.damaged_trial(v, 0, "truncated"))
            extra[1].append(lambda v=v: suite.damaged_trial(v, 0, "corrupt"))
    if "disk" in faults:
        extra[0].append(lambda: suite.disk_trial(variants[0], "full"))
        extra[0].append(lambda: suite.disk_trial(variants[0], "read-only"))
    jobs: list[Callable] = []
    for t in range(len(extra)):
        if "kill" in faults and trial_from <= t < trials:
            jobs += [lambda v=v, t=t: suite.kill_trial(v, t) for v in variants]
        jobs += extra[t]
    return jobs


def _try(fn: Callable) -> Callable:
    def call(*args):
        try:
            return fn(*args)
        except FaultError as e:
            return e
    return call


def run_all(data_dir: Path, out: Path, variants: list[str], trials: int, faults: list[str],
            seed: int = 0, workers: int = 1, log=print, trial_from: int = 0) -> Suite:
    """The whole suite (`workers` trials at a time); trials.json and reliability_table.md in
    `out`, rewritten after every trial."""
    suite = Suite(data_dir, out, seed, log)
    if "dataset" in faults:
        suite.datasets.extend(dataset_trials(data_dir, out, log=log))
        suite.write()
    with ThreadPoolExecutor(workers) as pool:
        refs = dict(zip(variants, pool.map(_try(suite.reference), variants)))
        for v, err in refs.items():
            if isinstance(err, Exception):
                suite._record({"fault": "reference run", "variant": v, "trial": 0,
                               "outcome": f"NOT RUN ({err})"})
        variants = [v for v in variants if not isinstance(refs[v], Exception)]
        for fut in [pool.submit(job) for job in plan(suite, variants, trials, faults, trial_from)]:
            try:
                fut.result()
            except Exception as e:  # a harness failure of one trial: recorded, the rest go on
                log(f"error: a trial failed to run: {type(e).__name__}: {e}")
    suite.write()
    return suite


def main(argv):
    del argv
    from absl import flags

    f = flags.FLAGS
    if f.reproduce_child:
        _reproduce(Path(f.data_dir), Path(f.out_dir))
        return
    if f.table_from:  # the table of a finished (or cut-short) suite, nothing run
        d = json.loads(Path(f.table_from).read_text())
        print(table(d["trials"], d["datasets"]) + "\n" + dataset_table(d["datasets"]), end="")
        return
    if not f.data_dir or not f.out_dir:
        print("error: --data_dir and --out_dir are needed (or --table_from=trials.json)",
              file=sys.stderr)
        sys.exit(1)
    data_dir = Path(f.data_dir)
    if not (data_dir / "dataset.json").exists():
        print(f"error: --data_dir={f.data_dir}: not a dataset (no dataset.json); build one with "
              "`python -m experiments.build_dataset --preset=tiny --out_dir=DIR`", file=sys.stderr)
        sys.exit(1)
    bad = [v for v in f.variants if v not in VARIANTS and v != REPRODUCE]
    if bad:
        print(f"error: --variants: unknown {', '.join(bad)}; known: "
              f"{', '.join([*VARIANTS, REPRODUCE])}", file=sys.stderr)
        sys.exit(1)
    try:
        run_all(data_dir, Path(f.out_dir), list(f.variants), f.trials, list(f.faults), f.seed,
                f.workers, trial_from=f.trial_from)
    except FaultError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


def define_flags() -> None:
    from absl import flags

    flags.DEFINE_string("data_dir", None, "A built (tiny) dataset.")
    flags.DEFINE_string("out_dir", None, "Folder of the runs, trials.json and the table.")
    flags.DEFINE_integer("trials", 20, "Kill trials per variant.")
    flags.DEFINE_list("variants", [*VARIANTS, REPRODUCE], "Runs to fault.")
    flags.DEFINE_list("faults", ["dataset", "sigterm", "checkpoint", "disk", "kill"],
                      "Kinds of faults to try.")
    flags.DEFINE_integer("seed", 0, "Seed of the kill moments.")
    flags.DEFINE_integer("trial_from", 0, "Run kill trials trial_from..trials-1 only (the rest "
                         "of a suite cut short elsewhere; each trial's kill moments depend only "
                         "on the seed, the variant and its number).")
    flags.DEFINE_integer("workers", 1, "Trials run at a time.")
    flags.DEFINE_bool("reproduce_child", False, "Internal: run the reproduce suite of a trial.")
    flags.DEFINE_string("table_from", "", "Print the tables of this trials.json, running nothing.")


if __name__ == "__main__":
    from absl import app

    define_flags()
    app.run(main)
