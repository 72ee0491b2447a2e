"""Reproduces the paper's experiments (issue 7): runs or resumes every run of a suite, then writes
OUT/RESULTS.md with the Findings, the tables in the paper's layout and the list of what is skipped.

  python -m experiments.reproduce --suite=paper --preset=small --out_dir=repro/small
  python -m experiments.reproduce --suite=paper --preset=r2r --out_dir=repro/r2r --device=gpu
  python -m experiments.reproduce ... --only=assets,table1 --dry_run     # print the plan only
  python -m experiments.reproduce ... --only=table1 --runs='table1/*/seed0'  # one seed of it

Each run is a command line of an existing script (`experiments.train` with a config and its
overrides, `train_speaker`, `train_navclip`, `tiaw_analysis`, `instruction_alignment`,
`benchmark --what=pairs`), run as a
subprocess in its own folder OUT/runs/<run name>; the same command runs it alone. A run that
succeeds gets OUT/runs/<name>/done.json (device, wall time, commit, the code's fingerprint, the
exact command, the config hash), written atomically; a run whose done.json matches the command and
the code is skipped; one whose folder holds an interrupted run (started.json, no done.json) of the
same command is resumed by running the command again (the trainers resume from their checkpoints).
A folder written by other code or another config is kept: the run warns and goes to a sibling
folder `<name>.2` (`.3`...). "The code" is `provenance.code_version()`, a hash of phinav_jax/,
experiments/ and pyproject.toml, not the commit: a commit of docs alone (the partial RESULTS.md of
a suite run in parts) keeps the finished runs; a done.json of before the fingerprint is matched on
its commit. This file is left out of the hash (RUNNER_FILES): it writes the commands, which the
config hash covers, and renders the report, so a change to the report keeps the runs. The
command's paths inside the checkout are hashed relative to it, so a suite also resumes in another
copy of the checkout (the device machine's). `--runs` narrows the selected experiments to the
runs whose names match its patterns (`--runs='table3/alignment/*'`), with the runs they
reference.

Experiments (paper Sec. 4): `assets` (the dataset, navclip, the learned speaker and the waypoint
predictor of the panoramic agent), `table1` (CMA-D and CMA-D-P-A with and without Phi-Nav, Table 1),
`table1_etp` (the panoramic topological agent with scheduled sampling, ETP-SS, with and without
Phi-Nav; its Phi-Nav speaker is the narrator, since the learned speaker is trained on monocular
frames and this agent's hindsight video is the 4-view panorama; Table 1's ETPNav rows), `table3`
(distributional alignment of the narrator's and the learned speaker's instructions on the
val_unseen expert paths, zero-shot / template / in-context, `instruction_alignment`, and the
navigation SPL of ETP-SS + Phi-Nav trained with the narrator in each mode), `table4`
(TIAW per instruction source, Table 4), `table5` (the lambda of Eq. 7 on ETP-SS + Phi-Nav, the
agent of the paper's ablations, Table 5; its TIAW-dagger row and Table 3's in-context Nav. SPL
cell are `table1_etp`'s ETP-SS w/ Phi-Nav runs, shared, not run again), `table7` (TPS and
APS, Appendix C), `figure_sample` (Sec. 4.4: CMA-D's learning curves with and without
Phi-Nav, `--config.eval.every=1`, and runs on 50/70/90% of the expert episodes,
`--config.expert.fraction`), `figure_tiaw`
(Appendix B) and `figure_qualitative` (Figure 3), drawn by `experiments.figures` from the
Phi-Nav runs; `table2` (RxR-CE: ETP-SS with and without Phi-Nav on a `--style=rxr` dataset the
suite builds, with its own navclip and waypoint predictor and the nDTW teacher; NE, SR, SPL,
nDTW, SDTW); `table6` (the hindsight speaker's backbone on ETP-SS + Phi-Nav: the narrator, which
is Table 1's shared run, the learned speaker trained on the 4-view panoramic frames, and one row
per local LVLM checkpoint given with `--lvlm_models`; without any, the Qwen-VL rows are named as
missing in the table's note).
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import fnmatch
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from absl import app, flags

from phinav_jax import provenance
from phinav_jax.data.r2r_format import atomic_write_bytes, write_report
from phinav_jax.evaluation import stats

ROOT = Path(__file__).resolve().parents[1]
SUITES = ("paper",)
PRESETS = ("small", "r2r")
DONE, STARTED = "done.json", "started.json"
# what the code fingerprint leaves out: the runner, whose commands are in the config hash
RUNNER_FILES = ("experiments/reproduce.py",)

# scripts/gpu_run.sh's r2r sizes (R2R_DAGGER, R2R_SPEAKER, R2R_NAVCLIP), sized for one 10-minute
# device call per run.
R2R_DAGGER = ("--config.trainer.iterations=3", "--config.trainer.update_size=1000",
              "--config.trainer.batch_size=32", "--config.trainer.epochs=2",
              "--config.trainer.collect_batch=500", "--config.trainer.rollout_steps=200",
              "--config.eval.batch_size=1024")
R2R_SPEAKER = ("--width=64", "--steps=800", "--batch_size=64", "--examples=1")
R2R_NAVCLIP = ("--width=64", "--height=64", "--extra_houses=0", "--every=6")
# The r2r sizes of the ETP scheduled-sampling runs (Table 1's ETP rows, Table 5), not in
# gpu_run.sh and not timed yet: the 200 updates of gpu_run.sh's R2R_SS (CMA with scheduled
# sampling) with the config's 32 episodes each, the teacher ratio stepping every 30 updates so that
# it ends near where the config's 1000 updates stepping every 150 end (0.75^7 against 0.75^7.7).
R2R_ETP_SS = ("--config.trainer.updates=200", "--config.trainer.decay_every=30",
              "--config.trainer.log_every=25", "--config.eval.batch_size=256")
# The learning curve of the sample-efficiency figure: greedy val_unseen SR every DAgger iteration.
CURVE = ("--config.eval.every=1",)
EXPERT_FRACTIONS = (0.5, 0.7, 0.9)  # and 1.0, Table 1's runs (paper Sec. 4.4)
METRICS = ("tl", "ne", "osr", "sr", "spl")
DTW_METRICS = ("ndtw", "sdtw")  # read where the eval records them (Table 2)
TABLE2_METRICS = ("ne", "sr", "spl", "ndtw", "sdtw")  # the paper's Table 2 columns
EVAL_SPLITS = ("val_seen", "val_unseen")  # what the Findings read (test: experiments.protocol)
RESAMPLES = 10000  # the bootstrap's resamples behind each finding
NO_RECORDS = "inconclusive (no per-episode records)"
_HEAD = {"tl": "TL", "ne": "NE↓", "osr": "OSR↑", "sr": "SR↑", "spl": "SPL↑", "ndtw": "nDTW↑",
         "sdtw": "SDTW↑"}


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


# --- result parsers ------------------------------------------------------------------------------

def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def parse_train(workdir: Path) -> dict | None:
    """`experiments.train`'s eval_<split>.json -> {split: {metric: value}} (fractions, metres);
    nDTW and SDTW too where the aggregate has them; and "records": {split: the per-episode
    scalar records of episodes_<split>.jsonl.gz} where the run wrote them (runs of before it
    did have aggregates only)."""
    out: dict = {}
    records = {}
    for split in EVAL_SPLITS:
        rec = _read_json(workdir / f"eval_{split}.json")
        if rec is not None:
            agg = rec["aggregate"]
            out[split] = {k: float(agg[k]) for k in METRICS + DTW_METRICS if k in agg}
            path = stats.records_path(workdir, split)
            if path.exists():
                try:
                    records[split] = stats.read_records(path)
                except stats.StatsError:
                    pass  # a broken file counts as none: the finding says so
    if records:
        out["records"] = records
    return out or None


def parse_tiaw(workdir: Path) -> dict | None:
    """tiaw_analysis's JSON -> {mode: {source: (mean, std) of lambda over the paths}}."""
    rec = _read_json(workdir / "tiaw.json")
    if rec is None:
        return None
    return {mode: {src: _mean_std(r["lambda"]) for src, r in per.items()}
            for mode, per in rec["per_episode"].items()}


