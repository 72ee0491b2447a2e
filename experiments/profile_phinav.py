"""The device's idle fraction during Phi-Nav's collection (issue 5: "no idle device during
Phi-Nav"), with the host's Stage 2 overlapped with the device's rollouts and without.

`Trainer.collect` dispatches the rollout (Stage 1) of chunk c + 1 during the host's Stage 2 of
chunk c (the speaker, spaCy's landmarks and TIAW: training/hindsight.py), where Stage 2 stops
needing the device, so the device rolls out while the host works
(`--config.trainer.overlap_host=True`, the default); with the overlap off it waits for chunk c,
runs its Stage 2, and only then dispatches c + 1. This
script builds the CMA-DAgger + Phi-Nav trainer (experiments/configs/cma_dagger_phinav.py),
compiles everything with one untimed collect, then captures a `jax.profiler.trace` around a
collect of `--chunks` chunks of `--collect_batch` episodes in each order, and reads from each
trace (phinav_jax/evaluation/profile.py) the wall time, the device's busy time (the union of its
compute events) and idle fraction = 1 - busy / wall, and the host's Stage 2 time. Both orders
must give the same trajectories and buffers (checked, reported as `identical`). With
`--landmark_workers=0,8` both orders run again with spaCy's landmark parses in 8 processes
(`phinav.landmark_workers`); every traced collect parses its texts afresh. Stage 2's parts
(frames, speaker, landmarks, scorer: `phinav/stage2/<part>` annotations in
training/hindsight.py) are reported with their host time and the device's busy time within.

  python -m experiments.profile_phinav --device=cpu --size=small --data_dir=data/small \
      --speaker=narrator --navclip_dir=runs/navclip --collect_batch=16 --chunks=4
  python -m experiments.profile_phinav --device=gpu --size=r2r --data_dir=data/r2r \
      --speaker=learned --speaker_dir=runs/speaker_r2r --navclip_dir=runs/navclip_r2r \
      --collect_batch=500 --chunks=4 --rollout_steps=200

Traces go to `--out_dir/overlap_{on,off}` (TensorBoard/XProf log dirs; the perfetto JSON opens
at ui.perfetto.dev), the numbers to `--out_dir/profile.json` and to the section
"<device>/profile/<speaker>" of `--out` (out/benchmarks.md; the tracked docs/benchmarks.md
only when named) and `--json` (a non-default
`--speaker_batch` adds `/speaker-b<N>` and `--variant=V` adds `/V`, so that such a run, e.g. with
larger chunks, stays beside the default one).
"""

from __future__ import annotations

import dataclasses
import datetime
import re
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from absl import app, flags

from experiments.benchmark.harness import select_device
from experiments.benchmark.output import SECTION_MARK, update_json, update_markdown
from phinav_jax import provenance
from phinav_jax.data.dataset import load_split
from phinav_jax.data.r2r_format import write_report
from phinav_jax.evaluation.profile import find_trace, idle_profile, load_events, track_summary
from phinav_jax.scoring.base import FixedLambda
from phinav_jax.sim.bench import OtherLoad
from phinav_jax.training import run as run_lib
from phinav_jax.training.buffer import Buffer
from phinav_jax.training.hindsight import STAGE2_PHASES, PhiNavConfig

WINDOW = "phinav/collect"  # the annotation around one collect: the measured window
HOST = "phinav/stage2"  # the annotation around each chunk's Stage 2 on the host


