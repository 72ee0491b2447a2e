"""The command line of `python -m experiments.reproduce`: its flags, --lvlm_models' check and
`main`."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Sequence

from absl import flags

from experiments.reproduce.arms import lvlm_slug
from experiments.reproduce.collect import collect
from experiments.reproduce.plan import Setup, build_suite, select
from experiments.reproduce.runner import run_suite
from experiments.reproduce.suite import PRESETS, SUITES, SuiteError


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
    slugs = [lvlm_slug(m) for m in out]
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