def parse_alignment(workdir: Path) -> dict | None:
    """instruction_alignment's JSON -> {split: {"<speaker>/<mode>/<lexical|structural>_<metric>":
    value (0-100)}, "failures": {"<speaker>/<mode>": count}}."""
    rec = _read_json(workdir / "alignment.json")
    if rec is None:
        return None
    cells = {f"{row}/{group}_{k}": float(v) for row, m in rec["metrics"].items()
             for group in ("lexical", "structural") for k, v in m[group].items()}
    return {rec["split"]: cells, "paths": rec["paths"],
            "failures": {row: m["failures"] for row, m in rec["metrics"].items()}}


def parse_pairs(workdir: Path) -> dict | None:
    """benchmark --what=pairs's JSON -> {method: {"tps": ..., "aps": ...}}."""
    rec = _read_json(workdir / "benchmarks.json")
    if rec is None:
        return None
    out = {}
    for section in rec.values():
        for row in section.get("rows", []):
            if row.get("stage") == "pairs" and row.get("status") == "ok":
                out[row["policy"]] = {"tps": row["rate_median"], "aps": row["rate_min"]}
    return out or None


def parse_figure(name: str) -> Callable[[Path], dict | None]:
    """experiments.figures's JSON `<name>_*.json` in the run folder -> that JSON and the PNG's
    path."""
    def parse(workdir: Path) -> dict | None:
        found = sorted(workdir.glob(f"{name}_*.json"))
        rec = _read_json(found[0]) if found else None
        if rec is None:
            return None
        return rec | {"png_path": str(found[0].with_suffix(".png"))}

    return parse


def _mean_std(xs: Sequence[float]) -> tuple[float, float]:
    n = len(xs)
    if n == 0:
        return math.nan, math.nan
    m = sum(xs) / n
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / n)  # ddof 0, as the trainer's


# --- findings ------------------------------------------------------------------------------------

def _fmt(ms: tuple[float, float], scale: float = 1.0, digits: int = 2) -> str:
    m, s = ms
    if math.isnan(m):
        return "-"
    return f"{scale * m:.{digits}f} ± {scale * s:.{digits}f}"


def seed_stats(records: Sequence[dict | None], split: str, key: str) -> tuple[float, float]:
    vals = [r[split][key] for r in records if r and split in r]
    return _mean_std(vals)


def claim(text: str, ours: tuple[float, float], theirs: tuple[float, float], what: str,
          scale: float = 1.0, digits: int = 2) -> str:
    """A finding's line from aggregates only (no per-episode records: BLEU over the paths, TIAW's
    mean and std, a timing): 'not run', or inconclusive, since no test can be made from a
    mean and a spread (issue 42); the numbers are shown."""
    verdict = "not run" if any(math.isnan(x) for x in (*ours, *theirs)) else NO_RECORDS
    return (f"**{verdict}**: {text} ({what} {_fmt(ours, scale, digits)} against "
            f"{_fmt(theirs, scale, digits)})")


def _episode_records(runs: Sequence[dict | None], split: str) -> list[dict] | None:
    """The per-episode records of the runs (seeds) that evaluated `split`; None where one of
    them has aggregates only."""
    present = [r for r in runs if r and split in r]
    if not present or any(split not in r.get("records", {}) for r in present):
        return None
    return [x for r in present for x in r["records"][split]]


def claim_runs(text: str, ours: Sequence[dict | None], theirs: Sequence[dict | None],
               split: str, key: str, what: str, scale: float = 100.0, digits: int = 2,
               names: tuple[str, str] = ("ours", "theirs"), margin: float = 0.0) -> str:
    """A finding's line from the runs (seeds) of two arms: the paired hierarchical bootstrap
    of the difference of their mean `key` on `split` (`stats.bootstrap_diff`: seeds, houses,
    paths within house; seeds paired by index where both arms have the same seeds), its 95%
    interval deciding held / did not hold / inconclusive. Without per-episode records (runs of
    before they were written) it is inconclusive; with fewer than two seeds on a side too (no
    seed variance)."""
    ms_a, ms_b = seed_stats(ours, split, key), seed_stats(theirs, split, key)
    shown = f"{what} {_fmt(ms_a, scale, digits)} against {_fmt(ms_b, scale, digits)}"
    n = (sum(1 for r in ours if r and split in r), sum(1 for r in theirs if r and split in r))
    if min(n) == 0:
        return f"**not run**: {text} ({shown})"
    ra, rb = _episode_records(ours, split), _episode_records(theirs, split)
    if ra is None or rb is None:
        return f"**{NO_RECORDS}**: {text} ({shown})"
    higher = key not in stats.LOWER_IS_BETTER
    try:
        a, b = stats.arm_from_records(names[0], ra), stats.arm_from_records(names[1], rb)
        comp = stats.bootstrap_diff(a, b, key, paired_seeds=a.seeds == b.seeds,
                                    resamples=RESAMPLES)
    except stats.StatsError as e:
        return f"**not compared ({e})**: {text} ({shown})"
    verdict = stats.verdict(comp, higher, margin)
    if min(n) < 2 and verdict in ("held", "did not hold"):
        verdict = f"inconclusive ({min(n)} seed(s) on a side: no seed variance)"
    scale_diff = 1.0 if key in ("tl", "ne") else 100.0
    return (f"**{verdict}**: {text} ({shown}; difference "
            f"{stats.format_comparison(comp, scale_diff, digits)})")


# --- the paper suite -----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Setup:
    preset: str
    seeds: tuple[int, ...] = (0, 1, 2)
    data_dir: str = ""  # empty: the suite builds it (the run assets/data)
    device: str = "cpu"  # benchmark's --device
    # Table 6's LVLM backbones: local Qwen-VL checkpoint directories (none can be fetched here)
    lvlm_models: tuple[str, ...] = ()


