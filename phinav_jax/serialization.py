"""JSON round trips of the frozen config dataclasses that are saved beside model parameters
(`scoring.navclip.NavCLIPConfig`, `speakers.learned.SpeakerConfig`), with errors that name the
field."""

from __future__ import annotations

import dataclasses
from typing import Any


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
