"""The experiment scripts end to end on the tiny dataset, as a user runs them: `experiments.train`
with a config file and overrides (here CMA-PM-D-A: the progress monitor, the augmentation pairs
and two seeds in one program), `experiments.evaluate` on the workdir and on another dataset (its
instructions re-encoded through the run's vocabulary.json, from another directory), and the
clear errors for a config key that does not exist, a workdir of another config and a dataset
missing a split.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.data.r2r_format import read_json_gz, write_json_gz
from phinav_jax.data.vocab import Vocab, tokenize
from tests.conftest import build_tiny, tiny_run_flags

pytestmark = pytest.mark.slow  # every test runs the scripts in subprocesses

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "experiments/configs/cma_pm_dagger_aug.py:tiny"


def run(*args: str, check: bool = True, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"{args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("experiments") / "tiny"
    build_tiny(root)
    return root


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One short CMA-PM-D-A run with two seeds, on a dataset of its own: the run builds
    `train_aug` into it, which the first test checks."""
    root = tmp_path_factory.mktemp("run")
    data, workdir = root / "tiny", root / "w"
    build_tiny(data)
    proc = run("experiments.train", f"--config={CONFIG}", f"--workdir={workdir}",
               f"--config.data_dir={data}", "--config.num_seeds=2",
               *tiny_run_flags(), "--config.trainer.iterations=1", "--config.trainer.epochs=1",
               "--config.eval.every=1", "--config.expert.fraction=0.5")
    return workdir, proc, data


def test_train_writes_checkpoints_metrics_and_evaluations(trained):
    workdir, proc, data = trained
    assert (data / "train_aug" / "train_aug.json.gz").is_file()  # built at the first run
    assert "train_aug episodes" in proc.stdout
    config = json.loads((workdir / "config.json").read_text())
    assert config["num_seeds"] == 2 and config["augment"]["enabled"]
    assert any((workdir / "checkpoints").iterdir()) and list((workdir / "tb").iterdir())
    records = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert {"loss", "loss_std", "progress_loss", "accuracy"} <= set(records[-1])
    for split in ("val_seen", "val_unseen"):
        ev = json.loads((workdir / f"eval_{split}.json").read_text())
        assert ev["seeds"] == [0, 1] and len(ev["seed_aggregates"]) == 2
        for key in ("tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw"):
            values = [a[key] for a in ev["seed_aggregates"]]
            assert ev["aggregate"][key] == pytest.approx(sum(values) / 2)
        assert len(ev["seed_episodes"]) == 2 and ev["episodes"] == ev["seed_episodes"][0]
        first = ev["episodes"][0]
        assert {"episode_id", "positions", "stop_called", "final_geodesic_distance",
                "start_geodesic_distance"} <= set(first)
        assert f"{split} (2 seeds)" in proc.stdout and "cma_pm_dagger_aug std" in proc.stdout
    run_info = json.loads((workdir / "run.json").read_text())
    assert run_info["seeds"] == [0, 1] and run_info["updates"] > 0
    assert len(run_info["seed_updates"]) == 2  # each seed's; `updates` is seed 0's
    assert run_info["seed_updates"][0] == run_info["updates"]
    vocab = Vocab.from_json(json.loads((workdir / "vocab.json").read_text()))
    assert vocab == load_split(data, "train").vocab  # the words the model's ids mean
    assert run_info["host_cpu"] and run_info["cpu_count"] >= 1


def test_train_records_the_learning_curve_on_its_share_of_the_expert_data(trained):
    from phinav_jax.evaluation.curve import read_curve

    workdir, proc, data = trained
    n = len(load_split(data, "train"))
    assert f"training on {round(n / 2)} expert episodes (50% of the train split)" in proc.stdout
    (point,) = read_curve(workdir)  # one DAgger iteration: one point, the final policy
    ev = json.loads((workdir / "eval_val_unseen.json").read_text())
    assert point["step"] == 1 and point["split"] == "val_unseen"
    assert point["updates"] == json.loads((workdir / "run.json").read_text())["updates"]
    for key in ("sr", "spl", "ne"):
        assert point[key] == pytest.approx([a[key] for a in ev["seed_aggregates"]])


