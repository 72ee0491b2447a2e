"""The paper suite's arms by name: the rows of each table and the run-name prefixes that both the
plan (which runs them) and the report (which reads them back) use."""

from __future__ import annotations

from pathlib import Path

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
TABLE3_NAV_MODES = ("zero_shot", "template")  # in_context: Table 1's ETP-SS w/ Phi-Nav runs


def slug(row: str) -> str:
    return (row.lower().replace(" w/ φ-nav", "_phinav").replace("λ = ", "lambda")
            .replace("†", "_dagger").replace("-", "_").replace(" ", "_"))


# Table 1's ETP-SS w/ Phi-Nav runs (narrator in context, TIAW-dagger: the config's defaults) are
# also Table 3's in-context Nav. SPL cell and Table 5's TIAW-dagger row: one run, three tables.
TABLE1_ETP_PHINAV = f"table1_etp/{slug(TABLE1_ETP_METHODS[1][0])}"  # their run-name prefix


def runs_of(results: dict, prefix: str) -> list:
    return [v for k, v in sorted(results.items()) if k.startswith(prefix + "/")]


def lambda_runs(results: dict, row: str, extra) -> list:
    """The seeds of Table 5's `row` (`extra` None: the shared Table 1 runs)."""
    return runs_of(results, TABLE1_ETP_PHINAV if extra is None else f"table5/{slug(row)}")


def lvlm_slug(model: str) -> str:
    """A run-name part for a local LVLM checkpoint directory: lvlm_<its folder name>."""
    name = Path(model.rstrip("/")).name.lower()
    return "lvlm_" + "".join(c if c.isalnum() else "_" for c in name)


def table6_rows(lvlm_models) -> list[tuple[str, str]]:
    """(row, run-name prefix) of Table 6, the narrator's being Table 1's shared runs."""
    return ([(TABLE6_NARRATOR, TABLE1_ETP_PHINAV), (TABLE6_LEARNED, TABLE6_LEARNED_RUNS)]
            + [(f"lvlm {Path(m.rstrip('/')).name}", f"table6/{lvlm_slug(m)}")
               for m in lvlm_models])