@dataclasses.dataclass(frozen=True)
class ProfileConfig:
    data_dir: str = "data/small"
    size: str = "small"  # experiments/configs/common.py SIZES: policy, camera, rollout steps
    speaker: str = "narrator"  # narrator | learned
    speaker_dir: str = "runs/speaker"
    navclip_dir: str = "runs/navclip"  # TIAW's scorer; a fixed lambda where none is trained
    collect_batch: int = 16
    chunks: int = 4
    rollout_steps: int = 0  # 0: the size's
    beta: float = 1.0  # DAgger's first iteration (p^0: the expert drives)
    overlap: str = "both"  # both (on, then off) | off_on (off first) | on | off
    landmark_workers: tuple[int, ...] = (0,)  # spaCy's processes: each order for each count
    speaker_batch: int = 0  # the learned speaker's requests per generation (0: the config's)
    seed: int = 0
    out_dir: str = "/tmp/phinav_profile"
    keep_trace: bool = False  # each perfetto trace (gzipped) to out_dir/perfetto_<mode>.json.gz
    python_trace: bool = False  # the Python tracer's call events too (a much larger trace)
    out: str = "out/benchmarks.md"  # "" = no Markdown
    json: str = "out/benchmarks.json"  # "" = no JSON
    variant: str = ""  # a suffix of the section key: a run kept beside the default one
    command: str = ""

    @property
    def modes(self) -> tuple[bool, ...]:
        orders = {"both": (True, False), "off_on": (False, True), "on": (True,), "off": (False,)}
        if self.overlap not in orders:
            raise ValueError(f"overlap: unknown value {self.overlap!r}; expected one of "
                             f"{sorted(orders)}")
        return orders[self.overlap]


def build_trainer(cfg: ProfileConfig, workdir: Path, log=print):
    """The Phi-Nav trainer of the config `cma_dagger_phinav:<size>` with this profile's data,
    speaker, scorer and chunking; (trainer, train split, config dict)."""
    from experiments.configs.cma_dagger_phinav import get_config

    if cfg.speaker not in ("narrator", "learned"):
        raise ValueError(f"speaker: unknown value {cfg.speaker!r}; expected narrator or learned")
    if cfg.chunks < 1 or cfg.collect_batch < 1:
        raise ValueError(f"chunks ({cfg.chunks}) and collect_batch ({cfg.collect_batch}) must "
                         "be >= 1")
    train = load_split(cfg.data_dir, "train")
    config = get_config(cfg.size).to_dict()
    config["data_dir"] = cfg.data_dir
    config["seed"] = cfg.seed
    have_clip = (Path(cfg.navclip_dir) / "navclip.msgpack").exists()
    config["phinav"].update(speaker=cfg.speaker, speaker_dir=cfg.speaker_dir,
                            navclip_dir=cfg.navclip_dir,
                            **({} if have_clip else {"scorer": "none", "lambda_mode": "fixed"}),
                            **({"speaker_batch": cfg.speaker_batch} if cfg.speaker_batch else {}))
    config["trainer"].update(collect_batch=cfg.collect_batch, iterations=1, progress_bar=False,
                             update_size=cfg.collect_batch * cfg.chunks,
                             **({"rollout_steps": cfg.rollout_steps} if cfg.rollout_steps else {}))
    pc, env_cfg, tc = run_lib._configs(config, len(train.vocab))
    trainer = run_lib.Trainer(tc, pc, env_cfg, train, workdir, log=log)
    return trainer, train, config


def fresh_buffers(trainer, n: int) -> list[Buffer]:
    """Empty buffers for `n` episodes and their hindsight pairs, one per seed."""
    tokens = trainer.train.instruction_tokens.shape[1]
    return [Buffer.empty(2 * n, trainer.cfg.rollout_steps, tokens) for _ in trainer.cfg.seeds]


