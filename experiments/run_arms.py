"""Trains and evaluates arms of the pre-registered protocol (experiments/protocols/*.json, issue
42): each arm's config with its overrides, all the protocol's seeds vmapped in one program,
evaluated on the development split and the test split with per-episode records, several arms
side by side on one GPU.

  python -m experiments.run_arms --arms=B0_cma_d,C1_cma_d --root=runs/arms --size=small \\
      --set=phinav.navclip_dir=runs/navclip_small --parallel=2
  python -m experiments.run_arms --arms=B0_cma_d --root=runs/arms --dry_run   # the commands
  python -m experiments.protocol --runs_root=runs/arms --out=analysis.json    # then the test

Each arm trains in ROOT/ARM through `experiments.train` (so a stopped arm resumes where it
stopped, and a folder holding another configuration is refused by the trainer); its output goes
to ROOT/ARM.log (appended), and ROOT/arms.jsonl gets one line per launch: the command, exit
status, wall time, commit and code fingerprint. `--set KEY=VALUE` sets a config key for every
arm that does not set it itself (the assets' folders). An arm with `match_compute` gets the
compute of the arm it names (`matched_overrides`); the analysis then checks the updates made.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from experiments import protocol as protocol_lib
from phinav_jax import provenance

__all__ = ["arm_overrides", "arm_command", "matched_overrides", "main"]


def _flag_value(value) -> str:
    """A config value as `--config.KEY=` reads it back (ml_collections' flag parser)."""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, (list, tuple)):
        return "(" + ",".join(repr(v) for v in value) + ("," if len(value) == 1 else "") + ")"
    return str(value)


def matched_overrides(protocol: protocol_lib.Protocol, name: str, config) -> dict:
    """The overrides that give arm `name` the compute of the arm its `match_compute` names: that
    arm adds a hindsight entry beside every rollout's expert entry, so under DAgger (epochs over
    the whole buffer) two passes over the buffer per epoch make its gradient steps, and under
    scheduled sampling (one batch per update) twice the batch makes its entries per update; the
    batch size is unchanged in DAgger, the updates in scheduled sampling. `config`: the arm's
    (`protocol.arm_config`)."""
    if not protocol.arms[name].get("match_compute"):
        return {}
    if config.trainer.algorithm == "dagger":
        return {"trainer.epoch_passes": 2}
    return {"trainer.batch_size": 2 * int(config.trainer.batch_size)}


def arm_overrides(protocol: protocol_lib.Protocol, name: str, size: str,
                  common: Mapping[str, str] = (), curve: bool = False) -> dict:
    """Every `--config.KEY=VALUE` of arm `name`: its own overrides, its matched compute, the
    protocol's seeds (seed, num_seeds), the development and test splits, `common` where the arm
    sets no value, and the learning curve on the development split when `curve`.

    Raises:
        ProtocolError: an unknown or instruction-source arm, seeds that are not consecutive, or a
            `common` key the arm's config lacks (one line naming it).
    """
    config = protocol_lib.arm_config(protocol, name, size)  # checks the arm and its keys
    seeds = list(protocol.seeds)
    if seeds != list(range(seeds[0], seeds[0] + len(seeds))):
        raise protocol_lib.ProtocolError(
            f"{protocol.path}: seeds {seeds} are not consecutive; one program trains seeds "
            "seed..seed+K-1, so name consecutive seeds")
    out = dict(protocol.arms[name]["overrides"])
    out.update(matched_overrides(protocol, name, config))
    for key, value in dict(common).items():
        if protocol_lib.config_node(config, key)[0] is None:
            raise protocol_lib.ProtocolError(f"--set {key}={value}: {key!r} is not a key of "
                                             f"arm {name!r}'s config")
        out.setdefault(key, value)
    splits = tuple(dict.fromkeys((protocol.development_split, protocol.split)))
    out.update({"seed": seeds[0], "num_seeds": len(seeds), "eval.splits": splits})
    if curve:
        out.update({"eval.every": 1, "eval.curve_split": protocol.development_split})
    return out


def arm_command(protocol: protocol_lib.Protocol, name: str, size: str, workdir: Path,
                common: Mapping[str, str] = (), curve: bool = False) -> list[str]:
    """The `experiments.train` command line of arm `name` in `workdir`."""
    overrides = arm_overrides(protocol, name, size, common, curve)  # checks `name` first
    argv = [sys.executable, "-m", "experiments.train",
            f"--config={protocol.arms[name]['config']}:{size}",
            f"--workdir={workdir}"]
    argv += [f"--config.{k}={_flag_value(v)}"
             for k, v in overrides.items()]
    return argv


def _parse_set(items: Sequence[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise protocol_lib.ProtocolError(f"--set: {item!r} is not KEY=VALUE")
        out[key] = value
    return out


def _launch(argv: list[str], log: Path, env: dict) -> subprocess.Popen:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(argv)}\n")
        f.flush()
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env,
                                start_new_session=True)


def run(argvs: Mapping[str, list[str]], root: Path, parallel: int, limit_s: float,
        mem_fraction: float) -> dict:
    """Runs the arms' commands, `parallel` at a time, each stopped with SIGTERM (the trainer
    checkpoints and exits; a rerun resumes it) once `limit_s` seconds have passed since the
    start (0: no limit). Returns arm -> exit status (None: not started before the limit)."""
    env = dict(os.environ)
    if parallel > 1:  # share the GPU: each process takes its part of the memory up front
        env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{mem_fraction / parallel:.3f}")
    commit, code = provenance.commit(), provenance.code_version()
    pending, running, status, stopped = list(argvs), {}, {}, set()
    t0 = time.time()
    while pending or running:
        late = limit_s and time.time() - t0 > limit_s
        while pending and len(running) < parallel and not late:
            name = pending.pop(0)
            running[name] = (_launch(argvs[name], root / f"{name}.log", env), time.time())
            print(f"started {name}", flush=True)
        if late:
            for name in pending:
                status[name] = None
            pending = []
            for name, (proc, _) in running.items():
                if name not in stopped and proc.poll() is None:  # once: it is checkpointing
                    os.killpg(proc.pid, signal.SIGTERM)
                    stopped.add(name)
        for name, (proc, started) in list(running.items()):
            rc = proc.poll()
            if rc is None:
                continue
            del running[name]
            status[name] = rc
            rec = {"arm": name, "argv": argvs[name][1:], "rc": rc,
                   "wall_s": round(time.time() - started, 1), "stopped_by_limit": bool(late),
                   "commit": commit, "code_version": code, "finished": time.time()}
            with open(root / "arms.jsonl", "a") as f:
                f.write(json.dumps(rec) + "\n")
            print(f"{name}: exit {rc} after {rec['wall_s']} s", flush=True)
        time.sleep(1.0)
    return status


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m experiments.run_arms",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--protocol", default=str(protocol_lib.DEFAULT_PROTOCOL))
    ap.add_argument("--arms", required=True, help="comma-separated arm names")
    ap.add_argument("--root", required=True, help="folder of the arms' run folders")
    ap.add_argument("--size", default="small", help="the configs' size (small, r2r, tiny)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config key for every arm that does not set it (repeatable)")
    ap.add_argument("--curve", default="", help="comma-separated arms that also record the "
                    "learning curve on the development split (eval.every=1) where in --arms")
    ap.add_argument("--parallel", type=int, default=1, help="arms trained side by side")
    ap.add_argument("--mem_fraction", type=float, default=0.9,
                    help="the GPU memory the side-by-side arms share")
    ap.add_argument("--limit_s", type=float, default=0.0,
                    help="stop (SIGTERM, resumable) every arm this long after the start")
    ap.add_argument("--dry_run", action="store_true", help="print the commands only")
    args = ap.parse_args(argv)
    try:
        proto = protocol_lib.load_protocol(args.protocol)
        names = [a for a in args.arms.split(",") if a]
        curve = {a for a in args.curve.split(",") if a}
        for n in sorted(curve - set(proto.arms)):  # one of --arms or not: a later call's
            raise protocol_lib.ProtocolError(f"--curve: unknown arm {n!r}; the protocol "
                                             f"declares {', '.join(sorted(proto.arms))}")
        if args.parallel < 1:
            raise protocol_lib.ProtocolError(f"--parallel={args.parallel}: give 1 or more")
        common = _parse_set(args.set)
        root = Path(args.root)
        argvs = {n: arm_command(proto, n, args.size, root / n, common, n in curve)
                 for n in names}
    except protocol_lib.ProtocolError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.dry_run:
        for n, a in argvs.items():
            print(" ".join(a[1:]))
        return 0
    root.mkdir(parents=True, exist_ok=True)
    status = run(argvs, root, args.parallel, args.limit_s, args.mem_fraction)
    return 0 if all(rc == 0 for rc in status.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