TABLE1_METHODS = (  # (row, config, Phi-Nav overrides)
    ("CMA-D", "cma_dagger", False),
    ("CMA-D w/ Φ-Nav", "cma_dagger_phinav", True),
    ("CMA-D-P-A", "cma_pm_dagger_aug", False),
    ("CMA-D-P-A w/ Φ-Nav", "cma_pm_dagger_aug", True),
)
TABLE1_ETP_METHODS = (  # (row, config, Phi-Nav); Phi-Nav: the narrator speaker, navclip's TIAW
    ("ETP-SS", "etp_scheduled_sampling", False),
    ("ETP-SS w/ Φ-Nav", "etp_scheduled_sampling_phinav", True),
)
TABLE5_LAMBDAS = (  # (row, overrides); None: etp_scheduled_sampling_phinav's default (TIAW-dagger)
    ("λ = 0.1", ("--config.phinav.lambda_mode=fixed", "--config.phinav.fixed_lambda=0.1")),
    ("λ = 1.0", ("--config.phinav.lambda_mode=fixed", "--config.phinav.fixed_lambda=1.0")),
    ("TIAW", ("--config.phinav.lambda_mode=tiaw",)),
    ("TIAW†", None),  # Table 1's ETP-SS w/ Phi-Nav runs themselves (TABLE1_ETP_PHINAV), shared
)
# Table 6 (the speaker's backbone) on ETP-SS + Phi-Nav: the narrator row is Table 1's ETP-SS w/
# Phi-Nav runs (shared); the learned speaker trained on the 4-view panoramic frames of this
# agent's hindsight video (its own asset); one row per local LVLM checkpoint (--lvlm_models).
TABLE6_NARRATOR = "narrator (privileged, in context)"
TABLE6_LEARNED = "learned (in-project, 4 views)"
TABLE6_SPEAKER = "table6/assets/speaker_pano"
TABLE6_LEARNED_RUNS = "table6/learned"  # the learned row's run-name prefix
ASSET_REFS = (("speaker", "assets/speaker"), ("navclip", "assets/navclip"))
# Table 2 (RxR-CE): its own dataset (`build_dataset --style=rxr`: fine-grained instructions of
# about 110 words over the same kind of houses), navclip and waypoint predictor trained on it,
# and the ETP runs with the nDTW teacher (RxR's paths are not shortest paths).
RXR_DATA, RXR_NAVCLIP, RXR_WAYPOINTS = "table2/assets/data", "table2/assets/navclip", \
    "table2/assets/waypoints"
RXR_REFS = (("data", RXR_DATA), ("waypoints", RXR_WAYPOINTS))
RXR_TEACHER = ("--config.etp.teacher=ndtw",)
WAYPOINTS_REF = ("waypoints", "assets/waypoints")


def _data_refs(s: Setup) -> tuple[tuple[str, str], ...]:
    return () if s.data_dir else (("data", "assets/data"),)


def _data(s: Setup) -> str:
    return s.data_dir or "{data}/data"


def _train_args(s: Setup, config: str, phinav: bool, seed: int, extra: Sequence[str] = (),
                sizes: Sequence[str] = ()) -> tuple[str, ...]:
    args = ["experiments.train", f"--config=experiments/configs/{config}.py:{s.preset}",
            "--workdir={workdir}", f"--config.data_dir={_data(s)}", f"--config.seed={seed}",
            "--config.trainer.progress_bar=False", *sizes]
    if phinav:
        args += ["--config.phinav.enabled=True", "--config.phinav.speaker=learned",
                 "--config.phinav.speaker_dir={speaker}", "--config.phinav.navclip_dir={navclip}"]
    return tuple(args) + tuple(extra)


NARRATOR = ("--config.phinav.speaker=narrator",)


def _etp_args(s: Setup, config: str, phinav: bool, seed: int, extra: Sequence[str] = (),
              sizes: Sequence[str] = (), speaker: Sequence[str] = NARRATOR) -> tuple[str, ...]:
    """A training run of the panoramic topological agent: the waypoint predictor of the run
    assets/waypoints; with Phi-Nav the `speaker` overrides (default the narrator: the suite's
    learned speaker, assets/speaker, is trained on monocular frames and refuses the panoramic
    video; Table 6 trains a 4-view one) and navclip's TIAW."""
    args = [*_train_args(s, config, False, seed, sizes=sizes),
            "--config.etp.waypoint_dir={waypoints}"]
    if phinav:
        args += ["--config.phinav.enabled=True", *speaker,
                 "--config.phinav.navclip_dir={navclip}"]
    return tuple(args) + tuple(extra)


def _etp_refs(s: Setup, phinav: bool) -> tuple[tuple[str, str], ...]:
    return _data_refs(s) + (WAYPOINTS_REF,) + ((("navclip", "assets/navclip"),) if phinav else ())


def _slug(row: str) -> str:
    return (row.lower().replace(" w/ φ-nav", "_phinav").replace("λ = ", "lambda")
            .replace("†", "_dagger").replace("-", "_").replace(" ", "_"))


# Table 1's ETP-SS w/ Phi-Nav runs (narrator in context, TIAW-dagger: the config's defaults) are
# also Table 3's in-context Nav. SPL cell and Table 5's TIAW-dagger row: one run, three tables.
TABLE1_ETP_PHINAV = f"table1_etp/{_slug(TABLE1_ETP_METHODS[1][0])}"  # their run-name prefix


def _lambda_runs(results: dict, row: str, extra) -> list:
    """The seeds of Table 5's `row` (`extra` None: the shared Table 1 runs)."""
    return _runs_of(results, TABLE1_ETP_PHINAV if extra is None else f"table5/{_slug(row)}")


