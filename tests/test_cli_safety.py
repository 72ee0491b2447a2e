"""The command-line entry points lose nothing and say what is wrong in one line (issue 39).

Each test is one defect of the issue: a folder that is not a dataset is never deleted (main,
build_dataset, `--overwrite`), the benchmark writes only where it is told, a failed `train`
start leaves no config.json that would refuse the corrected command, a run's paths work from
any directory, and bad input is one `error:` line without mujoco's warp lines. None of them
trains; the evaluation on another dataset is in tests/test_experiments.py (it needs a run).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.configs import cma_dagger
from phinav_jax.data import builder
from phinav_jax.data.presets import get_preset
from phinav_jax.training import run as run_mod
from tests.conftest import build_tiny

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments/configs/cma_dagger.py"


def cli(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """`python -m <args>` from `cwd`, the checkout on the path, on the CPU."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    """The single line of stderr, which must be an `error:` line (no traceback, no noise)."""
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert "Failed to import" not in proc.stdout + proc.stderr  # mujoco-mjx's warp lines
    return lines[0]


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


# 1. DATA LOSS


@pytest.mark.slow
def test_main_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    mine = tmp_path / "data"
    (mine / "small").mkdir(parents=True)
    (mine / "notes.txt").write_text("keep me")
    (mine / "small" / "x.bin").write_bytes(b"\x00\x01")
    before = _snapshot(mine)
    proc = cli("experiments.main", f"--data_dir={mine}", "--train=False")
    assert proc.returncode == 1
    err = one_error_line(proc)
    assert f"--data_dir={mine}" in err and "not a dataset" in err and "new or empty" in err
    assert _snapshot(mine) == before and sorted(p.name for p in tmp_path.iterdir()) == ["data"]


@pytest.mark.slow
def test_build_dataset_onto_an_existing_folder_is_one_line(tmp_path):
    data = build_tiny(tmp_path / "tiny")
    before = _snapshot(data)
    proc = cli("experiments.build_dataset", "--preset=tiny", f"--out_dir={data}")
    assert proc.returncode == 1
    err = one_error_line(proc)
    assert str(data) in err and "--overwrite" in err
    other = tmp_path / "other"
    other.mkdir()
    (other / "mine.txt").write_text("keep me")
    proc = cli("experiments.build_dataset", "--preset=tiny", f"--out_dir={other}", "--overwrite")
    assert proc.returncode == 1
    assert "not a dataset" in one_error_line(proc)
    assert (other / "mine.txt").read_text() == "keep me" and _snapshot(data) == before


def _fake_build(root: Path, preset, style, seed, log) -> dict:
    """Stands in for the houses and rollouts: writes a marker dataset, so that these tests time
    only the builder's rules for the folder."""
    (root / "dataset.json").write_text(json.dumps({"seed": seed}))
    return {"seed": seed}


@pytest.mark.parametrize("state", ["absent", "empty"])
def test_build_writes_into_a_new_or_empty_folder(tmp_path, monkeypatch, state):
    monkeypatch.setattr(builder, "_build_into", _fake_build)
    out = tmp_path / "ds"
    if state == "empty":
        out.mkdir()
    builder.build_dataset(get_preset("tiny"), out, seed=4, log=lambda s: None)
    assert json.loads((out / "dataset.json").read_text()) == {"seed": 4}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no hidden sibling left


