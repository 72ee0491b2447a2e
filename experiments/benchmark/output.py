"""The benchmark's files: the key of each stage's section, and the Markdown and JSON files where a
run replaces its own sections and keys (refusing files it did not write)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from experiments.benchmark.harness import BenchConfig
from phinav_jax.data.r2r_format import atomic_write_bytes, write_report

MD_TITLE = ("# Benchmarks\n\nWritten by `python -m experiments.benchmark` (see its docstring); "
            "a run replaces only the section of its own device and stage.\n")
SECTION_MARK = "<!-- benchmark:"

# Stages whose host work includes spaCy's landmark parses: with `--landmark_workers` > 1 their
# section is a separate one (key suffix /spacy-xN), so both measurements stay side by side.
LANDMARK_STAGES = ("tiaw", "pairs", "phinav")
# Stages that run the learned speaker: a non-default `--speaker_batch` gets its own section too.
SPEAKER_STAGES = ("speaker", "pairs", "phinav")


def section_key(device: str, what: str, views: str = "mono", caster: str = "house") -> str:
    """Sections and JSON keys: device/stage, plus the env's views and caster when not the
    default."""
    variant = "" if what != "env" or (views, caster) == ("mono", "house") else f"/{views}-{caster}"
    return f"{device}/{what}{variant}"


def stage_key(cfg: BenchConfig, device: str, what: str) -> str:
    """The section/JSON key of one stage run with `cfg`: `section_key`, plus the policy and
    resolution of a non-default rollout/train run and the spaCy processes of a landmark stage."""
    key = section_key(device, what, cfg.views, cfg.caster)
    if what in ("rollout", "train") and (cfg.policy, cfg.resolution) != ("full", "64x64"):
        key += f"/{cfg.policy}-{cfg.resolution}"
    if what == "train" and cfg.replay != BenchConfig.replay:
        key += f"/replay-{cfg.replay}"  # beside the default replay's rows
    if what in LANDMARK_STAGES and cfg.landmark_workers > 1:  # beside the one-process rows
        key += f"/spacy-x{cfg.landmark_workers}"
    if what in SPEAKER_STAGES and cfg.speaker_batch != BenchConfig.speaker_batch:
        key += f"/speaker-b{cfg.speaker_batch}"  # beside the default batch's rows
    if what == "job":  # one section per job config (and data)
        name = Path(cfg.job_config.split(":")[0]).stem
        size = cfg.job_config.split(":")[1] if ":" in cfg.job_config else "small"
        key += f"/{name}-{size}/{Path(cfg.data_dir).name}"
    return key


class OutputError(ValueError):
    """An --out or --json that names a file this benchmark did not write."""


def check_outputs(md: str | os.PathLike, js: str | os.PathLike) -> None:
    """Refuses, before any stage runs, output files that are not the benchmark's own.

    Args:
      md: the Markdown file to update ("-": none).
      js: the JSON file to update ("-": stdout).

    Raises:
      OutputError: naming the file and the fix.
    """
    if str(md) != "-" and str(js) != "-" and os.path.abspath(md) == os.path.abspath(js):
        raise OutputError(f"--out and --json are the same file {md}; give two files")
    if str(md) != "-":
        _check_markdown(Path(md))
    if str(js) != "-":
        _read_json_object(Path(js))


def _check_markdown(path: Path) -> str:
    """The text of an existing benchmark Markdown file (MD_TITLE when absent)."""
    if not path.exists():
        return MD_TITLE
    if not path.is_file():
        raise OutputError(f"--out={path}: not a file; give a Markdown file to write")
    text = path.read_text(errors="replace")
    if not text.startswith(MD_TITLE.split("\n")[0]):
        raise OutputError(f"--out={path}: exists and is not a benchmark file (it does not start "
                          f"with {MD_TITLE.splitlines()[0]!r}); give a new file or one this "
                          "benchmark wrote")
    return text


def _read_json_object(path: Path) -> dict:
    """The object of an existing benchmark JSON file ({} when absent)."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise OutputError(f"--json={path}: exists and is not a benchmark JSON file "
                          f"({type(e).__name__}); give a new file or one this benchmark wrote") from e
    if not isinstance(data, dict):
        raise OutputError(f"--json={path}: exists and is not a benchmark JSON file (not an "
                          "object); give a new file or one this benchmark wrote")
    return data


def update_markdown(path: str | os.PathLike, key: str, section: str) -> None:
    """Replaces the section marked `key` (or appends it), keeping every other section; a path
    of "-" writes nothing."""
    if str(path) == "-":
        return
    path = Path(path)
    text = _check_markdown(path)
    head, *parts = text.split(f"\n{SECTION_MARK} ")
    sections = [f"{SECTION_MARK} {p}".rstrip("\n") + "\n" for p in parts]
    marker = f"{SECTION_MARK} {key} -->"
    found = False
    for i, s in enumerate(sections):
        if s.splitlines()[0] == marker:
            sections[i], found = section, True
    if not found:
        sections.append(section)
    out = head.rstrip("\n") + "\n\n" + "\n".join(sections)
    atomic_write_bytes(path, out.encode())


def update_json(path: str | os.PathLike, key: str, record: dict) -> None:
    """Sets `record` under `key` in the JSON object at `path`, keeping the other keys; a path
    of "-" prints {key: record} instead."""
    if str(path) == "-":
        print(json.dumps({key: record}, sort_keys=True, indent=1, default=str))
        return
    path = Path(path)
    data = _read_json_object(path)
    data[key] = record
    write_report(path, data, sort_keys=True)

