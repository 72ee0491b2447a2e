"""Saving and loading a trained NavCLIP: its params (msgpack) and config (JSON) side by side."""

from __future__ import annotations

from pathlib import Path

from phinav_jax.scoring.navclip.model import NavCLIPConfig, NavCLIPFileError, Params, init
from phinav_jax.serialization import load_model, save_model

PARAMS_FILE = "navclip.msgpack"
CONFIG_FILE = "navclip_config.json"


def save(directory: str | Path, params: Params, config: NavCLIPConfig) -> None:
    """Writes `navclip.msgpack` (the params) and `navclip_config.json` into `directory`, each
    atomically."""
    save_model(directory, PARAMS_FILE, CONFIG_FILE, params, config)


def load(directory: str | Path) -> tuple[Params, NavCLIPConfig]:
    """Inverse of `save`.

    Raises:
      FileNotFoundError: naming the missing file.
      NavCLIPFileError (a ValueError): naming the file that is malformed, or the parameter that
        does not match the config's architecture.
    """
    return load_model(directory, PARAMS_FILE, CONFIG_FILE, NavCLIPConfig, init,
                      NavCLIPFileError, "NavCLIP",
                      "`navclip.save` (python -m experiments.train_navclip)")


# TRAINING DATA