def paper_suite(s: Setup) -> list[Experiment]:
    if s.preset not in PRESETS:
        raise SuiteError(f"unknown preset {s.preset!r}; known: {', '.join(PRESETS)}")
    r2r = s.preset == "r2r"
    width = "64" if r2r else "32"
    assets = []
    if not s.data_dir:
        assets.append(Run("assets/data", ("experiments.build_dataset", f"--preset={s.preset}",
                                          "--out_dir={workdir}/data", "--overwrite")))
    assets += [
        Run("assets/speaker", ("experiments.train_speaker", f"--data_dir={_data(s)}",
                               "--out={workdir}", *(R2R_SPEAKER if r2r else ())), _data_refs(s)),
        Run("assets/navclip", ("experiments.train_navclip", f"--data_dir={_data(s)}",
                               "--out={workdir}", *(R2R_NAVCLIP if r2r else ())), _data_refs(s)),
        Run("assets/waypoints", ("experiments.train_waypoints", f"--data_dir={_data(s)}",
                                 "--out={workdir}", f"--width={width}", f"--height={width}"),
            _data_refs(s)),
    ]
    refs = _data_refs(s) + ASSET_REFS
    # CMA-D with and without Phi-Nav record their learning curves (every DAgger iteration) for
    # the sample-efficiency figure; its panel (b) adds runs on a share of the expert episodes.
    curve_rows = TABLE1_METHODS[:2]
    t1 = tuple(Run(f"table1/{_slug(row)}/seed{seed}",
                   _train_args(s, config, phinav, seed, CURVE if (row, config, phinav)
                               in curve_rows else (), sizes=R2R_DAGGER if r2r else ()),
                   refs if phinav else _data_refs(s), parse_train)
               for row, config, phinav in TABLE1_METHODS for seed in s.seeds)
    fractions = tuple(Run(f"figure_sample/{_slug(row)}/f{round(100 * f)}/seed{seed}",
                          _train_args(s, config, phinav, seed,
                                      CURVE + (f"--config.expert.fraction={f}",),
                                      sizes=R2R_DAGGER if r2r else ()),
                          refs if phinav else _data_refs(s), parse_train)
                      for row, config, phinav in curve_rows for f in EXPERT_FRACTIONS
                      for seed in s.seeds)
    curve_runs = [r.name for r in t1 if r.name.split("/")[1] in ("cma_d", "cma_d_phinav")]
    curve_runs += [r.name for r in fractions]
    fig_sample = Run("figure_sample/figure", (
        "experiments.figures", "--what=sample_efficiency",
        "--runs=" + ",".join("{c%d}" % i for i in range(len(curve_runs))), "--out_dir={workdir}",
        f"--tag={s.preset}"), tuple((f"c{i}", n) for i, n in enumerate(curve_runs)),
        parse_figure("sample_efficiency"))
    phinav_runs = [r.name for r in t1 if r.name.split("/")[1] == "cma_d_phinav"]
    fig_tiaw = Run("figure_tiaw/figure", (
        "experiments.figures", "--what=tiaw_distribution",
        "--runs=" + ",".join("{p%d}" % i for i in range(len(phinav_runs))),
        "--out_dir={workdir}", f"--tag={s.preset}"),
        tuple((f"p{i}", n) for i, n in enumerate(phinav_runs)), parse_figure("tiaw_distribution"))
    fig_qual = Run("figure_qualitative/figure", (
        "experiments.figures", "--what=qualitative", "--runs={p0}", "--out_dir={workdir}",
        f"--tag={s.preset}"), (("p0", phinav_runs[0]),), parse_figure("qualitative"))
    etp_sizes = R2R_ETP_SS if r2r else ()
    rxr = dataclasses.replace(s, data_dir="")  # Table 2 builds its own dataset
    t2_assets = (
        Run(RXR_DATA, ("experiments.build_dataset", f"--preset={s.preset}", "--style=rxr",
                       "--out_dir={workdir}/data", "--overwrite")),
        Run(RXR_NAVCLIP, ("experiments.train_navclip", "--data_dir={data}/data",
                          "--out={workdir}", *(R2R_NAVCLIP if r2r else ())), (("data", RXR_DATA),)),
        Run(RXR_WAYPOINTS, ("experiments.train_waypoints", "--data_dir={data}/data",
                            "--out={workdir}", f"--width={width}", f"--height={width}"),
            (("data", RXR_DATA),)),
    )
    t2 = t2_assets + tuple(
        Run(f"table2/{_slug(row)}/seed{seed}",
            _etp_args(rxr, config, phinav, seed, RXR_TEACHER, etp_sizes),
            RXR_REFS + ((("navclip", RXR_NAVCLIP),) if phinav else ()), parse_train)
        for row, config, phinav in TABLE1_ETP_METHODS for seed in s.seeds)
    t1_etp = tuple(Run(f"table1_etp/{_slug(row)}/seed{seed}",
                       _etp_args(s, config, phinav, seed, sizes=etp_sizes), _etp_refs(s, phinav),
                       parse_train)
                   for row, config, phinav in TABLE1_ETP_METHODS for seed in s.seeds)
    shared = tuple(r for r in t1_etp if r.name.startswith(TABLE1_ETP_PHINAV + "/"))  # Tables 3, 5
    # Table 3's Nav. SPL column: ETP-SS + Phi-Nav (the paper's ablation agent) trained with the
    # narrator in each mode; in context it is Table 1's ETP-SS w/ Phi-Nav run itself (shared).
    t3_nav = tuple(Run(f"table3/nav_{mode}/seed{seed}",
                       _etp_args(s, "etp_scheduled_sampling_phinav", True, seed,
                                 (f"--config.phinav.mode={mode}",), etp_sizes),
                       _etp_refs(s, True), parse_train)
                   for mode in TABLE3_NAV_MODES for seed in s.seeds)
    t3 = tuple(Run(f"table3/alignment/seed{seed}",
                   ("experiments.instruction_alignment", f"--data_dir={_data(s)}",
                    "--split=val_unseen", "--speakers=narrator,learned", "--speaker_dir={speaker}",
                    f"--width={width}", f"--height={width}", f"--seed={seed}",
                    "--out={workdir}/alignment.json"),
                   _data_refs(s) + (("speaker", "assets/speaker"),), parse_alignment)
               for seed in s.seeds) + t3_nav + shared
    t4 = (Run("table4/tiaw", ("experiments.tiaw_analysis", f"--data_dir={_data(s)}",
                              "--navclip_dir={navclip}", f"--width={width}",
                              "--out={workdir}/tiaw.json"),
              _data_refs(s) + (("navclip", "assets/navclip"),), parse_tiaw),)
    t5 = tuple(Run(f"table5/{_slug(row)}/seed{seed}",
                   _etp_args(s, "etp_scheduled_sampling_phinav", True, seed, extra, etp_sizes),
                   _etp_refs(s, True), parse_train)
               for row, extra in TABLE5_LAMBDAS if extra is not None for seed in s.seeds) + shared
    t6_learned = tuple(
        Run(f"{TABLE6_LEARNED_RUNS}/seed{seed}",
            _etp_args(s, "etp_scheduled_sampling_phinav", True, seed, sizes=etp_sizes,
                      speaker=("--config.phinav.speaker=learned",
                               "--config.phinav.speaker_dir={speaker_pano}")),
            _etp_refs(s, True) + (("speaker_pano", TABLE6_SPEAKER),), parse_train)
        for seed in s.seeds)
    hf_device = "cuda" if s.device == "gpu" else "cpu"  # where transformers runs the LVLM
    t6_lvlm = tuple(
        Run(f"table6/{_lvlm_slug(model)}/seed{seed}",
            _etp_args(s, "etp_scheduled_sampling_phinav", True, seed, sizes=etp_sizes,
                      speaker=("--config.phinav.speaker=lvlm",
                               f"--config.phinav.lvlm_model={model}",
                               f"--config.phinav.hf_device={hf_device}")),
            _etp_refs(s, True), parse_train)
        for model in s.lvlm_models for seed in s.seeds)
    t6 = (Run(TABLE6_SPEAKER, ("experiments.train_speaker", f"--data_dir={_data(s)}",
                               "--out={workdir}", "--views=pano", *(R2R_SPEAKER if r2r else ())),
              _data_refs(s)),) + t6_learned + t6_lvlm + shared
    t7 = (Run("table7/pairs", ("experiments.benchmark", "--what=pairs", f"--device={s.device}",
                               f"--preset={s.preset}", f"--data_dir={_data(s)}",
                               "--speaker_dir={speaker}", "--navclip_dir={navclip}",
                               "--speakers=learned", "--budget_s=600",
                               f"--batch_sizes={256 if r2r else 32}", f"--width={width}",
                               f"--height={width}", "--out={workdir}/benchmarks.md",
                               "--json={workdir}/benchmarks.json"), refs, parse_pairs),)
    return [
        Experiment("assets", "The dataset, navclip, the learned speaker and the waypoint "
                   "predictor (prerequisites)", tuple(assets)),
        Experiment("table1", "Table 1: R2R-CE, DAgger (monocular CMA)", t1,
                   lambda r: render_table1(r, s.seeds), lambda r: findings_table1(r, s.seeds)),
        Experiment("table1_etp", "Table 1: R2R-CE, scheduled sampling (panoramic topological "
                   "agent, ETPNav-style)", t1_etp, lambda r: render_table1_etp(r, s.seeds),
                   lambda r: findings_table1_etp(r, s.seeds)),
        Experiment("table2", "Table 2: RxR-CE (RxR-style fine-grained instructions)", t2,
                   lambda r: render_table2(r, s.seeds), lambda r: findings_table2(r, s.seeds)),
        Experiment("table3", "Table 3: distributional alignment of generated instructions",
                   t3, lambda r: render_table3(r, s.seeds), lambda r: findings_table3(r, s.seeds)),
        Experiment("table4", "Table 4: mean TIAW with standard deviation", t4, render_table4,
                   findings_table4),
        Experiment("table5", "Table 5: the weighting of the hindsight loss (val_unseen)", t5,
                   lambda r: render_table5(r, s.seeds), lambda r: findings_table5(r, s.seeds)),
        Experiment("table6", "Table 6: the hindsight speaker's backbone", t6,
                   lambda r: render_table6(r, s.seeds, s.lvlm_models),
                   findings_table6),
        Experiment("table7", "Table 7: computational analysis (TPS, APS in 600 s)", t7,
                   render_table7, findings_table7),
        Experiment("figure_sample", "Figure: sample efficiency (CMA-D, val_unseen SR)",
                   fractions + (fig_sample,), render_sample, findings_sample),
        Experiment("figure_tiaw", "Figure: distribution of the alignment weights (CMA-D w/ "
                   "Φ-Nav's on-policy trajectories, Appendix B)", (fig_tiaw,),
                   lambda r: render_figure(r, "figure_tiaw/figure", "TIAW distribution")),
        Experiment("figure_qualitative", "Figure 3: trajectory-instruction alignment "
                   "(qualitative)", (fig_qual,),
                   lambda r: render_figure(r, "figure_qualitative/figure", "qualitative")),
    ]