def test_overwrite_replaces_only_a_dataset(tmp_path, monkeypatch):
    monkeypatch.setattr(builder, "_build_into", _fake_build)
    out = tmp_path / "ds"
    builder.build_dataset(get_preset("tiny"), out, seed=1, log=lambda s: None)
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        builder.build_dataset(get_preset("tiny"), out, seed=2, log=lambda s: None)
    assert json.loads((out / "dataset.json").read_text()) == {"seed": 1}
    builder.build_dataset(get_preset("tiny"), out, seed=2, overwrite=True, log=lambda s: None)
    assert json.loads((out / "dataset.json").read_text()) == {"seed": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    plain = tmp_path / "plain.txt"
    plain.write_text("mine")
    with pytest.raises(FileExistsError, match="not a dataset"):
        builder.build_dataset(get_preset("tiny"), plain, overwrite=True, log=lambda s: None)
    assert plain.read_text() == "mine"


def test_a_failed_replacement_keeps_the_old_dataset(tmp_path, monkeypatch):
    monkeypatch.setattr(builder, "_build_into", _fake_build)
    out = tmp_path / "ds"
    builder.build_dataset(get_preset("tiny"), out, seed=1, log=lambda s: None)

    def boom(*a, **k):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(builder, "_build_into", boom)
    with pytest.raises(RuntimeError, match="interrupted"):
        builder.build_dataset(get_preset("tiny"), out, seed=2, overwrite=True, log=lambda s: None)
    assert json.loads((out / "dataset.json").read_text()) == {"seed": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


# 3. THE BENCHMARK WRITES WHERE IT IS TOLD


def test_the_benchmark_defaults_outside_the_tracked_docs():
    from experiments.benchmark.harness import BenchConfig

    cfg = BenchConfig()
    assert not cfg.out.startswith("docs/") and not cfg.json.startswith("docs/")
    assert Path(cfg.out).parts[0] == "out"  # git-ignored (.gitignore's /out/)
    assert "/out/" in (ROOT / ".gitignore").read_text().split()


@pytest.mark.parametrize("flag, content", [("out", "# My notes\n"), ("json", "[1, 2]")])
@pytest.mark.slow
def test_the_benchmark_refuses_a_file_it_did_not_write(tmp_path, flag, content):
    theirs = tmp_path / f"theirs.{'md' if flag == 'out' else 'json'}"
    theirs.write_text(content)
    other = "json" if flag == "out" else "out"
    proc = cli("experiments.benchmark", "--what=env", "--device=cpu", f"--{flag}={theirs}",
               f"--{other}={tmp_path / 'new'}")
    assert proc.returncode == 1
    err = one_error_line(proc)
    assert f"--{flag}={theirs}" in err and "not a benchmark" in err
    assert theirs.read_text() == content and not (tmp_path / "new").exists()


# 4. A FAILED START LEAVES NO CONFIG


@pytest.mark.slow
def test_a_failed_train_start_does_not_block_the_corrected_command(tmp_path):
    data = build_tiny(tmp_path / "tiny")
    work = tmp_path / "w"
    common = (f"--config={CONFIG}:tiny", f"--workdir={work}", "--config.trainer.progress_bar=False")
    proc = cli("experiments.train", *common, f"--config.data_dir={tmp_path / 'no_such_data'}")
    assert proc.returncode == 1 and "no_such_data" in one_error_line(proc)
    assert not work.exists()  # nothing left: not even the empty workdir
    # Corrected dataset, but a start that fails later (building the trainer: a learned
    # speaker that is not there): the error is that one, not "a run of another config".
    proc = cli("experiments.train", *common, f"--config.data_dir={data}",
               "--config.phinav.enabled=True", "--config.phinav.speaker=learned",
               f"--config.phinav.speaker_dir={tmp_path / 'no_speaker'}")
    assert proc.returncode == 1
    err = one_error_line(proc)
    assert "no_speaker" in err and "another config" not in err
    assert not (work / "config.json").exists()


@pytest.mark.slow
def test_train_with_a_missing_config_file_is_one_line(tmp_path):
    proc = cli("experiments.train", f"--config={tmp_path / 'nope.py'}:tiny",
               f"--workdir={tmp_path / 'w'}")
    assert proc.returncode == 2
    err = one_error_line(proc)
    assert "nope.py" in err and "not found" in err and "experiments/configs" in err
    proc = cli("experiments.train", f"--config={CONFIG}:no_size", f"--workdir={tmp_path / 'w'}")
    assert proc.returncode == 2 and "no_size" in one_error_line(proc)
    proc = cli("experiments.train", f"--workdir={tmp_path / 'w'}")  # resume: nothing there
    assert proc.returncode == 1 and "--config is needed" in one_error_line(proc)
    assert not (tmp_path / "w").exists()


@pytest.mark.slow
def test_evaluate_of_a_folder_that_is_no_run_is_one_line(tmp_path):
    proc = cli("experiments.evaluate", f"--workdir={tmp_path}")
    assert proc.returncode == 1
    assert "config.json not found" in one_error_line(proc)


# 5. A RUN'S PATHS WORK FROM ANY DIRECTORY


def _tree(tmp_path: Path) -> tuple[Path, Path, Path]:
    repo = tmp_path / "repo"
    data, work = repo / "data" / "tiny", repo / "runs" / "main"
    data.mkdir(parents=True)
    (data / "dataset.json").write_text("{}")
    work.mkdir(parents=True)
    return repo, data, work


def test_paths_are_stored_relative_to_the_workdir_inside_the_tree(tmp_path):
    repo, data, work = _tree(tmp_path)
    config = {"data_dir": "data/tiny", "phinav": {"navclip_dir": "", "speaker_dir": "/x/sp"}}
    resolved = run_mod.resolve_paths(config, cwd=repo)
    assert resolved["data_dir"] == str(data) and resolved["phinav"]["speaker_dir"] == "/x/sp"
    assert resolved["phinav"]["navclip_dir"] == "" and config["data_dir"] == "data/tiny"
    stored = run_mod.stored_paths(resolved, work, cwd=repo)
    assert stored["data_dir"] == os.path.join("..", "..", "data", "tiny")
    assert stored["phinav"]["speaker_dir"] == "/x/sp"  # outside the tree: absolute
    (work / "config.json").write_text(json.dumps(stored))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    for cwd in (repo, elsewhere, work):  # the same dataset from any directory
        assert run_mod.load_run_config(work, cwd=cwd)["data_dir"] == str(data)
    # a dataset outside the folder the run starts from is stored absolute
    outside = run_mod.stored_paths({"data_dir": str(data)}, work, cwd=elsewhere)
    assert outside["data_dir"] == str(data)


def test_old_runs_with_repo_relative_paths_still_load_from_the_repo(tmp_path):
    repo, data, work = _tree(tmp_path)
    (work / "config.json").write_text(json.dumps({"data_dir": "data/tiny"}))  # before the rule
    assert run_mod.load_run_config(work, cwd=repo)["data_dir"] == str(data)


def test_a_resumed_old_run_is_not_another_config(tmp_path, monkeypatch):
    """The repo-relative spelling an old config.json holds names the same folder as the new
    form: the check passes and config.json keeps its text."""
    repo, data, work = _tree(tmp_path)
    old = {"data_dir": "data/tiny", "seed": 0}
    (work / "config.json").write_text(json.dumps(old, sort_keys=True, indent=1))
    monkeypatch.chdir(repo)
    stored = run_mod._config_to_store(run_mod.resolve_paths({"data_dir": "data/tiny", "seed": 0}),
                                      work)
    assert stored == old
    from phinav_jax.training.checkpoint import save_config

    save_config(work, stored)  # would raise ConfigMismatch on a difference


@pytest.mark.slow
def test_evaluate_finds_the_run_from_another_directory(tmp_path):
    """The error for a run without checkpoints names them, not a missing dataset: the
    relative data_dir of config.json was found from another directory."""
    repo = tmp_path / "repo"
    data = build_tiny(repo / "data" / "tiny")
    work = repo / "runs" / "main"
    work.mkdir(parents=True)
    config = json.loads(json.dumps(cma_dagger.get_config("tiny").to_dict()))  # tuples: lists
    config["data_dir"] = os.path.relpath(data, work)
    (work / "config.json").write_text(json.dumps(config))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = cli("experiments.evaluate", f"--workdir={work}", cwd=elsewhere)
    assert proc.returncode == 1
    assert "holds no checkpoint" in one_error_line(proc)
