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
its commit. This package is left out of the hash (RUNNER_FILES): it writes the commands, which the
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

The package, bottom first: `suite` (Run, Experiment, the run folders' markers), `parsers` (a run's
result files to a record), `findings` (the claims and their bootstrap), `arms` (the table rows
and run names that the plan and the report share), `report` (RESULTS.md: the tables in the
paper's layout and the Findings), `plan` (the paper suite: its runs and commands),
`fingerprints` (which code and config made a run folder), `runner` (run, resume or skip each
run), `collect` (one report from several suite folders), then `cli` and `__main__`.
"""