SUITE_BUILDERS: dict[str, Callable[[Setup], list[Experiment]]] = {"paper": paper_suite}


def build_suite(suite: str, setup: Setup) -> list[Experiment]:
    if suite not in SUITE_BUILDERS:
        raise SuiteError(f"unknown suite {suite!r}; known: {', '.join(sorted(SUITE_BUILDERS))}")
    return SUITE_BUILDERS[suite](setup)


def select(experiments: list[Experiment], only: Sequence[str],
           runs: Sequence[str] = ()) -> list[Experiment]:
    """The experiments named in `only` (all when empty); with `runs` (fnmatch patterns of run
    names), only their runs that match one of them. The runs these reference are kept by the
    runner (`_all_runs`), and RESULTS.md still covers the whole suite."""
    known = [e.name for e in experiments]
    bad = [n for n in only if n not in known]
    if bad:
        raise SuiteError(f"unknown experiment(s) {', '.join(bad)}; known: {', '.join(known)}")
    chosen = [e for e in experiments if not only or e.name in only]
    if not runs:
        return chosen
    names = [r.name for e in chosen for r in e.runs]
    idle = [p for p in runs if not any(fnmatch.fnmatchcase(n, p) for n in names)]
    if idle:
        raise SuiteError(f"--runs: {', '.join(repr(p) for p in idle)} matches no run of "
                         f"{', '.join(e.name for e in chosen)} (runs are named like "
                         f"{names[0] if names else 'table1/cma_d/seed0'})")
    return [dataclasses.replace(e, runs=tuple(r for r in e.runs if any(
        fnmatch.fnmatchcase(r.name, p) for p in runs))) for e in chosen]


# --- rendering -----------------------------------------------------------------------------------

def _metric_cells(records: list, split: str, keys=METRICS) -> list[str]:
    return [_fmt(seed_stats(records, split, k), 1.0 if k in ("tl", "ne") else 100.0)
            for k in keys]


def _count(records: list, split: str) -> int:
    return sum(1 for r in records if r and split in r)


def _runs_of(results: dict, prefix: str) -> list:
    return [v for k, v in sorted(results.items()) if k.startswith(prefix + "/")]


def _table1_lines(results: dict, seeds, experiment: str, methods,
                  keys: Sequence[str] = METRICS) -> list[str]:
    """The layout of Tables 1 and 2 (every metric of `keys` on val_seen, then on val_unseen), a
    row per method."""
    head = "| Methods | " + " | ".join(f"{_HEAD[k]} (seen)" for k in keys) + " | " + \
        " | ".join(f"{_HEAD[k]} (unseen)" for k in keys) + " |"
    lines = [head, "|" + " --- |" * (1 + 2 * len(keys))]
    for row, _, _ in methods:
        recs = _runs_of(results, f"{experiment}/{_slug(row)}")
        n = sum(r is not None for r in recs)
        lines.append(f"| {row} ({n}/{len(seeds)} seeds) | "
                     + " | ".join(_metric_cells(recs, "val_seen", keys)
                                  + _metric_cells(recs, "val_unseen", keys)) + " |")
    return lines


def render_table1(results: dict, seeds) -> str:
    return ("\n".join(_table1_lines(results, seeds, "table1", TABLE1_METHODS))
            + "\n\nMean ± std over seeds (ddof 0); TL and NE in metres.")


def render_table1_etp(results: dict, seeds) -> str:
    return ("\n".join(_table1_lines(results, seeds, "table1_etp", TABLE1_ETP_METHODS))
            + "\n\nThe panoramic topological agent (4-view RGB-D panoramas, learned waypoints, a "
            "topological map) trained with scheduled sampling; Φ-Nav with the narrator speaker "
            "on the panoramic hindsight video and navclip's TIAW. Mean ± std over seeds (ddof 0); "
            "TL and NE in metres.")


def findings_table1(results: dict, seeds) -> list[str]:
    out = []
    for base, ours in (("CMA-D", "CMA-D w/ Φ-Nav"), ("CMA-D-P-A", "CMA-D-P-A w/ Φ-Nav")):
        rb = _runs_of(results, f"table1/{_slug(base)}")
        ro = _runs_of(results, f"table1/{_slug(ours)}")
        for split in ("val_unseen", "val_seen"):
            out.append(claim_runs(f"Φ-Nav raises {base}'s {split} SR (Table 1)", ro, rb, split,
                                  "sr", "SR", names=(ours, base)))
    return out


def findings_table1_etp(results: dict, seeds) -> list[str]:
    base = _runs_of(results, f"table1_etp/{_slug('ETP-SS')}")
    ours = _runs_of(results, f"table1_etp/{_slug('ETP-SS w/ Φ-Nav')}")
    out = [claim_runs(f"Φ-Nav raises ETP-SS's {split} SR (Table 1)", ours, base, split, "sr",
                      "SR", names=("ETP-SS w/ Φ-Nav", "ETP-SS"))
           for split in ("val_unseen", "val_seen")]
    cma = _runs_of(results, f"table1/{_slug('CMA-D')}")  # "not run" unless table1 ran too
    out.append(claim_runs("the scheduled-sampling topological agent beats CMA-D on val_unseen "
                          "SR (ETPNav vs CMA in Table 1)", base, cma, "val_unseen", "sr", "SR",
                          names=("ETP-SS", "CMA-D")))
    return out


def render_table2(results: dict, seeds) -> str:
    """Table 2's layout: NE, SR, SPL, nDTW, SDTW on val_seen, then on val_unseen."""
    lines = _table1_lines(results, seeds, "table2", TABLE1_ETP_METHODS, TABLE2_METRICS)
    return ("\n".join(lines) + "\n\nThe panoramic topological agent on the `--style=rxr` dataset "
            "(fine-grained instructions, several times R2R's length, that name the turns and "
            "landmarks along the path), its teacher the waypoint that best follows the reference "
            "path (nDTW), its navclip and waypoint predictor trained on that dataset; Φ-Nav with "
            "the narrator in context, so its hindsight instructions imitate the fine-grained "
            "examples. Mean ± std over seeds (ddof 0); NE in metres.")


