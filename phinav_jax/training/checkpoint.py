"""Orbax checkpoints of a training run: the train state, the host buffer and the loop counters,
with the run's config saved beside them; resume from the latest step."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from phinav_jax.data.r2r_format import atomic_write_bytes

CONFIG_FILE = "config.json"


class ConfigMismatch(ValueError):
    """The workdir holds a checkpoint of another configuration."""


# Keys that say how a run is carried out, not what it computes: a resumed run may change them
# (a longer time budget, more speaker processes, no progress bar).
RUNTIME_KEYS = frozenset({"trainer.time_budget_s", "trainer.progress_bar",
                          "phinav.speaker_workers", "phinav.landmark_workers"})
# Keys added to the configs after runs were made: a saved config without one ran with this value.
ADDED_DEFAULTS = {"trainer.time_budget_s": 0.0, "phinav.speaker_workers": 0,
                  "phinav.landmark_workers": 0, "phinav.speaker_batch": 32,
                  "eval.every": 0, "eval.curve_split": "val_unseen", "expert.fraction": 1.0,
                  "expert.subset_seed": 0}


def save_config(workdir: str | Path, config: dict) -> None:
    """Writes the config beside the checkpoints, or checks it matches the one already there
    (but for `RUNTIME_KEYS`; a key of `ADDED_DEFAULTS` missing there counts as its default)."""
    path = Path(workdir) / CONFIG_FILE
    text = json.dumps(config, sort_keys=True, indent=1)
    if path.exists():
        old, new = _flat(json.loads(path.read_text())), _flat(json.loads(text))
        for k, v in ADDED_DEFAULTS.items():
            if k in new and k not in old:
                old[k] = v
        diff = sorted(k for k in set(old) | set(new)
                      if old.get(k) != new.get(k) and k not in RUNTIME_KEYS)
        if diff:  # both through JSON, so a tuple and its list compare equal
            raise ConfigMismatch(
                f"{path}: the workdir holds a run of another config (differs in: "
                f"{', '.join(diff[:8])}); use a new --workdir or delete it")
        return
    atomic_write_bytes(path, text.encode())


def load_config(workdir: str | Path) -> dict | None:
    path = Path(workdir) / CONFIG_FILE
    return json.loads(path.read_text()) if path.exists() else None


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


class Checkpointer:
    """Step-numbered orbax checkpoints under `workdir/checkpoints`."""

    def __init__(self, workdir: str | Path, max_to_keep: int = 3):
        self.directory = (Path(workdir) / "checkpoints").resolve()
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep,
                                                                 create=True))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, tree: Any) -> None:
        tree = jax.tree.map(np.asarray, tree)
        self.manager.save(step, args=ocp.args.StandardSave(tree))
        self.manager.wait_until_finished()

    def restore(self, step: int, like: Any) -> Any:
        abstract = jax.tree.map(lambda x: np.zeros(np.shape(x), np.asarray(x).dtype), like)
        return self.manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def close(self) -> None:
        self.manager.close()
