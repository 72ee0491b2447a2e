"""The Markdown of each benchmark stage: its table (one row per measurement), the notes under it,
and the whole section with its provenance line."""

from __future__ import annotations

from experiments.benchmark.output import SECTION_MARK

ENV_COLUMNS = ("stage", "views", "caster", "batch", "resolution", "env-steps/s (median)", "min",
               "compile s", "device", "commit")
RENDER_COLUMNS = ("stage", "views", "caster", "batch", "resolution", "Mrays/s (median)", "min",
                  "Mrays/s/core", "vs C", "vs C per core", "geom ids = C", "compile s", "device",
                  "commit")
POLICY_COLUMNS = ("stage", "views", "policy", "batch", "resolution", "steps", "rate (median)",
                  "min", "samples/s", "compile s", "devices", "scaling", "device", "commit")
PAIRS_COLUMNS = ("stage", "views", "method", "chunk", "resolution", "rollout steps", "TPS",
                 "APS", "rollouts/s", "compile s", "device", "commit")
SPEAKER_COLUMNS = ("stage", "views", "speaker", "batch", "resolution", "instr/s generate (median)",
                   "min", "render+context s", "generate s", "instr/s end to end", "failures",
                   "compile s", "device", "commit")
TIAW_COLUMNS = ("stage", "views", "scorer", "batch", "resolution", "frames", "items/s (median)",
                "min", "render s", "spaCy s", "encode s", "tiaw s", "compile s", "device", "commit")
PHINAV_COLUMNS = ("stage", "views", "method", "chunk", "resolution", "rollout steps",
                  "env-steps/s", "updates/s", "TPS", "APS", "steps/episode", "collect %",
                  "host %", "update %", "vs target (GPU)", "compile s", "device", "commit")
ROOFLINE_COLUMNS = ("caster", "batch", "geoms tested/ray", "FLOP/ray", "bytes/ray", "FLOP/byte",
                    "GFLOP/s", "% peak FP32", "GB/s", "% peak BW", "device", "commit")
JOB_COLUMNS = ("stage", "config", "cache", "wall s", "start-up s", "setup s", "init s",
               "collect s", "host s", "update s", "checkpoint s", "eval s", "compile s",
               "programs", "cache hits", "cache misses", "device", "commit")
JOB_PARTS = ("startup_s", "setup_s", "init_s", "collect_s", "host_s", "update_s",
             "checkpoint_s", "eval_s")


def cell(x, digits: int = 1) -> str:
    """A table cell: thousands grouped, `digits` decimals, and two significant digits for a
    nonzero value that those decimals would show as 0 (a slow caster's Mrays/s per core)."""
    if x is None:
        return "-"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if x != 0 and abs(x) < 0.5 * 10.0 ** -digits:
        return f"{x:.2g}"
    return f"{x:.{digits}f}"


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.2g}%"


def format_stage_table(what: str, rows: list[dict], meta: dict) -> str:
    """The Markdown table of a speaker, tiaw or phinav stage, or the render stage's roofline."""
    columns = {"speaker": SPEAKER_COLUMNS, "tiaw": TIAW_COLUMNS, "phinav": PHINAV_COLUMNS,
               "roofline": ROOFLINE_COLUMNS}[what]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    tail = [meta["device"], meta["commit"]]
    for r in rows:
        if what == "roofline":
            if "flops_per_ray" not in r:
                continue
            cells = [r["caster"], str(r["batch"]), cell(r["geoms_tested_per_ray"]),
                     cell(r["flops_per_ray"]), cell(r["bytes_per_ray"]),
                     cell(r["arith_intensity"]), cell(r["gflops"], 2), _pct(r["flops_frac"]),
                     cell(r["gbs"], 2), _pct(r["bytes_frac"])]
            lines.append("| " + " | ".join(cells + tail) + " |")
            continue
        label = r[{"speaker": "speaker", "tiaw": "scorer", "phinav": "policy"}[what]]
        head = [r["stage"], r["views"], label, str(r["batch"]), r["resolution"]]
        if what == "tiaw":
            head.append(str(r.get("frames", "-")))
        if what == "phinav":
            head.append(str(r.get("steps", "-")))
        if r["status"] != "ok":
            mid = [r["status"]] + ["-"] * (len(columns) - len(head) - len(tail) - 1)
        elif what == "speaker":
            mid = [cell(r["rate_median"]), cell(r["rate_min"]), f"{r['render_s']:.3f}",
                   f"{r['generate_s']:.3f}", cell(r["end_to_end_per_s"]), str(r["failures"]),
                   cell(r["compile_s"])]
        elif what == "tiaw":
            sec = lambda k: "-" if k not in r else f"{r[k]:.4f}"  # noqa: E731
            mid = [cell(r["rate_median"]), cell(r["rate_min"]), sec("render_s"),
                   sec("spacy_s"), sec("encode_s"), sec("tiaw_s"), cell(r["compile_s"])]
        else:
            per_episode = r["env_steps"] / r["episodes"] if r.get("episodes") else None
            mid = [cell(r["env_steps_per_s"]), cell(r["updates_per_s"], 2), cell(r["tps"], 2),
                   cell(r["aps"]), cell(per_episode, 1), f"{100 * r['collect_share']:.0f}",
                   f"{100 * r['host_share']:.0f}", f"{100 * r['update_share']:.0f}",
                   "; ".join(r["targets"]) or "-", cell(r["compile_s"])]
        lines.append("| " + " | ".join(head + mid + tail) + " |")
    return "\n".join(lines)