def test_evaluate_prints_the_table_and_writes_the_json(trained):
    workdir, _, _ = trained
    (workdir / "eval_val_unseen.json").unlink()
    proc = run("experiments.evaluate", f"--workdir={workdir}", "--split=val_unseen",
               "--references=False")  # the reference rows: the test below
    assert "SPL" in proc.stdout and "nDTW" in proc.stdout and "forward-only" not in proc.stdout
    ev = json.loads((workdir / "eval_val_unseen.json").read_text())
    assert 0.0 <= ev["aggregate"]["sr"] <= 1.0


def _other_dataset(data: Path, dest: Path) -> Path:
    """A dataset of the same format whose val_unseen has its own vocabulary (the run's words in
    reverse order, plus two new ones) and token ids, one instruction with two unknown words and
    one of 250 tokens (beyond the run's 200)."""
    other = Path(shutil.copytree(data, dest, ignore=shutil.ignore_patterns("train_aug*")))
    path = next(other.rglob("val_unseen.json.gz"))  # wherever the layout keeps the split
    doc = read_json_gz(path)
    old = Vocab.from_json(doc["instruction_vocab"])
    vocab = Vocab(list(reversed(old.words)) + ["zyzzyva", "quux"])
    eps = doc["episodes"]
    eps[0]["instruction"]["instruction_text"] += " zyzzyva, then quux."
    eps[1]["instruction"]["instruction_text"] = " ".join(["forward"] * 250)
    for ep in eps:
        ep["instruction"]["instruction_tokens"] = vocab.encode(
            ep["instruction"]["instruction_text"], 200)
    doc["instruction_vocab"] = vocab.to_json()
    write_json_gz(path, doc)
    return other


def test_evaluate_on_another_dataset_maps_words_through_the_runs_vocabulary(trained, tmp_path):
    from phinav_jax.training.run import other_eval_file

    workdir, _, data = trained
    own = workdir / "eval_val_unseen.json"
    own_bytes = own.read_bytes()
    other = _other_dataset(data, tmp_path / "other")
    elsewhere = tmp_path / "elsewhere"  # not the repository root
    elsewhere.mkdir()
    proc = run("experiments.evaluate", f"--workdir={workdir}", f"--data_dir={other}",
               "--split=val_unseen", cwd=elsewhere)
    assert "Failed to import" not in proc.stdout + proc.stderr
    vocab = load_split(data, "train").vocab
    texts = [ep["instruction"]["instruction_text"]
             for ep in read_json_gz(next(other.rglob("val_unseen.json.gz")))["episodes"]]
    unknown = [[w for w in tokenize(t) if w not in vocab] for t in texts]
    n_unk, distinct = sum(map(len, unknown)), len({w for u in unknown for w in u})
    assert {"zyzzyva", "quux"} <= set(unknown[0]) and n_unk >= 2
    assert f"{n_unk} of {sum(len(tokenize(t)) for t in texts)} words" in proc.stdout
    assert "1 instructions are longer than the run's 200 tokens" in proc.stdout
    for row in ("(this run)", "expert", "random", "forward-only"):
        assert row in proc.stdout
    assert own.read_bytes() == own_bytes  # the run's own evaluation is kept
    ev = json.loads(other_eval_file(workdir, "val_unseen", other).read_text())
    assert ev["data_dir"] == str(other)
    enc = ev["encoding"]
    assert (enc["unknown_tokens"], enc["unknown_words"], enc["instructions_with_unknown"],
            enc["truncated_instructions"], enc["width"]) == (
        n_unk, distinct, sum(1 for u in unknown if u), 1, 200)
    # The episodes whose text is unchanged get the run's own ids back from their text (the
    # file's ids are of another vocabulary): the greedy policy walks them exactly as before.
    mine = json.loads(own_bytes)
    for a, b in zip(ev["episodes"][2:], mine["episodes"][2:]):
        assert a["episode_id"] == b["episode_id"] and a["positions"] == b["positions"]


def test_an_unknown_config_key_is_refused(data, tmp_path):
    proc = run("experiments.train", f"--config={CONFIG}", f"--workdir={tmp_path / 'w'}",
               "--config.trainer.no_such_key=3", check=False)
    assert proc.returncode != 0 and "no_such_key" in proc.stderr