def findings_table2(results: dict, seeds) -> list[str]:
    base = _runs_of(results, f"table2/{_slug('ETP-SS')}")
    ours = _runs_of(results, f"table2/{_slug('ETP-SS w/ Φ-Nav')}")
    return [claim_runs(f"Φ-Nav raises ETP-SS's {split} {name} on RxR-style instructions "
                       "(Table 2)", ours, base, split, key, name,
                       names=("ETP-SS w/ Φ-Nav", "ETP-SS"))
            for split in ("val_unseen", "val_seen") for key, name in (("sr", "SR"),
                                                                       ("ndtw", "nDTW"))]


TABLE3_SPEAKERS = (("Narrator", "narrator"), ("Learned", "learned"))
TABLE3_MODES = (("Zero-shot", "zero_shot"), ("Template", "template"),
                ("Expert-In-Context", "in_context"))
TABLE3_CELLS = tuple(f"{g}_{k}" for g in ("lexical", "structural")
                     for k in ("bleu1", "bleu4", "rouge_l"))
TABLE3_NAV_MODES = ("zero_shot", "template")  # in_context: Table 1's ETP-SS w/ Phi-Nav runs


def _nav_runs(results: dict, mode: str) -> list:
    """The seeds of ETP-SS + Phi-Nav trained with the narrator in `mode` (Table 3's Nav. SPL)."""
    return _runs_of(results, TABLE1_ETP_PHINAV if mode == "in_context"
                    else f"table3/nav_{mode}")


def render_table3(results: dict, seeds) -> str:
    recs = _runs_of(results, "table3/alignment")
    n = sum(r is not None for r in recs)
    lines = ["| Speaker | Methods | BLEU-1↑ (lex.) | BLEU-4↑ (lex.) | ROUGE-L↑ (lex.) | "
             "BLEU-1↑ (struct.) | BLEU-4↑ (struct.) | ROUGE-L↑ (struct.) | Nav. SPL↑ |",
             "|" + " --- |" * (3 + len(TABLE3_CELLS))]
    nav_n = []
    for name, speaker in TABLE3_SPEAKERS:
        for row, mode in TABLE3_MODES:
            if (speaker, mode) == ("learned", "template"):
                cells = ["n/a"] * len(TABLE3_CELLS)
            else:
                cells = [_fmt(seed_stats(recs, "val_unseen", f"{speaker}/{mode}/{c}"))
                         for c in TABLE3_CELLS]
            if speaker == "narrator":
                nav = _nav_runs(results, mode)
                nav_n.append(f"{_count(nav, 'val_unseen')}/{len(seeds)} {row.lower()}")
                cells.append(_fmt(seed_stats(nav, "val_unseen", "spl"), 100.0))
            else:
                cells.append("n/a")
            lines.append(f"| {name} | {row} | " + " | ".join(cells) + " |")
    return ("\n".join(lines) + f"\n\nval_unseen expert paths, one generated instruction per "
            "path scored against all of the path's instructions; lexical on the words, "
            "structural on spaCy POS-tag sequences; 0-100 (the paper prints 0-1); the in-context "
            "example is a train instruction of another path. Mean ± std over "
            f"{n}/{len(seeds)} seeds (examples and sampling). The learned speaker has no template "
            "mode. Nav. SPL: val_unseen SPL of ETP-SS + Φ-Nav (the paper's ablation agent) "
            "trained with the narrator in that mode (in context: Table 1's ETP-SS w/ Φ-Nav "
            f"runs), mean ± std over seeds ({', '.join(nav_n)}); the learned speaker is trained "
            "on monocular frames and does not describe this agent's panoramic video (n/a).")


def findings_table3(results: dict, seeds) -> list[str]:
    recs = _runs_of(results, "table3/alignment")
    out = []
    for name, speaker in TABLE3_SPEAKERS:
        for group, label in (("lexical", "lexical"), ("structural", "structural (POS)")):
            key = f"{group}_bleu4"
            ours = f"{speaker}/in_context/{key}"
            base = f"{speaker}/zero_shot/{key}"
            out.append(claim(f"{name} speaker: expert-in-context instructions are closer to the "
                             f"ground-truth distribution than zero-shot ones, {label} BLEU-4 "
                             "(Table 3)", seed_stats(recs, "val_unseen", ours),
                             seed_stats(recs, "val_unseen", base), "BLEU-4"))
    ours, base = _nav_runs(results, "in_context"), _nav_runs(results, "zero_shot")
    out.append(claim_runs("Training with expert-in-context hindsight instructions gives a "
                          "higher val_unseen SPL than with zero-shot ones (Table 3, narrator, "
                          "ETP-SS + Φ-Nav)", ours, base, "val_unseen", "spl", "SPL",
                          names=("in context", "zero-shot")))
    return out


TABLE4_SOURCES = (("Expert Reference", "reference"), ("Zero-Shot", "zero-shot"),
                  ("Expert-In-Context", "narrator h=0"))
TABLE4_MODES = (("TIAW", "tiaw"), ("TIAW†", "tiaw_landmark"))


def _tiaw(rec: dict | None, mode: str, src: str) -> tuple[float, float]:
    try:
        return tuple(rec[mode][src])
    except (TypeError, KeyError):
        return math.nan, math.nan


def render_table4(results: dict) -> str:
    rec = results.get("table4/tiaw")
    lines = ["| | " + " | ".join(h for h, _ in TABLE4_SOURCES) + " |",
             "|" + " --- |" * (1 + len(TABLE4_SOURCES))]
    for row, mode in TABLE4_MODES:
        lines.append(f"| {row} | " + " | ".join(_fmt(_tiaw(rec, mode, src), digits=3)
                                                for _, src in TABLE4_SOURCES) + " |")
    return ("\n".join(lines) + "\n\nMean lambda ± std over the val_unseen paths; Expert-In-Context"
            " is the narrator in context (h = 0). TIAW† takes the landmark nouns.")


def findings_table4(results: dict) -> list[str]:
    rec = results.get("table4/tiaw")
    out = []
    for row, mode in TABLE4_MODES:
        out.append(claim(f"{row}: expert-in-context text scores above zero-shot text (Table 4)",
                         _tiaw(rec, mode, "narrator h=0"), _tiaw(rec, mode, "zero-shot"),
                         "lambda", digits=3))
        out.append(claim(f"{row}: expert references score above expert-in-context text "
                         "(Table 4)", _tiaw(rec, mode, "reference"),
                         _tiaw(rec, mode, "narrator h=0"), "lambda", digits=3))
    return out


def _ablation_lines(rows, seeds, head: str) -> list[str]:
    """The layout of Tables 5 and 6 (TL, NE, SR, SPL on val_unseen): a line per (row, the row's
    records), the seeds found of those asked."""
    keys = ("tl", "ne", "sr", "spl")
    lines = [f"| {head} | " + " | ".join(_HEAD[k] for k in keys) + " |",
             "|" + " --- |" * (1 + len(keys))]
    for row, recs in rows:
        n = sum(r is not None for r in recs)
        lines.append(f"| {row} ({n}/{len(seeds)} seeds) | "
                     + " | ".join(_metric_cells(recs, "val_unseen", keys)) + " |")
    return lines