def collect_once(trainer, params, idx, keys, beta: float, overlap: bool,
                 log_dir: Path | None = None, python_trace: bool = False) -> dict:
    """One collect of `idx` [K, n] with Stage 2 into fresh buffers, in the order `overlap`;
    traced into `log_dir` where given. Returns the trajectories, buffers, the timer's seconds
    (collect_s, stage2_s) and, when traced, the trace's idle profile."""
    trainer.cfg = dataclasses.replace(trainer.cfg, overlap_host=overlap)
    buffers = fresh_buffers(trainer, idx.shape[1])
    stage2, totals = [], {}

    # Trainer.collect's own hooks: a chunk's buffer entries and Stage 2's device part
    # (`stage2_prepare`), then its host part (`stage2_finish`); both inside the HOST annotation.
    def on_host(rows, traj):
        t0 = time.perf_counter()
        with jax.profiler.TraceAnnotation(HOST):
            out = rows, trainer.add_expert(buffers, idx, rows, traj, (0,))
        stage2.append(time.perf_counter() - t0)
        return out

    def on_finish(job):
        t0 = time.perf_counter()
        with jax.profiler.TraceAnnotation(HOST):
            trainer.add_hindsight(buffers, *job, (0,), totals)
        stage2.append(time.perf_counter() - t0)

    def run():
        t0 = time.perf_counter()
        with jax.profiler.TraceAnnotation(WINDOW):  # numpy: all finished
            traj = trainer.trajectories(params, idx, beta, keys, on_host, on_finish)
        return traj, time.perf_counter() - t0

    if log_dir is None:
        traj, seconds = run()
    else:
        if log_dir.exists():
            shutil.rmtree(log_dir)
        options = jax.profiler.ProfileOptions()
        options.python_tracer_level = int(python_trace)  # Python calls: a much larger trace
        with jax.profiler.trace(str(log_dir), create_perfetto_trace=True,
                                profiler_options=options):
            traj, seconds = run()
    out = {"traj": traj, "buffers": buffers, "collect_s": seconds, "stage2_s": sum(stage2)}
    if log_dir is not None:
        out["trace"] = find_trace(log_dir)
        events, out["source"] = load_events(log_dir)
        out["profile"] = idle_profile(events, WINDOW, HOST)
        out["trace_tracks"] = track_summary(events)
    return out


def landmark_parser(trainer, workers: int):
    """The trainer's spaCy landmark parser, now with `workers` processes (their pool spawned
    and warmed here, outside any trace); None where Stage 2 parses nothing (a fixed lambda)."""
    from phinav_jax.scoring.landmarks import LandmarkExtractor

    s2 = trainer.stage2
    if s2 is None or s2.landmarks is None:
        return None
    if s2.landmarks.workers != workers:
        trainer.stage2 = s2 = dataclasses.replace(s2, landmarks=LandmarkExtractor(workers=workers))
    s2.landmarks.batch([f"walk to the chair number {i}" for i in range(4 * max(workers, 8))])
    return s2.landmarks


def format_phases(phases: dict) -> str:
    """Stage 2's parts as `name host s (device busy s)`."""
    return ", ".join(f"{k} {v['host_s']:.2f} s ({v['device_busy_s']:.2f} s device busy)"
                     for k, v in phases.items()) or "no Stage 2 parts traced"


