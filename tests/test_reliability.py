"""Faults (issue 39, docs/reliability.md): a corrupt or truncated latest checkpoint falls back to
the one before, a full disk gives a WorkdirError and keeps the earlier checkpoints, a resume cuts
metrics.jsonl / hindsight.jsonl back to its checkpoint, SIGTERM stops at the next checkpoint, and
mutated datasets give a DatasetError naming the file. The `slow` tier runs kill trials of
experiments/fault_injection.py (subprocesses of `experiments.train`) against a reference run.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import fault_injection as fi
from phinav_jax.training.checkpoint import CORRUPT_DIR, DIGEST_FILE, Checkpointer, WorkdirError
from phinav_jax.training.loops import (
    PREEMPTED_EXIT,
    Preempted,
    RunFiles,
    append_jsonl,
    trim_jsonl,
)
from phinav_jax.training.trainer import TrainerConfig
from tests.conftest import build_tiny


def _tree(v: float) -> dict:
    return {"w": np.full((4, 3), v, np.float32), "loop": {"phase": np.int64(v)}}


def _data_files(step_dir: Path) -> list[Path]:
    return sorted((p for p in step_dir.rglob("*") if p.is_file() and "/d/" in str(p)),
                  key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("how", ["flipped", "truncated", "digest"])
def test_damaged_latest_checkpoint_falls_back(tmp_path, how):
    ckpt = Checkpointer(tmp_path)
    ckpt.save(1, _tree(1.0))
    ckpt.save(2, _tree(2.0))
    step2 = ckpt.directory / "2"
    assert (step2 / DIGEST_FILE).exists()
    if how == "digest":  # the bytes read back fine, but are not what was saved
        (step2 / DIGEST_FILE).write_text("0" * 64 + "\n")
    else:
        target = _data_files(step2)[-1]
        data = bytearray(target.read_bytes())
        if how == "truncated":
            data = data[: len(data) // 2]
        else:
            for i in range(len(data) // 2, min(len(data) // 2 + 32, len(data))):
                data[i] ^= 0xFF
        target.write_bytes(bytes(data))
    warnings = []
    step, tree = ckpt.restore_latest(_tree(0.0), warnings.append)
    assert step == 1 and np.array_equal(tree["w"], _tree(1.0)["w"])
    assert len(warnings) == 1 and "falling back" in warnings[0] and "\n" not in warnings[0]
    assert (tmp_path / CORRUPT_DIR / "2").is_dir() and not step2.exists()  # kept, set aside
    ckpt.save(2, _tree(2.0))  # the step is made again
    assert ckpt.restore_latest(_tree(0.0), warnings.append)[0] == 2 and len(warnings) == 1
    ckpt.close()


def test_no_intact_checkpoint_is_a_fresh_start(tmp_path):
    ckpt = Checkpointer(tmp_path)
    ckpt.save(1, _tree(1.0))
    (ckpt.directory / "1" / DIGEST_FILE).write_text("f" * 64 + "\n")
    warnings = []
    assert ckpt.restore_latest(_tree(0.0), warnings.append) == (None, None)
    assert len(warnings) == 1
    ckpt.close()


def test_full_disk_names_the_step_and_keeps_earlier(tmp_path, monkeypatch):
    ckpt = Checkpointer(tmp_path)
    ckpt.save(1, _tree(1.0))
    ckpt.save(2, _tree(2.0))

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(ckpt.manager, "save", full)
    with pytest.raises(WorkdirError, match=r"cannot write checkpoint 3 to .*checkpoints: No space "
                       r"left on device .*the earlier checkpoints \[1, 2\] are kept") as e:
        ckpt.save(3, _tree(3.0))
    assert e.value.errno == errno.ENOSPC and "\n" not in str(e.value)
    assert str(e.value).startswith("cannot write checkpoint 3")  # no "[Errno 28]" in front
    monkeypatch.undo()
    # checked before orbax starts writing (whose failed writer threads print tracebacks)
    monkeypatch.setattr("phinav_jax.training.checkpoint.shutil.disk_usage",
                        lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
    with pytest.raises(WorkdirError, match=r"checkpoint 3 .*MiB free, the checkpoint needs about"):
        ckpt.save(3, _tree(3.0))
    monkeypatch.undo()
    assert sorted(ckpt.manager.all_steps()) == [1, 2]
    step, tree = ckpt.restore_latest(_tree(0.0), lambda s: pytest.fail(s))
    assert step == 2 and np.array_equal(tree["w"], _tree(2.0)["w"])
    ckpt.close()


def test_append_to_a_full_device():
    with pytest.raises(WorkdirError, match="cannot write full to /dev/full: No space left"):
        append_jsonl(Path("/dev/full"), [{"step": 1}])


def test_trim_jsonl_drops_records_past_the_phase_and_torn_lines(tmp_path):
    path = tmp_path / "metrics.jsonl"
    recs = [{"update": u, "loss": 0.5} for u in range(5)] + [{"note": "foreign"}]
    path.write_text("".join(json.dumps(r) + "\n" for r in recs) + '{"update": 5, "lo')
    dropped = trim_jsonl(path, lambda r: r["update"] + 1 if "update" in r else None, 3)
    assert dropped == 3  # updates 3 and 4, and the torn line
    assert fi.read_records(path) == recs[:3] + [recs[-1]]
    assert trim_jsonl(path, lambda r: 0, 3) == 0  # nothing past: the file is not rewritten


def _runlog(tmp_path: Path, **cfg) -> tuple[RunFiles, list[str]]:
    logs = []
    return RunFiles(TrainerConfig(**cfg), tmp_path, logs.append), logs


def test_resume_logs_dagger_phases(tmp_path):
    """DAgger with 2 epochs: phase it * 3 + 1 after the collection, + epoch + 2 after an epoch;
    a run restored at phase 4 (iteration 1 collected) keeps just those records."""
    r, logs = _runlog(tmp_path, algorithm="dagger", epochs=2)
    metrics = [{"iteration": it, **({"epoch": e} if e is not None else {}), "step": 0}
               for it in range(2) for e in (None, 0, 1)]
    append_jsonl(r.metrics_path, metrics)
    hind = [{"seed": 0, "step": [it], "episode_index": i} for it in range(2) for i in range(3)]
    append_jsonl(tmp_path / "hindsight.jsonl", hind)
    r.resume_logs(4)
    assert fi.read_records(r.metrics_path) == metrics[:4]
    assert fi.read_records(tmp_path / "hindsight.jsonl") == hind  # both collections are <= 4
    r.resume_logs(0)  # a fresh start: a killed run's records before its first checkpoint
    assert fi.read_records(r.metrics_path) == [] and len(logs) == 3
    r.close()


def test_sigterm_stops_at_the_next_checkpoint(tmp_path):
    r, logs = _runlog(tmp_path, algorithm="scheduled_sampling")
    before = signal.getsignal(signal.SIGTERM)
    with r.sigterm_stops():
        r.checkpointed(1)  # no signal yet: goes on
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        with pytest.raises(Preempted) as e:
            r.checkpointed(2)
    assert e.value.code == PREEMPTED_EXIT == 143
    assert "SIGTERM: stopped after checkpoint 2" in logs[-1]
    assert signal.getsignal(signal.SIGTERM) is before
    r.ckpt.close()


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    return build_tiny(tmp_path_factory.mktemp("faults") / "tiny")


MUTATIONS = ("missing goals", "NaN start x", "inf start y", "empty instruction",
             "no instruction tokens", "instruction token a string",
             "instruction token past the vocabulary", "unknown scene", "start inside a wall",
             "duplicate episode_id", "no episodes", "NaN goal radius",
             "ground-truth location 2 numbers", "corrupt scene grids")


def test_mutated_datasets_give_named_errors(tiny_data, tmp_path):
    muts = dict(fi.mutations(tiny_data))
    assert len(muts) >= 50
    for name in MUTATIONS:
        rec = fi.mutate_and_load(tiny_data, tmp_path / "m", name, muts[name])
        assert rec["outcome"] == "named error", rec
        assert "D/" in rec["message"] and "\n" not in rec["message"]
    rec = fi.mutate_and_load(tiny_data, tmp_path / "m", "unchanged", lambda b, g, d: None)
    assert rec["outcome"] == "ACCEPTED"  # the harness itself leaves a good dataset loadable


@pytest.mark.slow
@pytest.mark.faults
@pytest.mark.parametrize("variant", ["dagger", "ss_phinav"])
def test_kill_trials_resume_identical(tiny_data, tmp_path, variant):
    """One reference run, a kill trial and a SIGTERM trial of `variant` (minutes on a CPU)."""
    suite = fi.Suite(tiny_data, tmp_path / "out", seed=1, log=lambda s: None)
    rec = suite.kill_trial(variant, 0)
    assert rec["outcome"] == "resumed identical", rec
    rec = suite.sigterm_trial(variant, 0)
    assert rec["outcome"].endswith("resumed identical"), rec
