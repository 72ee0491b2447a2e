"""R2R-CE-style instruction vocabulary: tokenisation, ids, and VLN-CE's `instruction_vocab` JSON.

The special tokens are spelled and ordered as habitat-lab's `VocabFromText` writes them
(habitat/datasets/utils.py: `<pad>`, `<unk>`, `<s>`, `</s>`, so PAD_INDEX 0 and UNK_INDEX 1, as in
R2R-CE's files). habitat's `VocabDict` prepends its own `<unk>` to a word list without one, which
would shift every index by one; with these spellings it keeps the list as it is. Datasets of
format version 1 spelled them `<PAD>`, `<UNK>`, `<BOS>`, `<EOS>`: `Vocab.from_json` reads both.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

# A decimal number ("2.5"), or a run of letters and digits with apostrophes inside ("you'll").
_TOKEN = re.compile(r"\d+\.\d+|[^\W_]+(?:'[^\W_]+)*")
JSON_KEYS = ("word_list", "word2idx_dict", "itos", "stoi", "num_vocab", "UNK_INDEX", "PAD_INDEX")


def tokenize(text: str) -> list[str]:
    """Lowercase words and numbers; apostrophes inside words kept, all other punctuation dropped.

    Args:
      text: an instruction.

    Returns:
      The tokens, e.g. "Turn left, then you'll see 2 chairs." -> [turn, left, then, you'll, see,
      2, chairs]. Commas and periods are never tokens.
    """
    return _TOKEN.findall(text.lower())


class Vocab:
    """Word <-> index table whose first four entries are the special tokens."""

    PAD, UNK, BOS, EOS = 0, 1, 2, 3
    SPECIALS = ("<pad>", "<unk>", "<s>", "</s>")  # habitat's PAD, UNK, START and END tokens
    LEGACY_SPECIALS = ("<PAD>", "<UNK>", "<BOS>", "<EOS>")  # format version 1's spellings

    def __init__(self, words: Iterable[str]):
        """A vocabulary of the special tokens followed by `words` (in order, without repeats)."""
        itos = list(self.SPECIALS)
        seen = set(itos)
        for w in words:
            if w not in seen:
                itos.append(w)
                seen.add(w)
        self.itos: list[str] = itos
        self.stoi: dict[str, int] = {w: i for i, w in enumerate(itos)}

    def __len__(self) -> int:
        return len(self.itos)

    def __contains__(self, word: str) -> bool:
        return word in self.stoi

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Vocab) and self.itos == other.itos

    def __repr__(self) -> str:
        return f"Vocab({len(self)} words)"

    @property
    def words(self) -> list[str]:
        """The words after the special tokens."""
        return self.itos[len(self.SPECIALS):]

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 1) -> Vocab:
        """The words of `texts` seen at least `min_count` times, by descending count then A-Z.

        Args:
          texts: instructions (typically the train split's).
          min_count: rarer words are left out and encode as UNK.

        Returns:
          A vocabulary that is the same for the same texts in any order.
        """
        if min_count < 1:
            raise ValueError(f"min_count must be >= 1, got {min_count}")
        counts = Counter(tok for text in texts for tok in tokenize(text))
        kept = [w for w, c in counts.items() if c >= min_count and w not in cls.SPECIALS]
        return cls(sorted(kept, key=lambda w: (-counts[w], w)))

    def encode(
        self, text: str, max_len: int = 200, return_truncated: bool = False, bos_eos: bool = False
    ) -> list[int] | tuple[list[int], int]:
        """Token ids of `text`, cut or padded with PAD to exactly `max_len`.

        Args:
          text: the instruction.
          max_len: length of the result (VLN-CE uses 200).
          return_truncated: also return how many tokens were cut off the end.
          bos_eos: wrap the tokens in BOS ... EOS (counted in `max_len`).

        Returns:
          ids, or (ids, n_cut) when `return_truncated`.
        """
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        ids = [self.stoi.get(tok, self.UNK) for tok in tokenize(text)]
        if bos_eos:
            ids = [self.BOS] + ids + [self.EOS]
        n_cut = max(len(ids) - max_len, 0)
        ids = ids[:max_len] + [self.PAD] * max(max_len - len(ids), 0)
        return (ids, n_cut) if return_truncated else ids

    def decode(self, ids: Iterable[int]) -> str:
        """Words of `ids` joined by spaces; PAD and BOS are skipped, EOS ends the text."""
        words = []
        for i in ids:
            i = int(i)
            if i == self.EOS:
                break
            if i in (self.PAD, self.BOS):
                continue
            words.append(self.itos[i] if 0 <= i < len(self.itos) else self.SPECIALS[self.UNK])
        return " ".join(words)

    def to_json(self) -> dict[str, Any]:
        """VLN-CE's `instruction_vocab` layout (habitat's VocabDict fields)."""
        return {
            "word_list": list(self.itos),
            "word2idx_dict": dict(self.stoi),
            "itos": list(self.itos),
            "stoi": dict(self.stoi),
            "num_vocab": len(self.itos),
            "UNK_INDEX": self.UNK,
            "PAD_INDEX": self.PAD,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Vocab:
        """Inverse of `to_json`, checking every key; the upper-case special tokens of format
        version 1 (`LEGACY_SPECIALS`, same indices) are read as habitat's spellings.

        Args:
          d: an `instruction_vocab` object.

        Returns:
          The vocabulary (its special tokens always spelled as `SPECIALS`).

        Raises:
          ValueError: naming the first key that is missing or inconsistent.
        """
        if not isinstance(d, dict):
            raise ValueError(f"instruction_vocab must be an object, got {type(d).__name__}")
        for key in JSON_KEYS:
            if key not in d:
                raise ValueError(f"instruction_vocab is missing key {key!r}")
        words = d["word_list"]
        if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
            raise ValueError("instruction_vocab key 'word_list' must be a list of strings")
        if len(set(words)) != len(words):
            raise ValueError("instruction_vocab key 'word_list' has repeated words")
        head = words[: len(cls.SPECIALS)]
        if head != list(cls.SPECIALS) and head != list(cls.LEGACY_SPECIALS):
            raise ValueError(f"instruction_vocab key 'word_list' must start with {cls.SPECIALS} "
                             f"(or format version 1's {cls.LEGACY_SPECIALS})")
        index = {w: i for i, w in enumerate(words)}
        _check(d, "word2idx_dict", index)
        _check(d, "itos", words)
        _check(d, "stoi", index)
        _check(d, "num_vocab", len(words))
        _check(d, "UNK_INDEX", cls.UNK)
        _check(d, "PAD_INDEX", cls.PAD)
        rest = words[len(cls.SPECIALS):]
        clash = sorted(set(rest) & set(cls.SPECIALS))
        if clash:
            raise ValueError(f"instruction_vocab key 'word_list' holds {clash[0]!r} after the "
                             "special tokens")
        return cls(rest)


def _check(d: dict[str, Any], key: str, expected: Sequence | dict | int) -> None:
    value = d[key]
    if type(value) is not type(expected) or value != expected:
        shown = repr(value) if not isinstance(value, (list, dict)) else f"a {type(value).__name__}"
        raise ValueError(f"instruction_vocab key {key!r} does not match 'word_list' (got {shown})")
