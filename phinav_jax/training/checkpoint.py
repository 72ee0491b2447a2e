"""Orbax checkpoints of a training run: the train state, the host buffer and the loop counters,
with the run's config saved beside them; resume from the latest step that reads back intact.

Each step gets a SHA-256 of its leaves (`DIGEST_FILE`, written after orbax finalizes the step);
`Checkpointer.restore_latest` checks it and falls back to the step before (with a one-line warning)
where the latest is truncated or corrupt, moving the bad step to `workdir/corrupt_checkpoints/`.
A failed write (a full or read-only disk) raises `WorkdirError`, naming the step and the folder;
the earlier steps are kept. docs/reliability.md has the faults tried.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from phinav_jax.data.r2r_format import atomic_write_bytes

CONFIG_FILE = "config.json"
DIGEST_FILE = "phinav_sha256.txt"  # inside a step's folder: the digest of its leaves
CORRUPT_DIR = "corrupt_checkpoints"  # where a step that does not read back is moved


class WorkdirError(OSError):
    """The workdir cannot be written (a full or read-only disk); the message names the file."""

    def __str__(self) -> str:  # the message alone, without OSError's "[Errno N]"
        return str(self.args[0]) if self.args else ""


def write_error(what: str, path: str | Path, e: OSError, kept: str = "") -> WorkdirError:
    """A `WorkdirError` for an `OSError` while writing `what` to `path`."""
    reason = e.strerror or str(e)
    err = WorkdirError(f"cannot write {what} to {path}: {reason} (errno {e.errno}); free space "
                       f"or make the folder writable, or use another --workdir"
                       + (f"; {kept}" if kept else ""))
    err.errno, err.strerror, err.filename = e.errno, e.strerror, str(path)
    return err


def tree_digest(tree: Any) -> str:
    """SHA-256 over a tree's leaves (their dtypes, shapes and bytes, in tree order)."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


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
                  "expert.subset_seed": 0, "trainer.updates_per_epoch": 0,
                  "trainer.device_epochs": False, "trainer.epoch_chunk": 64,
                  "trainer.epoch_passes": 1, "trainer.keep_frames": False}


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
    """Step-numbered orbax checkpoints under `workdir/checkpoints`, each with its digest."""

    def __init__(self, workdir: str | Path, max_to_keep: int = 3):
        self.workdir = Path(workdir).resolve()
        self.directory = self.workdir / "checkpoints"
        try:
            self.manager = ocp.CheckpointManager(
                self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep,
                                                                     create=True))
        except OSError as e:
            raise write_error("checkpoints", self.directory, e) from e

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, tree: Any) -> None:
        """Saves `tree` as `step` (then its digest); a failed write raises `WorkdirError` and
        leaves the earlier steps as they were."""
        tree = jax.tree.map(np.asarray, tree)
        kept = sorted(self.manager.all_steps())
        kept_text = f"the earlier checkpoints {kept} are kept" if kept else "no earlier checkpoint"
        # Checked first: an orbax save that fails midway prints tracebacks from its writer
        # threads (asyncio "Event loop is closed") before the error reaches here.
        need = int(1.25 * sum(np.asarray(x).nbytes for x in jax.tree.leaves(tree))) + (1 << 18)
        if not os.access(self.directory, os.W_OK):
            raise write_error(f"checkpoint {step}", self.directory,
                              OSError(errno.EROFS, "the folder is not writable"), kept_text)
        free = shutil.disk_usage(self.directory).free
        if free < need:
            raise write_error(f"checkpoint {step}", self.directory, OSError(
                errno.ENOSPC, f"{os.strerror(errno.ENOSPC)} ({free / 2**20:.2f} MiB free, the "
                f"checkpoint needs about {need / 2**20:.2f} MiB)"), kept_text)
        try:
            self.manager.save(step, args=ocp.args.StandardSave(tree))
            self.manager.wait_until_finished()
            atomic_digest(self.directory / str(step) / DIGEST_FILE, tree_digest(tree))
        except Exception as e:  # orbax wraps some OSErrors (its writer threads)
            os_error = _os_error(e)
            if os_error is None:
                raise
            raise write_error(f"checkpoint {step}", self.directory, os_error, kept_text) from e

    def restore(self, step: int, like: Any) -> Any:
        abstract = jax.tree.map(lambda x: np.zeros(np.shape(x), np.asarray(x).dtype), like)
        return self.manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def restore_latest(self, like: Any,
                       warn: Callable[[str], None] = print) -> tuple[int | None, Any]:
        """(step, tree) of the latest step that reads back and matches its digest, else
        (None, None). A step that does not is moved to `workdir/corrupt_checkpoints/` with a
        one-line warning, and the step before is tried."""
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                tree = self.restore(step, like)
                digest_path = self.directory / str(step) / DIGEST_FILE
                if digest_path.exists():  # absent: killed between orbax's save and the digest
                    want = digest_path.read_text().strip()
                    if tree_digest(tree) != want:
                        raise ValueError(f"its leaves do not match {DIGEST_FILE}")
                return step, tree
            except Exception as e:  # orbax/tensorstore raise many types on a damaged step
                moved = self._set_aside(step)
                reason = " ".join(str(e).split())[:160]
                warn(f"warning: checkpoint {self.directory / str(step)} is corrupt or truncated "
                     f"({type(e).__name__}: {reason}); moved to {moved}, falling back to the "
                     f"one before")
        return None, None

    def _set_aside(self, step: int) -> Path:
        """Moves step `step` out of orbax's sight (kept, not deleted) and reloads the manager."""
        dest_dir = self.workdir / CORRUPT_DIR
        dest_dir.mkdir(exist_ok=True)
        dest, n = dest_dir / str(step), 1
        while dest.exists():
            n += 1
            dest = dest_dir / f"{step}.{n}"
        shutil.move(str(self.directory / str(step)), str(dest))
        self.manager.reload()
        return dest

    def close(self) -> None:
        self.manager.close()


def atomic_digest(path: Path, digest: str) -> None:
    """The digest file, written through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(digest + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _os_error(e: BaseException) -> OSError | None:
    """The `OSError` that `e` is or was raised from (orbax re-raises its threads' errors)."""
    seen = 0
    while e is not None and seen < 8:
        if isinstance(e, OSError):
            return e
        for code in (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT):  # tensorstore's text
            if os.strerror(code) in str(e):
                return OSError(code, os.strerror(code))
        e = e.__cause__ or e.__context__
        seen += 1
    return None
