"""Data parallelism (phinav_jax/training/sharding.py): the per-process row split of Stage 2 as pure
functions, the config checks, and, in a subprocess with 4 forced CPU devices
(tests/sharded_check.py), the sharded rollout, update and checkpointed run against the
single-device ones.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from phinav_jax.training import sharding

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("count", [1, 2, 4])
@pytest.mark.parametrize("n", [0, 1, 5, 8, 32])
def test_process_rows_cover_every_row_once_in_order(n, count):
    blocks = [sharding.process_rows(n, i, count) for i in range(count)]
    np.testing.assert_array_equal(np.concatenate(blocks), np.arange(n))
    sizes = [len(b) for b in blocks]
    assert max(sizes) - min(sizes) <= 1
    if count == 1:
        np.testing.assert_array_equal(blocks[0], np.arange(n))


def test_process_rows_of_two_and_four_hosts():
    np.testing.assert_array_equal(sharding.process_rows(6, 1, 2), [3, 4, 5])
    np.testing.assert_array_equal(sharding.process_rows(10, 0, 4), [0, 1, 2])
    np.testing.assert_array_equal(sharding.process_rows(10, 3, 4), [8, 9])
    with pytest.raises(ValueError, match="process index 4 outside 0..3"):
        sharding.process_rows(10, 4, 4)


@pytest.mark.parametrize("count", [2, 4])
@pytest.mark.parametrize("n", [3, 8, 9])
def test_padded_blocks_of_every_process_reassemble_the_chunk(n, count):
    """What `allgather_rows` does across hosts: each pads its block, the gather stacks them."""
    rows = np.arange(n * 2, dtype=np.float32).reshape(n, 2) + 1
    gathered = np.stack([sharding.pad_rows(rows[sharding.process_rows(n, i, count)], n, count)
                         for i in range(count)])
    assert gathered.shape == (count, -(-n // count), 2)
    np.testing.assert_array_equal(sharding.assemble_rows(gathered, n), rows)


def test_one_device_is_no_mesh_and_bad_sizes_are_named():
    assert sharding.make_mesh(sharding.MeshConfig()) is None
    sharding.check_divisible(None, **{"trainer.batch_size": 5})  # one device divides anything
    with pytest.raises(ValueError, match="mesh.devices = 64 but only 1 devices"):
        sharding.make_mesh(sharding.MeshConfig(devices=64))
    with pytest.raises(ValueError, match="mesh.devices must be >= 0"):
        sharding.MeshConfig(devices=-1)


def test_the_config_carries_the_mesh_to_the_trainer():
    from experiments.configs import common
    from phinav_jax.training import run

    config = common.base_config("tiny").to_dict()
    assert config["mesh"] == {"devices": 1, "axis": "batch", "distributed": False}
    config["mesh"]["devices"] = 4
    _, _, tc = run._configs(config, vocab_size=10)
    assert tc.mesh == sharding.MeshConfig(devices=4)
    del config["mesh"]  # a workdir saved before the mesh existed
    assert run._configs(config, vocab_size=10)[2].mesh == sharding.MeshConfig()


@pytest.mark.slow
def test_four_devices_match_one(tmp_path):
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4"
    env = dict(os.environ, XLA_FLAGS=flags.strip(),
               JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "sharded_check.py"),
                           str(tmp_path)], env=env, capture_output=True, text=True, timeout=900)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"no result (rc {proc.returncode}):\n{proc.stderr[-3000:]}"
    out = json.loads(lines[-1])
    assert out["failures"] == [], out
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert out["mesh"].endswith("('batch', 4)])")
    assert out["batch_sharding"] == "P(None, 'batch')" and out["params_sharding"] == "P()"
    assert out["rollout_action_mismatch"] == 0 and out["rollout_visited_steps"] > 0
    assert out["eval_sharding"] == "P(None, 'batch')" and out["eval_path_len_mismatch"] == 0
    assert out["update_params_max_rel"] <= 1e-5