def test_a_workdir_of_another_config_is_refused(trained):
    workdir, _, data = trained
    proc = run("experiments.train", f"--config={CONFIG}", f"--workdir={workdir}",
               f"--config.data_dir={data}", "--config.trainer.lr=0.5", check=False)
    assert proc.returncode == 1
    assert "another config" in proc.stderr and "trainer.lr" in proc.stderr


def test_a_dataset_missing_a_split_is_refused(data, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(data, broken)
    (broken / "train" / "train.json.gz").unlink()
    proc = run("experiments.train", f"--config={CONFIG}", f"--workdir={tmp_path / 'w'}",
               f"--config.data_dir={broken}", check=False)
    assert proc.returncode == 1
    assert "train.json.gz" in proc.stderr and "missing" in proc.stderr


def test_an_unknown_speaker_is_refused(data, tmp_path):
    proc = run("experiments.train", f"--config={CONFIG}", f"--workdir={tmp_path / 'w'}",
               f"--config.data_dir={data}", "--config.phinav.enabled=True",
               "--config.phinav.speaker=gpt", check=False)
    assert proc.returncode == 1
    assert "phinav.speaker" in proc.stderr and "'gpt'" in proc.stderr


@pytest.mark.parametrize("override, words", [
    (("--config.phinav.speaker=lvlm", "--config.phinav.lvlm_model={tmp}/no_qwen"),
     ("no_qwen", "does not exist")),
    (("--config.phinav.speaker=lvlm", "--config.phinav.lvlm_model={tmp}/clip_dir"),
     ("clip_dir/config.json", "model_type", "'clip'")),
    (("--config.phinav.scorer=hf_clip", "--config.phinav.hf_clip_dir={tmp}/qwen_dir",
      "--config.phinav.speaker=narrator"), ("qwen_dir/config.json", "model_type", "'qwen2_5_vl'")),
    (("--config.phinav.speaker=learned", "--config.phinav.speaker_dir={tmp}/no_speaker"),
     ("no_speaker",)),
])
def test_a_missing_or_wrong_model_directory_is_refused(data, tmp_path, override, words):
    for name, model_type in (("clip_dir", "clip"), ("qwen_dir", "qwen2_5_vl")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "config.json").write_text(json.dumps({"model_type": model_type}))
    proc = run("experiments.train", f"--config={CONFIG}", f"--workdir={tmp_path / 'w'}",
               f"--config.data_dir={data}", "--config.phinav.enabled=True",
               *(o.format(tmp=tmp_path) for o in override), check=False)
    assert proc.returncode == 1, proc.stderr
    err = proc.stderr.strip().splitlines()[-1]
    assert err.startswith("error: ") and all(w in err for w in words), err


@pytest.mark.parametrize("script, flag, words", [
    ("experiments.train_speaker", "--width=4", ("--width=4", ">= 8")),
    ("experiments.train_speaker", "--share=1.5", ("--share=1.5", "(0, 1]")),
    ("experiments.train_navclip", "--share=0", ("--share=0.0", "(0, 1]")),
    ("experiments.train_navclip", "--hard_negative_rate=1.5", ("--hard_negative_rate=1.5",
                                                              "[0, 1]")),
    ("experiments.train_navclip", "--sigmoid_weight=-1", ("--sigmoid_weight=-1.0", ">= 0")),
    ("experiments.train_navclip", "--augment", ("train_aug.json.gz", "is missing",
                                                "build_dataset --augment_only")),
])
def test_asset_scripts_refuse_bad_flags(data, tmp_path, script, flag, words):
    if flag == "--augment":  # the refusal tests above train the aug config on `data`, and a
        # run that fails on a model directory has built train_aug there first
        data = shutil.copytree(data, tmp_path / "no_aug",
                               ignore=shutil.ignore_patterns("train_aug*"))
    proc = run(script, f"--data_dir={data}", f"--out={tmp_path / 'o'}", flag, check=False)
    assert proc.returncode != 0 and not (tmp_path / "o").exists()
    assert all(w in proc.stderr for w in words), proc.stderr