def stage_notes(what: str, rows: list[dict], meta: dict) -> list[str]:
    """The text under a speaker, tiaw, phinav or render section's table (the render stage's
    roofline table with its notes)."""
    if what == "speaker":
        return [f"instr/s = batch / seconds of `speakers.base.speak` on `batch` recorded "
                f"trajectories (ground-truth paths of {meta['data_dir']}'s train split, up to "
                f"{meta['train_steps']} steps) in context (one expert example each, through "
                "`training.phinav.requests`); `render+context s`: re-rendering both paths' "
                "frames on the device (speakers that read pixels) and building the requests; "
                "end to end = batch / (render+context + generate). `learned (untrained)`: a "
                "freshly initialised speaker (no --speaker_dir), its jitted sampling of the "
                "paper's settings generating to its max length; lvlm: the checkpoint named."]
    if what == "tiaw":
        return ["pairs/s of TIAW's scoring stage (Eqs. 2-5) on `batch` recorded trajectories "
                f"(ground-truth paths of {meta['data_dir']}, `frames` steps padded) with their "
                "instructions as I_H: spaCy's landmark nouns (parsed afresh each run, on the "
                "host), navclip's embeddings of frames, sentence and up to 8 landmarks (one "
                "jitted program, 64 trajectories at a time), and the vmapped jnp `tiaw` "
                "(`batched_tiaw`, jitted); the frames' re-rendering on the device is timed apart "
                "(`render s`, not in the rate). `jnp tiaw only`: the jitted `batched_tiaw` alone "
                "on random embeddings of the same shapes. `(untrained)`: no --navclip_dir, a "
                "freshly initialised navclip of the default architecture."]
    if what == "phinav":
        return ["Whole DAgger iterations with the real `Trainer` (beta = 0.5, the preset's "
                f"CMA and update batch, data {meta['data_dir']}): each collects two chunks of "
                "`chunk` episodes (Stage 1 on the device; the host's buffer entries and, with "
                "Phi-Nav, Stage 2 (speaker, spaCy, TIAW with navclip, or lambda 1 without one) "
                "of chunk 1 while chunk 2 rolls out), then "
                f"{meta['updates']} updates from the buffer; {meta['iterations']} timed "
                "iterations after a compiling one (shapes first met later compile within the "
                "timing). env-steps/s = executed steps / wall of the iterations; TPS / APS as "
                "in the pairs stage, over the same wall (updates included); steps/episode = "
                "executed steps per rollout of the timed iterations (each method's own policy "
                "after the compiling iteration's updates: a policy that stops sooner executes "
                "fewer steps, so APS follows its episodes' length); collect % = "
                "collection wall less the host stage, host % = inside `Trainer.add_expert` and `Trainer.add_hindsight`, "
                "update % = the updates. Targets (issue 5, for the GPU): CMA-DAgger rollouts "
                "plus updates >= 30,000 env-steps/s; Phi-Nav with the learned speaker APS >= "
                "35,000 and TPS >= 500. `(untrained)`: a freshly initialised learned speaker."]
    if what == "render":
        source = next((r["peak_source"] for r in rows if "peak_source" in r), None)
        if source is None:
            return []
        peak = next(r for r in rows if "peak_source" in r)
        fl = "n/a" if not peak["peak_flops"] else f"{peak['peak_flops'] / 1e12:.3g} TFLOP/s"
        bw = "n/a" if not peak["peak_bytes"] else f"{peak['peak_bytes'] / 1e12:.3g} TB/s"
        return ["", "Roofline of the `house` and `fast` casters (`phinav_jax/sim/roofline.py`: "
                "FLOPs counted from the intersection tests' code per primitive, the geoms each "
                "ray actually tests in the batch's scenes, and the compulsory bytes per ray: "
                "direction in, hit out, the geom table per view; a lower bound of the traffic). "
                f"Peaks: FP32 {fl}, memory {bw} ({source}).", "",
                format_stage_table("roofline", rows, meta)]
    return []


