"""The small shared modules: atomic writes (files.py), the saved models' config and parameter
round trips (serialization.py) and the learning-curve reader (evaluation/curve.py)."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax import serialization
from phinav_jax.evaluation.curve import CURVE_FILE, read_curve
from phinav_jax.files import atomic_write_bytes


class ModelError(ValueError):
    pass


@dataclasses.dataclass(frozen=True)
class TinyConfig:
    vocab_size: int = 10
    width: int = 3
    channels: tuple = (2, 4)
    rate: float = 0.5
    name: str = "tiny"

    def __post_init__(self):
        if self.width < 1:
            raise ValueError(f"width must be >= 1, got {self.width}")

    def to_json(self) -> dict:
        return serialization.config_to_json(self)

    @classmethod
    def from_json(cls, d) -> TinyConfig:
        return serialization.config_from_json(cls, d, ModelError)


def init(config: TinyConfig, key: jax.Array) -> dict:
    return {"dense": {"kernel": jax.random.normal(key, (config.vocab_size, config.width)),
                      "bias": jnp.zeros((config.width,))}}


def test_atomic_write_replaces_the_file_leaves_no_temporary_and_keeps_the_mode(tmp_path):
    path = tmp_path / "sub" / "out.bin"
    atomic_write_bytes(path, b"first")
    atomic_write_bytes(path, b"second")
    assert path.read_bytes() == b"second"
    assert sorted(p.name for p in path.parent.iterdir()) == ["out.bin"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


def test_a_failed_atomic_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out.bin"
    atomic_write_bytes(path, b"old")

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", broken_replace)
    with pytest.raises(OSError, match="No space"):
        atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["out.bin"]


def test_config_json_round_trip_and_named_errors():
    config = TinyConfig(vocab_size=7, channels=(3, 5), rate=1)
    d = json.loads(json.dumps(config.to_json()))
    assert d["channels"] == [3, 5]
    assert TinyConfig.from_json(d) == dataclasses.replace(config, rate=1.0)
    for bad, words in [({**d, "depth": 2}, "unknown field 'depth'"),
                       ({k: v for k, v in d.items() if k != "vocab_size"},
                        "missing field 'vocab_size'"),
                       ({**d, "channels": [3, "5"]}, "'channels' must be a list of integers"),
                       ({**d, "name": 3}, "'name' must be a string"),
                       ({**d, "rate": True}, "'rate' must be a number"),
                       ({**d, "width": 2.5}, "'width' must be an integer"),
                       ({**d, "width": 0}, "width must be >= 1"),
                       ([1], "must be a JSON object")]:
        with pytest.raises(ModelError, match=words):
            TinyConfig.from_json(bad)


def test_save_and_load_a_model_and_name_what_is_wrong(tmp_path):
    config = TinyConfig(vocab_size=5)
    params = init(config, jax.random.key(3))
    serialization.save_model(tmp_path, "params.msgpack", "config.json", params, config)
    load = lambda d: serialization.load_model(  # noqa: E731
        d, "params.msgpack", "config.json", TinyConfig, init, ModelError, "tiny", "the test")
    loaded, got_config = load(tmp_path)
    assert got_config == config
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(FileNotFoundError, match="written by the test"):
        load(tmp_path / "nothing")
    other = dataclasses.replace(config, width=4)  # a config of another architecture
    (tmp_path / "config.json").write_text(json.dumps(other.to_json()))
    with pytest.raises(ModelError, match=r"parameter 'dense/bias' has shape \(3,\)"):
        load(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(config.to_json()))
    data = (tmp_path / "params.msgpack").read_bytes()
    (tmp_path / "params.msgpack").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelError, match="not a complete msgpack file"):
        load(tmp_path)
    (tmp_path / "config.json").write_text("{")
    with pytest.raises(ModelError, match="malformed tiny config"):
        load(tmp_path)


def test_read_curve_keeps_the_last_record_of_a_step_in_step_order(tmp_path):
    assert read_curve(tmp_path) == []
    records = [{"step": 2, "sr": [0.1]}, {"step": 1, "sr": [0.0]}, {"step": 2, "sr": [0.3]}]
    (tmp_path / CURVE_FILE).write_text("".join(json.dumps(r) + "\n\n" for r in records))
    assert read_curve(tmp_path) == [records[1], records[2]]