def same(a, b) -> bool:
    """Whether two pytrees of arrays are equal leaf by leaf (NaNs equal)."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.array_equal(np.asarray(x), np.asarray(y), equal_nan=np.asarray(x).dtype.kind == "f")
        for x, y in zip(la, lb))


def run(cfg: ProfileConfig, log=print) -> dict:
    """Profiles the collect in each of `cfg.modes`; writes profile.json (and the Markdown/JSON
    section). Returns {meta, rows, identical, runs: {mode: collect_once's dict}}."""
    modes = cfg.modes
    if cfg.variant and not re.fullmatch(r"[A-Za-z0-9_-]+", cfg.variant):
        raise ValueError(f"variant: {cfg.variant!r} is not a key suffix (letters, digits, '-' "
                         "and '_' only)")
    out_dir = Path(cfg.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    other = OtherLoad()
    with tempfile.TemporaryDirectory() as tmp:
        trainer, train, config = build_trainer(cfg, Path(tmp), log=lambda s: None)
        try:
            state, _, _ = trainer.initial()
            n = cfg.collect_batch * cfg.chunks
            idx = np.stack([np.random.default_rng([seed, 0x9F]).choice(
                len(train), n, replace=n > len(train)) for seed in trainer.cfg.seeds])
            keys = trainer.keys(0)
            t0 = time.perf_counter()
            collect_once(trainer, state.params, idx, keys, cfg.beta, True)  # compiles it all
            compile_s = time.perf_counter() - t0
            log(f"warm-up collect (compiles) {compile_s:.1f} s")
            runs, workers_of = {}, {}
            for workers in cfg.landmark_workers:
                parser = landmark_parser(trainer, workers)
                for overlap in modes:
                    order = "on" if overlap else "off"
                    name = order + (f", spaCy x{workers}" if workers > 1 else "")
                    trace_name = order + (f"_spacy{workers}" if workers > 1 else "")  # files
                    if parser is not None:
                        parser.clear()  # parse afresh: a run does not reuse the warm-up's
                    workers_of[name] = workers if parser is not None else 0
                    runs[name] = collect_once(
                        trainer, state.params, idx, keys, cfg.beta, overlap,
                        out_dir / f"overlap_{trace_name}",
                        cfg.python_trace)
                    p = runs[name]["profile"]
                    if not p["device_events"]:  # device tracks named otherwise than expected
                        raise RuntimeError(f"{runs[name]['source']}: no device compute event in "
                                           f"the window; its tracks: {runs[name]['trace_tracks']}")
                    # two spans a chunk (its device and host parts); fewer: a trace cut short
                    if p["host_spans"] != 2 * cfg.chunks:
                        raise RuntimeError(f"{runs[name]['source']}: {p['host_spans']} {HOST} "
                                           f"spans for {cfg.chunks} chunks (2 each): the trace is "
                                           "incomplete")
                    log(f"overlap {name}: wall {p['wall_s']:.2f} s, device busy "
                        f"{p['device_busy_s']:.2f} s, idle {p['idle_fraction']:.3f}, host Stage "
                        f"2 {p['host_s']:.2f} s ({p['host_device_busy_s']:.2f} s of it with the "
                        "device busy); " + format_phases(p["phases"]))
                    if cfg.keep_trace:
                        shutil.copyfile(runs[name]["trace"],
                                        out_dir / f"perfetto_{trace_name}.json.gz")
            scorer = ("navclip" if not isinstance(trainer.stage2.scorer, FixedLambda) else
                      f"none (fixed lambda {trainer.cfg.phinav.fixed_lambda})")
        finally:
            trainer.files.close()
    identical = None
    if len(runs) >= 2:
        first, *rest = runs.values()
        identical = all(same(first["traj"], r["traj"])
                        and all(same(a.state_dict(), b.state_dict())
                                for a, b in zip(first["buffers"], r["buffers"])) for r in rest)
    rows = [{"overlap": name, "landmark_workers": workers_of[name],
             **{k: v for k, v in r["profile"].items() if k != "tracks"},
             "collect_s": r["collect_s"], "stage2_timer_s": r["stage2_s"],
             "steps": int(np.asarray(r["traj"].mask).sum()),
             "trace_mb": r["trace"].stat().st_size / 2**20, "source": r["source"].name}
            for name, r in runs.items()]
    meta = metadata(cfg, trainer, config, compile_s, other.cores())
    first = next(iter(runs.values()))
    meta.update(scorer=scorer, identical=identical, tracks=first["profile"]["tracks"],
                trace_tracks=first["trace_tracks"])  # all tracks of the trace, events each
    result = {"meta": meta, "rows": rows}
    write_report(out_dir / "profile.json", result, sort_keys=True)
    key = profile_key(meta)
    if cfg.out:
        update_markdown(cfg.out, key, format_section(key, result))
    if cfg.json:
        update_json(cfg.json, key, result)
    log(format_table(rows))
    log(f"identical trajectories and buffers (on vs off): {identical}; device tracks: "
        f"{', '.join(meta['tracks'])}")
    return {**result, "identical": identical, "runs": runs}


def profile_key(meta: dict) -> str:
    """The section/JSON key: device/profile/speaker, plus the learned speaker's generation batch
    where it is not the default and the run's `variant` where it has one (so each stays beside
    the default run's section instead of replacing it)."""
    key = f"{meta['device']}/profile/{meta['speaker']}"
    default = PhiNavConfig.speaker_batch
    if meta["speaker"] == "learned" and meta.get("speaker_batch", default) != default:
        key += f"/speaker-b{meta['speaker_batch']}"
    if meta.get("variant"):
        key += f"/{meta['variant']}"
    return key


def metadata(cfg: ProfileConfig, trainer, config: dict, compile_s: float,
             other_cores: float | None) -> dict:
    dev = jax.devices()[0]
    cam = trainer.env.config.camera
    return {"device": dev.device_kind, "platform": dev.platform, **provenance.host(),
            "jax_version": jax.__version__, "commit": provenance.commit(dirty=True),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "command": cfg.command, "data_dir": cfg.data_dir, "size": cfg.size,
            "speaker": cfg.speaker, "collect_batch": cfg.collect_batch, "chunks": cfg.chunks,
            "rollout_steps": trainer.cfg.rollout_steps, "beta": cfg.beta,
            "speaker_batch": config["phinav"]["speaker_batch"],
            "resolution": f"{cam.width}x{cam.height}", "policy": config["size"],
            "compile_s": compile_s, "other_cores": other_cores, "variant": cfg.variant}


def format_table(rows: list[dict]) -> str:
    cols = ("overlap", "wall s", "device busy s", "device idle", "host Stage 2 s",
            "Stage 2 with device busy", f"Stage 2 parts s: {' / '.join(STAGE2_PHASES)}",
            "executed steps", "collect s (timer)")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        share = r["host_device_busy_s"] / r["host_s"] if r["host_s"] > 0 else 0.0
        parts = r.get("phases", {})
        lines.append("| " + " | ".join([
            r["overlap"], f"{r['wall_s']:.2f}", f"{r['device_busy_s']:.2f}",
            f"{100 * r['idle_fraction']:.1f}%", f"{r['host_s']:.2f}", f"{100 * share:.1f}%",
            " / ".join(f"{parts[k]['host_s']:.2f}" if k in parts else "-"
                       for k in STAGE2_PHASES),
            f"{r['steps']:,}", f"{r['collect_s']:.2f}"]) + " |")
    return "\n".join(lines)


def format_section(key: str, result: dict) -> str:
    m, rows = result["meta"], result["rows"]
    on_cpu = m["platform"] == "cpu"
    other = "" if m["other_cores"] is None else (
        f"; other processes kept {m['other_cores']:.2f} of the {m['cpu_count']} cores busy "
        "on average meanwhile (/proc/stat)")
    lines = [
        f"{SECTION_MARK} {key} -->",
        f"## Phi-Nav collection: device idle time, {m['speaker']} speaker, on {m['device']} "
        f"({m['cpu_count']} CPU cores), {m['date'][:10]}",
        "",
        f"`{m['command']}`",
        "",
        f"jax {m['jax_version']}, commit {m['commit']}, data {m['data_dir']} (config size "
        f"{m['size']}, {m['resolution']}), {m['chunks']} chunks of {m['collect_batch']} "
        f"episodes, rollouts of {m['rollout_steps']} steps at beta = {m['beta']}, the "
        f"{m['speaker']} speaker in context"
        + (f" ({m['speaker_batch']} requests per generation)" if m["speaker"] == "learned"
           else "") + f", scorer {m['scorer']}; compiled by an untimed "
        f"collect first ({m['compile_s']:.0f} s){other}. Trajectories and buffers of all the "
        f"rows identical: {m['identical']}.",
        "",
        format_table(rows),
        "",
        "From one `jax.profiler.trace` per order around `Trainer.collect` "
        f"(`{WINDOW}` annotation: wall): device busy = the union of the intervals of the "
        f"device's compute events within it, device idle = 1 - busy / wall; host Stage 2 = the "
        f"`{HOST}` annotations (speaker, landmarks, TIAW, buffer), of which `with device busy` "
        "overlapped device work. `on`: Stage 2 of chunk c while the device rolls out c + 1, "
        "dispatched where Stage 2 reaches its host-only part (the trainer's default); `off`: "
        "`--config.trainer.overlap_host=False`, one after the other. `spaCy xN`: I_H's "
        "landmarks parsed in N processes (`phinav.landmark_workers`); "
        "each row parses afresh (no parse cached from another). Stage 2's parts, each a "
        "`phinav/stage2/<part>` annotation (host seconds): the executed path's frames "
        "re-rendered, the speaker (the example's frames, the requests, the generation), spaCy's "
        "landmarks, the TIAW scorer (navclip's re-render and embedding, the jitted tiaw). "
        f"Device tracks counted: {', '.join(m['tracks']) or 'none'}.",
    ]
    if on_cpu:
        lines += ["", "On the CPU there is no separate device: the \"device\" is the host "
                  "threads while they execute XLA computations (the events naming an XLA op), "
                  "and Stage 2's own jitted parts (navclip's re-rendering and embedding) count "
                  "as device work. Host and \"device\" share the same cores, so the overlap "
                  "can only hide Stage 2's single-threaded Python behind XLA's threads; it "
                  "cannot add compute, and `busy` is the time some XLA computation was running, "
                  "not the cores' utilisation."]
    return "\n".join(lines) + "\n"


def define_flags() -> None:
    flags.DEFINE_enum("device", "cpu", ["cpu", "gpu"], "cpu forces JAX_PLATFORMS=cpu.")
    flags.DEFINE_string("data_dir", "data/small", "A built dataset (experiments/build_dataset).")
    flags.DEFINE_enum("size", "small", ["tiny", "small", "r2r"],
                      "Config size (experiments/configs/common.py): policy, camera, steps.")
    flags.DEFINE_enum("speaker", "narrator", ["narrator", "learned"], "Phi-Nav's speaker.")
    flags.DEFINE_string("speaker_dir", "runs/speaker", "The learned speaker's directory.")
    flags.DEFINE_string("navclip_dir", "runs/navclip",
                        "TIAW's navclip (a fixed lambda, no scorer, where it has none).")
    flags.DEFINE_integer("collect_batch", 16, "Episodes per chunk (rolled out at once).")
    flags.DEFINE_integer("chunks", 4, "Chunks in the profiled collect.")
    flags.DEFINE_integer("rollout_steps", 0, "Longest rollout (0: the config size's).")
    flags.DEFINE_float("beta", 1.0, "DAgger's expert mixing (1: the first iteration).")
    flags.DEFINE_enum("overlap", "both", ["both", "off_on", "on", "off"],
                      "Orders to profile: both (on, then off), off_on (off first), on, off.")
    flags.DEFINE_list("landmark_workers", ["0"], "spaCy's process counts: both orders for "
                      "each (0: in this process).")
    flags.DEFINE_integer("speaker_batch", 0, "The learned speaker's requests generated at "
                         "once (phinav.speaker_batch; 0: the config's).")
    flags.DEFINE_integer("seed", 0, "Seed of the policy, the episodes and the rollouts.")
    flags.DEFINE_string("out_dir", "/tmp/phinav_profile", "Traces and profile.json.")
    flags.DEFINE_bool("keep_trace", False, "Also copy each perfetto trace into --out_dir.")
    flags.DEFINE_bool("python_trace", False, "Trace Python calls too (a much larger trace).")
    flags.DEFINE_string("out", "out/benchmarks.md", "Markdown to update ('' for none; the "
                        "tracked docs/benchmarks.md only when named).")
    flags.DEFINE_string("json", "out/benchmarks.json", "JSON to update ('' for none).")
    flags.DEFINE_string("variant", "", "A suffix of the section's key (letters, digits, '-', "
                        "'_'), so that a run with other chunks or batches stays beside the "
                        "default run's section instead of replacing it.")


def main(argv):
    del argv
    f = flags.FLAGS
    select_device(f.device)
    try:
        workers = tuple(int(w) for w in f.landmark_workers)
    except ValueError:
        print(f"error: --landmark_workers: {f.landmark_workers} are not whole numbers",
              file=sys.stderr)
        sys.exit(1)
    cfg = ProfileConfig(
        data_dir=f.data_dir, size=f.size, speaker=f.speaker, speaker_dir=f.speaker_dir,
        navclip_dir=f.navclip_dir, collect_batch=f.collect_batch, chunks=f.chunks,
        rollout_steps=f.rollout_steps, beta=f.beta, overlap=f.overlap, seed=f.seed,
        landmark_workers=workers, speaker_batch=f.speaker_batch,
        out_dir=f.out_dir, keep_trace=f.keep_trace, python_trace=f.python_trace, out=f.out,
        json=f.json, variant=f.variant,
        command=shlex.join(["python", "-m", "experiments.profile_phinav"] + sys.argv[1:]))
    try:
        run(cfg)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    define_flags()
    app.run(main)
