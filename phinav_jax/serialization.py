"""Saved models of this project (`scoring.navclip`, `speakers.learned`): JSON round trips of their
frozen config dataclasses and the checked restore of their msgpack parameters, with errors that
name the file, the field or the parameter."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
from flax.traverse_util import flatten_dict

from phinav_jax.files import atomic_write_bytes


def config_to_json(config: Any) -> dict[str, Any]:
    """The dataclass as a JSON object (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(config).items()}


def config_from_json(cls: type, d: Any, error: type[Exception], required=("vocab_size",)):
    """`cls(**d)` for a `config_to_json` object, each field checked against the type of its
    default (tuples: lists of integers; str; float: any number; int); raises `error` naming an
    unknown, missing, ill-typed or out-of-range field."""
    if not isinstance(d, dict):
        raise error(f"the config must be a JSON object, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise error(f"unknown field {unknown[0]!r}")
    for name in required:
        if name not in d:
            raise error(f"missing field {name!r}")
    kw = {}
    for k, v in d.items():
        default = fields[k].default
        if isinstance(default, tuple):
            if not isinstance(v, list) or not all(
                    isinstance(x, int) and not isinstance(x, bool) for x in v):
                raise error(f"field {k!r} must be a list of integers, got {v!r}")
            v = tuple(v)
        elif isinstance(default, str):
            if not isinstance(v, str):
                raise error(f"field {k!r} must be a string, got {v!r}")
        elif isinstance(default, float):
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise error(f"field {k!r} must be a number, got {v!r}")
            v = float(v)
        elif not isinstance(v, int) or isinstance(v, bool):
            raise error(f"field {k!r} must be an integer, got {v!r}")
        kw[k] = v
    try:
        return cls(**kw)
    except ValueError as e:  # the dataclass's own checks
        raise error(str(e)) from e


def restore_params(params_path: Path, template: Any, config_path: Path, error: type[Exception]):
    """The parameters in the msgpack file `params_path`, checked against `template` (the
    `jax.eval_shape` of the model's init for the config in `config_path`): every parameter
    present, none extra, each of the template's shape, cast to its dtype. Raises `error`."""
    try:
        restored = flax.serialization.msgpack_restore(params_path.read_bytes())
    except Exception as e:  # msgpack raises several unrelated types on a truncated file
        raise error(f"{params_path}: not a complete msgpack file "
                    f"({type(e).__name__}: {e})") from e
    if not isinstance(restored, dict):
        raise error(f"{params_path}: expected a parameter tree, got {type(restored).__name__}")
    expected, got = flatten_dict(template, sep="/"), flatten_dict(restored, sep="/")
    where = f"{params_path}: does not match the architecture of {config_path}"
    for name in sorted(set(expected) | set(got)):
        if name not in got:
            raise error(f"{where}: parameter {name!r} is missing")
        if name not in expected:
            raise error(f"{where}: unexpected parameter {name!r}")
        shape = tuple(np.shape(got[name]))
        if shape != tuple(expected[name].shape):
            raise error(f"{where}: parameter {name!r} has shape {shape}, the config "
                        f"needs {tuple(expected[name].shape)}")
    params = flax.serialization.from_state_dict(template, restored)
    return jax.tree.map(lambda e, g: jnp.asarray(g, e.dtype), template, params)


def save_model(directory: str | Path, params_file: str, config_file: str, params: Any,
               config: Any) -> None:
    """Writes a model's msgpack params and its config's `to_json()` into `directory`, each
    atomically (navclip and the waypoint predictor)."""
    directory = Path(directory)
    params = jax.tree.map(np.asarray, params)
    atomic_write_bytes(directory / params_file, flax.serialization.to_bytes(params))
    text = json.dumps(config.to_json(), indent=1, sort_keys=True) + "\n"
    atomic_write_bytes(directory / config_file, text.encode())


def load_model(directory: str | Path, params_file: str, config_file: str, config_cls: type,
               init: Callable[[Any, jax.Array], Any], error: type[Exception], what: str,
               writer: str) -> tuple[Any, Any]:
    """Inverse of `save_model`: (params, config), the params checked against `init`'s shapes for
    that config. Raises FileNotFoundError naming a missing file (and `writer`, what writes the
    folder), or `error` naming a malformed config (`what`: the model's name) or parameter."""
    directory = Path(directory)
    config_path, params_path = directory / config_file, directory / params_file
    for path in (config_path, params_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not found; is {directory} a folder written by "
                                    f"{writer}?")
    try:
        config = config_cls.from_json(json.loads(config_path.read_text()))
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError, TypeError) as e:
        raise error(f"{config_path}: malformed {what} config: {e}") from e
    template = jax.eval_shape(lambda: init(config, jax.random.key(0)))
    return restore_params(params_path, template, config_path, error), config