def render_table5(results: dict, seeds) -> str:
    lines = _ablation_lines([(row, _lambda_runs(results, row, extra))
                             for row, extra in TABLE5_LAMBDAS], seeds, "Method")
    return ("\n".join(lines) + "\n\nETP-SS + Φ-Nav (narrator speaker on the panoramic hindsight "
            "video, navclip's TIAW), the panoramic topological agent of the paper's ablations; "
            "val_unseen, mean ± std over seeds.")


def findings_table5(results: dict, seeds) -> list[str]:
    recs = {row: _lambda_runs(results, row, extra) for row, extra in TABLE5_LAMBDAS}
    ours = recs.pop("TIAW†")
    return [claim_runs(f"TIAW† gives a higher val_unseen SR than {row} (Table 5)", ours, other,
                       "val_unseen", "sr", "SR", names=("TIAW†", row))
            for row, other in recs.items()]


def _lvlm_slug(model: str) -> str:
    """A run-name part for a local LVLM checkpoint directory: lvlm_<its folder name>."""
    name = Path(model.rstrip("/")).name.lower()
    return "lvlm_" + "".join(c if c.isalnum() else "_" for c in name)


def _table6_rows(lvlm_models) -> list[tuple[str, str]]:
    """(row, run-name prefix) of Table 6, the narrator's being Table 1's shared runs."""
    return ([(TABLE6_NARRATOR, TABLE1_ETP_PHINAV), (TABLE6_LEARNED, TABLE6_LEARNED_RUNS)]
            + [(f"lvlm {Path(m.rstrip('/')).name}", f"table6/{_lvlm_slug(m)}")
               for m in lvlm_models])


def render_table6(results: dict, seeds, lvlm_models=()) -> str:
    lines = _ablation_lines([(row, _runs_of(results, prefix))
                             for row, prefix in _table6_rows(lvlm_models)], seeds, "Speaker")
    note = ("ETP-SS + Φ-Nav (the panoramic agent of the paper's ablations, navclip's TIAW†) "
            "with each hindsight speaker; val_unseen, mean ± std over seeds. The paper compares "
            "Qwen-VL sizes (3B, 7B, 8B); its counterpart here orders speakers by how faithful "
            "they can be: the narrator reads the simulator's truth along the path, the learned "
            "encoder-decoder sees only the 4-view frames.")
    if not lvlm_models:
        note += (" No Qwen-VL rows: no LVLM weights can be fetched here; pass local checkpoint "
                 "directories with --lvlm_models=DIR,DIR (each a row, speaker=lvlm).")
    return "\n".join(lines) + "\n\n" + note


def findings_table6(results: dict) -> list[str]:
    narrator = _runs_of(results, TABLE1_ETP_PHINAV)
    learned = _runs_of(results, TABLE6_LEARNED_RUNS)
    return [claim_runs("the stronger speaker trains the better navigator: the privileged "
                       "narrator's hindsight instructions give a higher val_unseen SR than the "
                       "learned speaker's (Table 6: the weakest backbone is weakest on every "
                       "metric)", narrator, learned, "val_unseen", "sr", "SR",
                       names=("narrator", "learned"))]


def render_table7(results: dict) -> str:
    rec = results.get("table7/pairs") or {}
    lines = ["| Method | TPS↑ | APS↑ |", "| --- | --- | --- |"]
    for row, key in (("CMA-D", "baseline"), ("w/ Φ-Nav (learned speaker)", "phinav/learned")):
        r = rec.get(key)
        lines.append(f"| {row} | " + (f"{r['tps']:.2f} | {r['aps']:.2f}" if r else "- | -")
                     + " |")
    return "\n".join(lines) + "\n\nPairs made per second of DAgger's collection in 600 s."


def findings_table7(results: dict) -> list[str]:
    rec = results.get("table7/pairs") or {}
    out = []
    for key, name in (("tps", "TPS"), ("aps", "APS")):
        ours = (rec["phinav/learned"][key], 0.0) if "phinav/learned" in rec else (math.nan,) * 2
        base = (rec["baseline"][key], 0.0) if "baseline" in rec else (math.nan,) * 2
        out.append(claim("Φ-Nav makes more pairs per second than the baseline (Table 7, one "
                         "timing each)", ours, base, name))
    return out


def _png(rec: dict, title: str) -> str:
    """The figure as Markdown, its path relative to RESULTS.md (OUT/runs/... -> runs/...; a
    relative path, as `collect` writes them, is kept)."""
    if not Path(rec["png_path"]).is_absolute():
        return f"![{title}]({Path(rec['png_path']).as_posix()})"
    parts = Path(rec["png_path"]).parts
    # OUT's own "runs" is the last one (OUT itself may lie under a folder of that name)
    last = len(parts) - 1 - parts[::-1].index("runs") if "runs" in parts else 0
    return f"![{title}]({Path(*parts[last:]).as_posix()})"


def render_figure(results: dict, run_name: str, title: str) -> str:
    rec = results.get(run_name)
    return _png(rec, title) if rec else "(not run yet)"


def render_sample(results: dict) -> str:
    rec = results.get("figure_sample/figure")
    if not rec:
        return "(not run yet)"
    steps = next(iter(rec["curves"].values()))["steps"]
    lines = [_png(rec, "sample efficiency"), "",
             "| method | " + " | ".join(f"SR at iteration {t}" for t in steps) + " |",
             "|---" * (1 + len(steps)) + "|"]
    for method, c in rec["curves"].items():
        lines.append(f"| {method} ({len(c['seeds'])} seeds) | " + " | ".join(
            f"{m:.2f} ± {sd:.2f}" for m, sd in zip(c["mean"], c["std"])) + " |")
    fracs = sorted({k for rows in rec["best"].values() for k in rows}, key=float)
    lines += ["", "| method | " + " | ".join(f"best SR, {100 * float(k):g}% expert data"
                                              for k in fracs) + " |", "|---" * (1 + len(fracs))
              + "|"]
    for method, rows in rec["best"].items():
        lines.append(f"| {method} | " + " | ".join(
            f"{rows[k]['mean']:.2f} ± {rows[k]['std']:.2f}" if k in rows else "-"
            for k in fracs) + " |")
    return "\n".join(lines)


def findings_sample(results: dict) -> list[str]:
    q = (results.get("figure_sample/figure") or {}).get("phinav_90_vs_baseline_100")
    if not q:
        return ["**not run**: Φ-Nav with 90% of the expert data reaches the baseline's best SR "
                "with 100% (Sec. 4.4)"]
    return [claim("Φ-Nav with 90% of the expert data reaches the baseline's best SR with 100% "
                  "(Sec. 4.4; best val_unseen SR over the learning curve)",
                  (q["phinav_90_mean"], q["phinav_90_std"]),
                  (q["baseline_100_mean"], q["baseline_100_std"]), "best SR")]


