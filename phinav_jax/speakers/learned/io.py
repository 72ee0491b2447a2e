"""A saved learned speaker: `speaker.msgpack`, `speaker_config.json` and `speaker_vocab.json` in one
folder, written atomically; `load` checks every file and field. Speakers saved before the
example encoder existed (no `example_len` in their config) load as the length-bucket-only model
they were trained as."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from phinav_jax.data.r2r_format import atomic_write_bytes
from phinav_jax.data.vocab import Vocab
from phinav_jax.serialization import restore_params
from phinav_jax.speakers.learned.config import Params, SpeakerConfig, SpeakerFileError
from phinav_jax.speakers.learned.model import init

PARAMS_FILE = "speaker.msgpack"
CONFIG_FILE = "speaker_config.json"
VOCAB_FILE = "speaker_vocab.json"

# SAVE / LOAD


def save(directory: str | Path, params: Params, config: SpeakerConfig, vocab: Vocab) -> None:
    """Writes the speaker (`speaker.msgpack`, `speaker_config.json`, `speaker_vocab.json`) into a
    temporary folder beside `directory`, then renames it to `directory`, so that a reader sees the
    old or the new speaker, never a mix. Other files already in `directory` are kept."""
    if len(vocab) != config.vocab_size:
        raise ValueError(f"save: the vocabulary has {len(vocab)} words, config.vocab_size is "
                         f"{config.vocab_size}")
    directory = Path(directory)
    files = {
        PARAMS_FILE: flax.serialization.to_bytes(jax.tree.map(np.asarray, params)),
        CONFIG_FILE: (json.dumps(config.to_json(), indent=1, sort_keys=True) + "\n").encode(),
        VOCAB_FILE: (json.dumps(vocab.to_json()) + "\n").encode(),
    }
    if directory.exists() and not directory.is_dir():
        raise NotADirectoryError(f"{directory}: exists and is not a folder")
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)
        for name, data in files.items():
            atomic_write_bytes(tmp / name, data)
        if not directory.exists():
            os.rename(tmp, directory)
            return
        old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old-", dir=directory.parent))
        os.rmdir(old)  # a free name for the old folder
        os.rename(directory, old)
        os.rename(tmp, directory)
        for entry in old.iterdir():  # keep what else was there (metrics.json, ...)
            if entry.name not in files:
                os.rename(entry, directory / entry.name)
        shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SpeakerFileError(f"{path}: not valid JSON ({e})") from e


def load(directory: str | Path) -> tuple[Params, SpeakerConfig, Vocab]:
    """Inverse of `save`: (params, config, vocab).

    Raises:
      FileNotFoundError: naming the missing folder or file.
      SpeakerFileError (a ValueError): naming the file and the field that is malformed, the
        parameter that does not match the config, or a vocabulary of another size.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: speaker folder not found; train one with "
                                "`python -m experiments.train_speaker --out=...`")
    paths = {name: directory / name for name in (CONFIG_FILE, VOCAB_FILE, PARAMS_FILE)}
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not found; is {directory} a folder written by "
                                    "`learned.save` (python -m experiments.train_speaker)?")
    config_path, vocab_path, params_path = (paths[n] for n in (CONFIG_FILE, VOCAB_FILE,
                                                                PARAMS_FILE))
    try:
        config = SpeakerConfig.from_json(_read_json(config_path))
    except SpeakerFileError as e:
        msg = str(e)
        raise SpeakerFileError(msg if msg.startswith(str(config_path))
                               else f"{config_path}: {msg}") from e
    try:
        vocab = Vocab.from_json(_read_json(vocab_path))
    except SpeakerFileError:
        raise
    except ValueError as e:
        raise SpeakerFileError(f"{vocab_path}: {e}") from e
    if len(vocab) != config.vocab_size:
        raise SpeakerFileError(f"{vocab_path}: {len(vocab)} words, but field 'vocab_size' of "
                               f"{config_path} is {config.vocab_size}")
    template = jax.eval_shape(lambda: init(config, jax.random.key(0)))
    params = restore_params(params_path, template, config_path, SpeakerFileError)
    return params, config, vocab


def check_vocab(speaker_vocab: Vocab, vocab: Vocab, where: str | Path) -> None:
    """Raises SpeakerFileError unless the speaker's vocabulary is `vocab` (ids must agree)."""
    if speaker_vocab == vocab:
        return
    a, b = speaker_vocab.itos, vocab.itos
    i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
    first = (f"id {i} is {a[i] if i < len(a) else '(none)'!r} in the speaker's, "
             f"{b[i] if i < len(b) else '(none)'!r} in the given one")
    raise SpeakerFileError(f"{where}: the speaker's vocabulary ({len(a)} words) differs from the "
                           f"given one ({len(b)} words): {first}; train the speaker on this "
                           "dataset (python -m experiments.train_speaker)")


