"""The paper suite's plan: every run (an existing script's command line, with its sizes per preset
and the runs it references) of each table and figure, and the selection of a part of it."""

from __future__ import annotations

import dataclasses
import fnmatch
from typing import Callable, Sequence

from experiments.reproduce.arms import (
    TABLE1_ETP_METHODS,
    TABLE1_ETP_PHINAV,
    TABLE1_METHODS,
    TABLE3_NAV_MODES,
    TABLE5_LAMBDAS,
    TABLE6_LEARNED_RUNS,
    TABLE6_SPEAKER,
    lvlm_slug,
    slug,
)
from experiments.reproduce.parsers import (
    parse_alignment,
    parse_figure,
    parse_pairs,
    parse_tiaw,
    parse_train,
)
from experiments.reproduce.report import (
    findings_sample,
    findings_table1,
    findings_table1_etp,
    findings_table2,
    findings_table3,
    findings_table4,
    findings_table5,
    findings_table6,
    findings_table7,
    render_figure,
    render_sample,
    render_table1,
    render_table1_etp,
    render_table2,
    render_table3,
    render_table4,
    render_table5,
    render_table6,
    render_table7,
)
from experiments.reproduce.suite import PRESETS, Experiment, Run, SuiteError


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


@dataclasses.dataclass(frozen=True)
class Setup:
    preset: str
    seeds: tuple[int, ...] = (0, 1, 2)
    data_dir: str = ""  # empty: the suite builds it (the run assets/data)
    device: str = "cpu"  # benchmark's --device
    # Table 6's LVLM backbones: local Qwen-VL checkpoint directories (none can be fetched here)
    lvlm_models: tuple[str, ...] = ()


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
    t1 = tuple(Run(f"table1/{slug(row)}/seed{seed}",
                   _train_args(s, config, phinav, seed, CURVE if (row, config, phinav)
                               in curve_rows else (), sizes=R2R_DAGGER if r2r else ()),
                   refs if phinav else _data_refs(s), parse_train)
               for row, config, phinav in TABLE1_METHODS for seed in s.seeds)
    fractions = tuple(Run(f"figure_sample/{slug(row)}/f{round(100 * f)}/seed{seed}",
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
        Run(f"table2/{slug(row)}/seed{seed}",
            _etp_args(rxr, config, phinav, seed, RXR_TEACHER, etp_sizes),
            RXR_REFS + ((("navclip", RXR_NAVCLIP),) if phinav else ()), parse_train)
        for row, config, phinav in TABLE1_ETP_METHODS for seed in s.seeds)
    t1_etp = tuple(Run(f"table1_etp/{slug(row)}/seed{seed}",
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
    t5 = tuple(Run(f"table5/{slug(row)}/seed{seed}",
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
        Run(f"table6/{lvlm_slug(model)}/seed{seed}",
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