def render_results(experiments: list[Experiment], results: dict, header: str = "",
                   per_experiment: dict[str, dict] | None = None, tail: str = "") -> str:
    """RESULTS.md: Findings, then the tables, then what is skipped and why, then `tail`.
    `per_experiment`: {experiment name: its own results} where they differ from `results`
    (`collect`)."""
    def res(e: Experiment) -> dict:
        return (per_experiment or {}).get(e.name, results)

    parts = ["# Reproducing Φ-Nav", ""]
    if header:
        parts += [header, ""]
    parts += ["## Findings", ""]
    for e in experiments:
        if e.findings and not e.skipped:
            parts += [f"- {f}" for f in e.findings(res(e))]
    parts += ["", "Each claim compares two arms by a paired hierarchical bootstrap of the "
              "difference of their mean metric (`phinav_jax.evaluation.stats`, "
              f"{RESAMPLES} resamples: seeds, then houses and the paths within each house, the "
              "same episodes for both arms): it *held* when the 95% interval of the difference "
              "lies above 0 in the paper's direction, *did not hold* when it lies below, and is "
              "*inconclusive* when it spans 0, or when a run kept aggregates only (no "
              "per-episode records: no test can be made from a mean and a spread). The intervals "
              "are per claim on the development splits, not corrected for multiplicity; the "
              "pre-registered claims on the untouched test split, with Holm over the primary "
              "ones, are `python -m experiments.protocol`'s.", ""]
    for e in experiments:
        if e.render and not e.skipped:
            parts += [f"## {e.title}", "", e.render(res(e)), ""]
    skipped = [e for e in experiments if e.skipped]
    if skipped:
        parts += ["## Skipped", ""] + [f"- **{e.title}** ({e.name}): {e.skipped}" for e in skipped]
    if tail:
        parts += ["", tail]
    return "\n".join(parts) + "\n"


# --- the runner ----------------------------------------------------------------------------------

def device_name(workdir: Path) -> str:
    """The device the run used: the trainer's run.json where it wrote one, else the GPU that
    nvidia-smi names, else the CPU. (Not jax.devices(): the runner must not take the GPU.)"""
    rec = _read_json(workdir / "run.json")
    if rec and rec.get("device"):
        return str(rec["device"])
    if shutil.which("nvidia-smi"):
        q = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                           capture_output=True, text=True)
        if q.returncode == 0 and q.stdout.strip():
            return q.stdout.strip().splitlines()[0]
    return f"cpu ({provenance.host_cpu()}, {os.cpu_count()} cores)"


@dataclasses.dataclass
class Located:
    folder: Path
    state: str  # "done" (skip), "resume" (interrupted: run again), "new"
    warnings: list[str]


def _run_folders(base: Path):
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
    for folder in _run_folders(base):
        for marker, state in ((DONE, "done"), (STARTED, "resume")):
            rec = _read_json(folder / marker)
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
        done = [rec for n in shown if n in folders if (rec := _read_json(folders[n] / DONE))]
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


# --- collecting finished runs from several suite folders ----------------------------------------

SEED = re.compile(r"/seed(\d+)$")


def _finished(source: Path, run: Run) -> tuple[Path, dict] | None:
    """The folder of `source` holding `run` finished with this suite's command (its own or a
    sibling `<name>.N`; the one finished last where several are), and its done.json."""
    found = []
    for folder in _run_folders(source / "runs" / run.name):
        if not folder.exists():
            break
        rec = _read_json(folder / DONE)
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
            rec = _read_json(d / "runs" / name / DONE)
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
            _one_code(e, {n: (f, rec) for n, (_, f, rec) in chosen.items() if runs[n].parse})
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


def _code_of(rec: dict) -> str:
    """A done.json's code fingerprint, or its commit where it predates the fingerprint."""
    return f"code {rec['code']}" if rec.get("code") else f"commit {rec.get('commit')}"


def _one_code(e: Experiment, arms: dict[str, tuple[Path, dict]]) -> None:
    """Refuses an experiment whose claims would compare arms run by different code: every run
    its findings read must have one code fingerprint (`provenance.code_version()`; the commit
    for a record of before it). Their configs are this suite's already (`_finished`)."""
    codes: dict[str, tuple[str, Path]] = {}
    for name, (folder, rec) in sorted(arms.items()):
        codes.setdefault(_code_of(rec), (name, folder))
    if len(codes) > 1:
        (c1, (n1, f1)), (c2, (n2, f2)) = list(codes.items())[:2]
        raise SuiteError(f"--collect: {e.name}'s claims would compare arms run by different "
                         f"code: {n1} ({c1}, {f1}) and {n2} ({c2}, {f2}); rerun one part at the "
                         "other's code, or collect them into separate reports")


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


# --- command line --------------------------------------------------------------------------------

def define_flags() -> None:
    """The flags, defined only when this runs as a script: the tests import several experiment
    modules into one process, and absl refuses a flag name defined twice."""
    flags.DEFINE_string("suite", "paper", f"Suite to run, of {', '.join(SUITES)}.")
    flags.DEFINE_string("preset", "small", f"Size, of {', '.join(PRESETS)}.")
    flags.DEFINE_string("out_dir", None, "Folder of the runs and RESULTS.md.")
    flags.DEFINE_list("only", [], "Experiments to run (default: all).")
    flags.DEFINE_list("collect", [], "Write OUT/RESULTS.md from the runs finished in these "
                      "suite folders (run in parts at several commits), running nothing.")
    flags.DEFINE_list("runs", [], "Of those, only the runs whose names match one of these "
                      "fnmatch patterns (e.g. 'table3/alignment/*'), and the runs they need.")
    flags.DEFINE_bool("dry_run", False, "Print the plan (each run's state and command) only.")
    flags.DEFINE_string("data_dir", "", "A built dataset to use (default: build one into "
                        "OUT/runs/assets/data/data, as the run assets/data).")
    flags.DEFINE_list("seeds", ["0", "1", "2"], "Seeds of the training runs.")
    flags.DEFINE_enum("device", "cpu", ["cpu", "gpu"], "benchmark's --device (Table 7); with "
                      "gpu, Table 6's LVLM speakers run on cuda.")
    flags.DEFINE_list("lvlm_models", [], "Local Qwen-VL checkpoint directories, one Table 6 row "
                      "each (the lvlm speaker; none can be fetched here).")
    flags.mark_flag_as_required("out_dir")


def lvlm_models(dirs: Sequence[str]) -> tuple[str, ...]:
    """--lvlm_models as absolute paths: each must be a directory with a config.json (a
    transformers checkpoint), and no two may share a folder name (the row and run names)."""
    out = []
    for d in dirs:
        path = Path(d).expanduser().resolve()
        if not (path / "config.json").is_file():
            raise SuiteError(f"--lvlm_models: {d!r} is not a transformers checkpoint directory "
                             f"(no {path / 'config.json'})")
        out.append(str(path))
    slugs = [_lvlm_slug(m) for m in out]
    if len(set(slugs)) != len(slugs):
        raise SuiteError(f"--lvlm_models: two checkpoints share a folder name ({', '.join(dirs)}); "
                         "rename one")
    return tuple(out)


def main(argv):
    del argv
    f = flags.FLAGS
    try:
        if not f.seeds or not all(s.lstrip("-").isdigit() for s in f.seeds):
            raise SuiteError(f"--seeds must be integers, got {','.join(f.seeds)!r}")
        setup = Setup(f.preset, tuple(int(s) for s in f.seeds),
                      os.path.abspath(f.data_dir) if f.data_dir else "", f.device,
                      lvlm_models(f.lvlm_models))
        full = build_suite(f.suite, setup)
        if f.collect:
            if f.only or f.runs or f.dry_run:
                raise SuiteError("--collect runs nothing: it takes no --only, --runs or "
                                 "--dry_run")
            collect(full, f.collect, os.path.abspath(f.out_dir))
            return
        chosen = select(full, f.only, f.runs)
        run_suite(chosen, os.path.abspath(f.out_dir), dry_run=f.dry_run, full=full)
    except (SuiteError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    define_flags()
    app.run(main)
