"""experiments.run_arms (the protocol's arms as training commands, side by side) and the compute
a protocol analysis checks: B1's passes over the buffer, each arm's spend, one code fingerprint."""

import dataclasses
import json
import sys

import numpy as np
import pytest

from experiments import protocol as protocol_lib
from experiments import run_arms
from phinav_jax.training.buffer import Buffer
from phinav_jax.training.loops import epoch_batches
from phinav_jax.training.trainer import TrainerConfig

pytestmark = pytest.mark.fast


@pytest.fixture(scope="module")
def proto():
    return protocol_lib.load_protocol()


def _buffer(size):
    buf = Buffer.empty(size + 3, 4, 5)
    buf.size = size
    return buf


@pytest.mark.parametrize("size,batch", [(7, 3), (12, 4), (1, 8)])
def test_two_passes_make_the_batches_of_a_buffer_twice_the_size(size, batch):
    rows = epoch_batches(_buffer(size), batch, np.random.default_rng(0), passes=2)
    twice = list(_buffer(2 * size).batches(batch, np.random.default_rng(0)))
    assert len(rows) == len(twice) == -(-2 * size // batch)
    assert all(r.shape == (batch,) for r in rows)
    flat = np.concatenate(rows)
    counts = np.bincount(flat[: 2 * size] if size >= batch else flat, minlength=size)
    if size >= batch:  # the two passes, each a permutation of the buffer
        assert set(counts.tolist()) == {2}
    assert flat.max() < size


def test_one_pass_is_the_buffers_own_epoch():
    a = epoch_batches(_buffer(9), 4, np.random.default_rng(3), passes=1)
    b = list(_buffer(9).batches(4, np.random.default_rng(3)))
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and len(a) == len(b)


def test_epoch_passes_is_checked():
    base = TrainerConfig()
    with pytest.raises(ValueError, match="epoch_passes=0"):
        dataclasses.replace(base, epoch_passes=0)
    with pytest.raises(ValueError, match="epoch_passes=2: .*updates_per_epoch 0"):
        dataclasses.replace(base, epoch_passes=2, updates_per_epoch=4)
    with pytest.raises(ValueError, match="epoch_passes=2"):
        dataclasses.replace(base, algorithm="scheduled_sampling", epoch_passes=2)


def test_arm_overrides_give_seeds_splits_matched_compute_and_common_keys(proto):
    b0 = run_arms.arm_overrides(proto, "B0_cma_d", "small", curve=True)
    assert b0["seed"] == 0 and b0["num_seeds"] == 10
    assert b0["eval.splits"] == ("val_unseen", "test")
    assert b0["eval.every"] == 1 and b0["eval.curve_split"] == "val_unseen"
    assert "trainer.epoch_passes" not in b0
    b1 = run_arms.arm_overrides(proto, "B1_cma_d", "small")
    assert b1["trainer.epoch_passes"] == 2 and "eval.every" not in b1
    ss = run_arms.arm_overrides(proto, "B1_etp_ss", "small")
    base_batch = protocol_lib.arm_config(proto, "B0_etp_ss", "small").trainer.batch_size
    assert ss["trainer.batch_size"] == 2 * base_batch
    common = {"phinav.speaker_dir": "runs/s", "phinav.navclip_dir": "runs/n_all"}
    f50 = run_arms.arm_overrides(proto, "phinav_learned_cma_d_f50", "small", common)
    assert f50["phinav.speaker_dir"] == "runs/speaker_f50"  # the arm's own asset wins
    c1 = run_arms.arm_overrides(proto, "C1_cma_d", "small", common)
    assert c1["phinav.speaker_dir"] == "runs/s" and c1["phinav.speaker"] == "own_instruction"


def test_arm_command_reads_back_through_the_config_flags(proto, tmp_path):
    argv = run_arms.arm_command(proto, "B1_cma_d", "small", tmp_path / "b1")
    assert argv[1:4] == ["-m", "experiments.train",
                         "--config=experiments/configs/cma_dagger.py:small"]
    assert "--config.eval.splits=('val_unseen','test')" in argv
    assert "--config.trainer.epoch_passes=2" in argv
    assert run_arms._flag_value(("test",)) == "('test',)" and run_arms._flag_value(True) == "True"


def test_bad_arm_inputs_are_one_line_errors(proto, tmp_path, capsys):
    with pytest.raises(protocol_lib.ProtocolError, match="'phinav.nope' is not a key"):
        run_arms.arm_overrides(proto, "C1_cma_d", "small", {"phinav.nope": "1"})
    gappy = dataclasses.replace(proto, seeds=(0, 2, 3))
    with pytest.raises(protocol_lib.ProtocolError, match="not consecutive"):
        run_arms.arm_overrides(gappy, "B0_cma_d", "small")
    assert run_arms.main(["--arms=B0_cma_d,nope", f"--root={tmp_path}", "--dry_run"]) == 2
    assert "unknown arm 'nope'" in capsys.readouterr().err
    assert run_arms.main(["--arms=B0_cma_d", "--curve=C9", f"--root={tmp_path}"]) == 2
    assert "--curve: unknown arm 'C9'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing written on bad input


def test_run_records_each_launch_and_stops_at_the_limit(tmp_path):
    quick = [sys.executable, "-c", "print('done')"]
    slow = [sys.executable, "-c", "import time; time.sleep(60)"]
    status = run_arms.run({"a": quick, "b": slow}, tmp_path, parallel=2, limit_s=3,
                          mem_fraction=0.9)
    assert status["a"] == 0 and status["b"] != 0
    recs = {r["arm"]: r for r in map(json.loads, (tmp_path / "arms.jsonl").read_text()
                                     .splitlines())}
    assert recs["b"]["stopped_by_limit"] and recs["b"]["wall_s"] < 30
    assert recs["a"]["code_version"] == recs["b"]["code_version"]
    assert "done" in (tmp_path / "a.log").read_text()


def _fake_run(d, updates, code="c1", batch=8, steps=(100, 120), pairs=(8, 8), seeds=None):
    """A run folder's records; `seeds`: its seeds' updates (run.json's seed_updates), else a
    one-seed run.json from before seed_updates."""
    d.mkdir(parents=True)
    run = {"updates": updates, "train_wall_s": 10.0, "device": "H100", "commit": "abc",
           "code_version": code}
    if seeds is not None:
        run.update(seeds=list(range(len(seeds))), seed_updates=list(seeds))
    (d / "run.json").write_text(json.dumps(run))
    (d / "config.json").write_text(json.dumps({"trainer": {"batch_size": batch}}))
    (d / "metrics.jsonl").write_text("\n".join(
        json.dumps({"iteration": i, "collected_steps": s, "hindsight_pairs": p})
        for i, (s, p) in enumerate(zip(steps, pairs))) + "\n")
    return d


def test_spend_and_its_checks(proto, tmp_path):
    sp = protocol_lib.arm_spend([_fake_run(tmp_path / "p", 100)])
    assert sp["updates"] == 100 and sp["env_steps"] == 220 and sp["hindsight_pairs"] == 16
    assert sp["entries_per_update"] == [8] and sp["code_versions"] == ["c1"]
    b1 = protocol_lib.arm_spend([_fake_run(tmp_path / "b1", 98)])
    protocol_lib.check_spends(proto, {"phinav_learned_cma_d": sp, "B1_cma_d": b1})
    short = protocol_lib.arm_spend([_fake_run(tmp_path / "b1s", 60)])
    with pytest.raises(protocol_lib.ProtocolError, match="made 60 updates, .* 100"):
        protocol_lib.check_spends(proto, {"phinav_learned_cma_d": sp, "B1_cma_d": short})
    # B1 may make up to the protocol's match_more (10%) more updates than the arm it matches
    # (Phi-Nav drops its lambda = 0 pairs), never more than match_fewer (5%) fewer
    assert (proto.analysis["match_fewer"], proto.analysis["match_more"]) == (0.05, 0.1)
    more = protocol_lib.arm_spend([_fake_run(tmp_path / "b1m", 109)])
    protocol_lib.check_spends(proto, {"phinav_learned_cma_d": sp, "B1_cma_d": more})
    for n in (94, 111):
        far = protocol_lib.arm_spend([_fake_run(tmp_path / f"b1_{n}", n)])
        with pytest.raises(protocol_lib.ProtocolError, match=f"made {n} updates"):
            protocol_lib.check_spends(proto, {"phinav_learned_cma_d": sp, "B1_cma_d": far})
    other = protocol_lib.arm_spend([_fake_run(tmp_path / "o", 100, code="c2")])
    with pytest.raises(protocol_lib.ProtocolError, match="2 code fingerprints"):
        protocol_lib.check_spends(proto, {"phinav_learned_cma_d": sp, "C1_cma_d": other})
    # updates a seed: the mean over every seed of the arm's runs, however they were split
    ten = protocol_lib.arm_spend([_fake_run(tmp_path / "ten", 100, seeds=[100, 96] * 5)])
    split = protocol_lib.arm_spend([_fake_run(tmp_path / f"one{k}", n, seeds=[n])
                                    for k, n in enumerate([100, 96] * 5)])
    assert ten["updates"] == split["updates"] == 98 and len(split["seed_updates"]) == 10
    assert split["env_steps"] == 10 * ten["env_steps"]  # the steps of ten programs
    records_only = protocol_lib.arm_spend([tmp_path / "absent"])
    assert records_only["unrecorded"] == [str(tmp_path / "absent")]
    assert records_only["updates"] == 0 and not records_only["commits"]
