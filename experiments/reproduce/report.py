"""RESULTS.md: the Findings, the tables in the paper's layout (mean +- std over seeds) and the
figures, from {run name: record}."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

from experiments.reproduce.arms import (
    TABLE1_ETP_METHODS,
    TABLE1_ETP_PHINAV,
    TABLE1_METHODS,
    TABLE5_LAMBDAS,
    TABLE6_LEARNED_RUNS,
    lambda_runs,
    runs_of,
    slug,
    table6_rows,
)
from experiments.reproduce.findings import RESAMPLES, claim, claim_runs, fmt, seed_stats
from experiments.reproduce.parsers import METRICS
from experiments.reproduce.suite import Experiment

TABLE2_METRICS = ("ne", "sr", "spl", "ndtw", "sdtw")  # the paper's Table 2 columns
_HEAD = {"tl": "TL", "ne": "NE↓", "osr": "OSR↑", "sr": "SR↑", "spl": "SPL↑", "ndtw": "nDTW↑",
         "sdtw": "SDTW↑"}


def _metric_cells(records: list, split: str, keys=METRICS) -> list[str]:
    return [fmt(seed_stats(records, split, k), 1.0 if k in ("tl", "ne") else 100.0)
            for k in keys]


def _count(records: list, split: str) -> int:
    return sum(1 for r in records if r and split in r)


def _table1_lines(results: dict, seeds, experiment: str, methods,
                  keys: Sequence[str] = METRICS) -> list[str]:
    """The layout of Tables 1 and 2 (every metric of `keys` on val_seen, then on val_unseen), a
    row per method."""
    head = "| Methods | " + " | ".join(f"{_HEAD[k]} (seen)" for k in keys) + " | " + \
        " | ".join(f"{_HEAD[k]} (unseen)" for k in keys) + " |"
    lines = [head, "|" + " --- |" * (1 + 2 * len(keys))]
    for row, _, _ in methods:
        recs = runs_of(results, f"{experiment}/{slug(row)}")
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
        rb = runs_of(results, f"table1/{slug(base)}")
        ro = runs_of(results, f"table1/{slug(ours)}")
        for split in ("val_unseen", "val_seen"):
            out.append(claim_runs(f"Φ-Nav raises {base}'s {split} SR (Table 1)", ro, rb, split,
                                  "sr", "SR", names=(ours, base)))
    return out


def findings_table1_etp(results: dict, seeds) -> list[str]:
    base = runs_of(results, f"table1_etp/{slug('ETP-SS')}")
    ours = runs_of(results, f"table1_etp/{slug('ETP-SS w/ Φ-Nav')}")
    out = [claim_runs(f"Φ-Nav raises ETP-SS's {split} SR (Table 1)", ours, base, split, "sr",
                      "SR", names=("ETP-SS w/ Φ-Nav", "ETP-SS"))
           for split in ("val_unseen", "val_seen")]
    cma = runs_of(results, f"table1/{slug('CMA-D')}")  # "not run" unless table1 ran too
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
    base = runs_of(results, f"table2/{slug('ETP-SS')}")
    ours = runs_of(results, f"table2/{slug('ETP-SS w/ Φ-Nav')}")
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


def _nav_runs(results: dict, mode: str) -> list:
    """The seeds of ETP-SS + Phi-Nav trained with the narrator in `mode` (Table 3's Nav. SPL)."""
    return runs_of(results, TABLE1_ETP_PHINAV if mode == "in_context"
                    else f"table3/nav_{mode}")


def render_table3(results: dict, seeds) -> str:
    recs = runs_of(results, "table3/alignment")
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
                cells = [fmt(seed_stats(recs, "val_unseen", f"{speaker}/{mode}/{c}"))
                         for c in TABLE3_CELLS]
            if speaker == "narrator":
                nav = _nav_runs(results, mode)
                nav_n.append(f"{_count(nav, 'val_unseen')}/{len(seeds)} {row.lower()}")
                cells.append(fmt(seed_stats(nav, "val_unseen", "spl"), 100.0))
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
    recs = runs_of(results, "table3/alignment")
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
        lines.append(f"| {row} | " + " | ".join(fmt(_tiaw(rec, mode, src), digits=3)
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
    lines = _ablation_lines([(row, lambda_runs(results, row, extra))
                             for row, extra in TABLE5_LAMBDAS], seeds, "Method")
    return ("\n".join(lines) + "\n\nETP-SS + Φ-Nav (narrator speaker on the panoramic hindsight "
            "video, navclip's TIAW), the panoramic topological agent of the paper's ablations; "
            "val_unseen, mean ± std over seeds.")


def findings_table5(results: dict, seeds) -> list[str]:
    recs = {row: lambda_runs(results, row, extra) for row, extra in TABLE5_LAMBDAS}
    ours = recs.pop("TIAW†")
    return [claim_runs(f"TIAW† gives a higher val_unseen SR than {row} (Table 5)", ours, other,
                       "val_unseen", "sr", "SR", names=("TIAW†", row))
            for row, other in recs.items()]


def render_table6(results: dict, seeds, lvlm_models=()) -> str:
    lines = _ablation_lines([(row, runs_of(results, prefix))
                             for row, prefix in table6_rows(lvlm_models)], seeds, "Speaker")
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
    narrator = runs_of(results, TABLE1_ETP_PHINAV)
    learned = runs_of(results, TABLE6_LEARNED_RUNS)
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