def format_job_table(rows: list[dict], meta: dict) -> str:
    """The job stage's table: one row per cache state, seconds of each part of the job."""
    lines = ["| " + " | ".join(JOB_COLUMNS) + " |", "|" + "---|" * len(JOB_COLUMNS)]
    for r in rows:
        cells = [r["stage"], f"`{r['config']}`", r["cache"], cell(r["wall_s"])]
        cells += [cell(r.get(k)) for k in JOB_PARTS]
        cells += [cell(r["compile_s"]), str(r["programs"]), str(r["cache_hits"]),
                  str(r["cache_misses"]), meta["device"], meta["commit"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_table(what: str, rows: list[dict], meta: dict) -> str:
    """The Markdown table of one stage's rows."""
    if what == "job":
        return format_job_table(rows, meta)
    if what in ("speaker", "tiaw", "phinav"):
        return format_stage_table(what, rows, meta)
    columns = {"env": ENV_COLUMNS, "render": RENDER_COLUMNS, "pairs": PAIRS_COLUMNS}.get(
        what, POLICY_COLUMNS)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        head = [r["stage"], r["views"], r.get("caster", r.get("policy")), str(r["batch"]),
                r["resolution"]]
        tail = [meta["device"], meta["commit"]]
        if what in ("rollout", "train", "pairs"):
            head.append(str(r["steps"]))
        if r["status"] != "ok":
            mid = [r["status"]] + ["-"] * (len(columns) - len(head) - len(tail) - 1)
        elif what == "env":
            mid = [cell(r["steps_per_s_median"]), cell(r["steps_per_s_min"]),
                   cell(r["compile_s"])]
        elif what == "pairs":
            mid = [f"{cell(r['rate_median'], 2)} TPS", f"{cell(r['rate_min'], 1)} APS",
                   f"{cell(r['samples_per_s'], 2)} rollouts/s", cell(r["compile_s"])]
        elif what in ("rollout", "train"):
            digits = 3 if what == "train" else 1
            mid = [f"{cell(r['rate_median'], digits)} {r['unit']}", cell(r["rate_min"], digits),
                   cell(r["samples_per_s"]), cell(r["compile_s"]), str(r.get("devices", 1)),
                   cell(r.get("scaling"), 2)]
        else:
            mega = lambda x: None if x is None else x / 1e6  # noqa: E731
            mid = [cell(mega(r["rays_per_s_median"]), 2), cell(mega(r["rays_per_s_min"]), 2),
                   cell(mega(r["rays_per_s_per_core"]), 2), cell(r.get("vs_c"), 2),
                   cell(r.get("vs_c_per_core"), 2),
                   cell(None if "geom_agreement" not in r else 100 * r["geom_agreement"], 2)
                   + ("%" if "geom_agreement" in r else ""), cell(r["compile_s"])]
        lines.append("| " + " | ".join(head + mid + tail) + " |")
    return "\n".join(lines)


def format_section(what: str, rows: list[dict], meta: dict, key: str | None = None) -> str:
    """One device + stage section: marker, heading, provenance line, table and notes."""
    key = key or f"{meta['device']}/{what}"
    host = f"host {meta['host_cpu']}, {meta['cpu_count']} CPU cores"
    if meta["platform"] != meta["device"]:
        host = f"{meta['platform']}, {host}"
    lines = [
        f"{SECTION_MARK} {key} -->",
        f"## {key.split('/', 1)[1]} on {meta['device']} ({host}), {meta['date'][:10]}",
        "",
        f"`{meta['command']}`",
        "",
        f"jax {meta['jax_version']}, commit {meta['commit']}, preset {meta['preset']} "
        f"({meta['houses']} houses cycled over the batch, {meta['geoms']} geom slots, grid "
        f"{meta['grid_shape'][0]}x{meta['grid_shape'][1]}), timed runs per row: "
        f"{meta['repeats']} after a warm-up run, compile time excluded from the rates; other "
        f"processes kept {cell(meta['other_cores'], 2)} of the {meta['cpu_count']} cores busy "
        "on average during this stage (/proc/stat).",
        "",
        format_table(what, rows, meta),
        "",
    ]
    if what == "job":  # no houses or timed repeats: the job's own processes
        lines[5] = (f"jax {meta['jax_version']}, commit {meta['commit']}, data "
                    f"{meta['data_dir']}; other processes kept {cell(meta['other_cores'], 2)} of "
                    f"the {meta['cpu_count']} cores busy on average during this stage "
                    "(/proc/stat).")
    if what in ("speaker", "tiaw", "phinav"):
        lines += stage_notes(what, rows, meta)
    elif what == "job":
        lines.append(
            f"Each row is one `python -m experiments.train` process ({rows[0]['command']}, "
            "with the workdir and cache folder of that row), the first on an empty persistent "
            "compilation cache, the second on the cache the first filled. start-up = the "
            "process's wall less `train_and_evaluate`'s (interpreter, imports, jax); setup = "
            "config, data and trainer; init, collect (rollouts on the device, less the host's "
            "part), host (buffer adds and Stage 2, batch assembly), update, checkpoint: "
            "`Trainer.timings`, each with its programs' first-call compile; eval = the "
            "evaluation splits. compile = jax's lowering and XLA's compile (or, on a hit, the "
            "cache's load) summed over the process's programs (tracing, not in it, is in "
            "run.json's `compile.trace_s`); it overlaps the parts.")
    elif what == "pairs":
        lines.append(f"TPS / APS (paper Appendix C): trajectory-instruction and action-"
                     f"instruction pairs made per second by DAgger's collection (beta = 0.5, the "
                     f"`small` CMA, data {meta['data_dir']}) in {meta['budget_s']:.0f} s after "
                     "a compiling round; Phi-Nav adds a hindsight pair per rollout (the "
                     "narrator in context, TIAW with navclip), its Stage 2 run on the host "
                     "while the device rolls out the next chunk. The paper measures 600 s.")
    elif what == "rollout":
        lines.append(f"steps/s = batch x {meta['steps']} steps / seconds of one call of the "
                     "jitted Stage 1 rollout (`training.rollout.make_rollout`, beta = 0.5, "
                     f"caster {meta['caster']}): the CMA policy, the expert, the env and its "
                     "camera in one `lax.scan`; instructions of 30-80 random tokens.")
    elif what == "train":
        lines.append("updates/s of the jitted training update (`training.update.make_update`) "
                     "on a batch of `batch` episodes x `steps` time steps: every pose "
                     "re-rendered, the teacher-forced replay, the inflection-weighted loss, its "
                     "gradient and Adam; samples/s = updates/s x batch x steps. The update "
                     "donates its state, which each run feeds back.")
    elif what == "env":
        lines.append(f"env-steps/s = batch x {meta['steps']} steps / seconds of one jitted "
                     "`lax.scan` over jit(vmap(step)) (a fixed FORWARD-heavy action pattern); "
                     "`min` is the slowest run.")
    else:
        lines.append("Rays/s of one jit(vmap(env.cast)) call over the batch; `(scan)`: "
                     f"{meta['steps']} such casts in one jitted `lax.scan` (as in a rollout; the "
                     "cameras nudged 1 um per cast so the cast cannot be hoisted); `mujoco C`: a "
                     "Python loop making one `mj_multiRay` call per env and view (forward "
                     "kinematics done beforehand, normals off). Per core: JAX's rate divided by "
                     f"os.cpu_count() = {meta['cpu_count']} (its thread count on CPU), the C "
                     "call on one thread. `geom ids = C`: pixels whose hit geom equals MuJoCo's.")
        lines += stage_notes(what, rows, meta)
    return "\n".join(lines) + "\n"

