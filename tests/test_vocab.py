"""Tokenisation, the vocabulary round trip, VLN-CE's JSON layout and its validation, habitat's
spelling of the special tokens and format version 1's."""

from __future__ import annotations

import json

import numpy as np
import pytest

from phinav_jax.data import annotator
from phinav_jax.data.vocab import JSON_KEYS, Vocab, tokenize
from tests import houses

TEXTS = [
    "Walk past the red sofa, then turn left.",
    "Turn LEFT and stop next to the fridge. You'll see it.",
    "Go about 2.5 meters, then stop. Don't go into the kitchen!",
]


def test_tokenize():
    assert tokenize("Turn left, then you'll see 2 chairs.") == [
        "turn", "left", "then", "you'll", "see", "2", "chairs"]
    assert tokenize("Walk 2.5 meters. Stop.") == ["walk", "2.5", "meters", "stop"]
    assert tokenize("'Quoted' -- a u-turn; (maybe)?") == ["quoted", "a", "u", "turn", "maybe"]
    assert "," not in tokenize("a, b. c") and "." not in tokenize("a, b. c")


def test_build_order_and_specials():
    v = Vocab.build(TEXTS)
    assert v.itos[:4] == ["<pad>", "<unk>", "<s>", "</s>"]  # habitat's VocabFromText order
    assert (v.PAD, v.UNK, v.BOS, v.EOS) == (0, 1, 2, 3)
    assert v.itos[4:7] == ["the", "go", "left"]  # "the" 3 times, then A-Z among the 2s
    counts = [sum(tokenize(t).count(w) for t in TEXTS) for w in v.words]
    assert counts == sorted(counts, reverse=True)
    ties = [w for w, c in zip(v.words, counts, strict=True) if c == 1]
    assert ties == sorted(ties)
    assert Vocab.build(TEXTS[::-1]) == v  # order of the texts does not matter
    assert "sofa" not in Vocab.build(TEXTS, min_count=2)
    with pytest.raises(ValueError):
        Vocab.build(TEXTS, min_count=0)


def test_encode_decode_round_trip():
    v = Vocab.build(TEXTS)
    ids = v.encode(TEXTS[0])
    assert len(ids) == 200 and ids[8:] == [v.PAD] * 192
    assert v.decode(ids) == " ".join(tokenize(TEXTS[0]))
    assert v.encode("walk by the purple piano", 6) == [v.stoi["walk"], v.UNK, v.stoi["the"],
                                                       v.UNK, v.UNK, v.PAD]
    ids, n_cut = v.encode(TEXTS[1], max_len=5, return_truncated=True)
    assert len(ids) == 5 and n_cut == len(tokenize(TEXTS[1])) - 5
    assert v.encode(TEXTS[0], 50, return_truncated=True)[1] == 0
    ids = v.encode(TEXTS[0], 12, bos_eos=True)
    assert ids[0] == v.BOS and ids[9] == v.EOS and v.decode(ids) == " ".join(tokenize(TEXTS[0]))
    with pytest.raises(ValueError):
        v.encode("x", 0)


def test_json_layout_and_round_trip():
    v = Vocab.build(TEXTS)
    d = json.loads(json.dumps(v.to_json()))
    assert set(d) == set(JSON_KEYS)
    assert d["word_list"] == d["itos"] == v.itos and d["num_vocab"] == len(v)
    assert d["word2idx_dict"] == d["stoi"] == {w: i for i, w in enumerate(v.itos)}
    assert (d["UNK_INDEX"], d["PAD_INDEX"]) == (1, 0)
    assert Vocab.from_json(d) == v


def habitat_indices(word_list: list[str]) -> tuple[list[str], int | None, int | None]:
    """What habitat-lab's VocabDict._build (habitat/datasets/utils.py) makes of a word list: it
    puts "<unk>" in front when the list lacks it; (its word list, UNK_INDEX, PAD_INDEX)."""
    words = word_list if "<unk>" in word_list else ["<unk>"] + word_list
    index = {w: i for i, w in enumerate(words)}
    return words, index.get("<unk>"), index.get("<pad>")


def test_habitat_reads_the_same_indices():
    d = Vocab.build(TEXTS).to_json()
    words, unk, pad = habitat_indices(d["word_list"])
    assert words == d["word_list"] and (unk, pad) == (d["UNK_INDEX"], d["PAD_INDEX"]) == (1, 0)
    # version 1's spelling: habitat prepends its own <unk>, every index one off
    legacy = ["<PAD>", "<UNK>", "<BOS>", "<EOS>"] + d["word_list"][4:]
    words, unk, pad = habitat_indices(legacy)
    assert words[1:] == legacy and (unk, pad) == (0, None)


def test_version_1_spelling_is_read_as_habitat_spells_it():
    v = Vocab.build(TEXTS)
    d = v.to_json()
    old = dict(zip(Vocab.SPECIALS, Vocab.LEGACY_SPECIALS))
    d["word_list"] = d["itos"] = [old.get(w, w) for w in d["word_list"]]
    d["word2idx_dict"] = d["stoi"] = {w: i for i, w in enumerate(d["word_list"])}
    assert d["word_list"][:2] == ["<PAD>", "<UNK>"]
    back = Vocab.from_json(d)
    assert back == v and back.itos[:4] == list(Vocab.SPECIALS)
    assert back.encode(TEXTS[0]) == v.encode(TEXTS[0])  # the same ids
    assert back.to_json() == v.to_json()
    mixed = dict(d, word_list=["<pad>", "<UNK>"] + d["word_list"][2:])
    with pytest.raises(ValueError, match="word_list' must start with"):
        Vocab.from_json(mixed)
    dup = v.to_json()
    dup["word_list"] = dup["itos"] = dup["word_list"] + ["<PAD>"]  # not an error: a word
    dup["word2idx_dict"] = dup["stoi"] = {w: i for i, w in enumerate(dup["word_list"])}
    dup["num_vocab"] += 1
    assert Vocab.from_json(dup).itos[-1] == "<PAD>"
    clash = v.to_json()
    clash["word_list"] = clash["itos"] = clash["word_list"] + ["<unk>"]
    with pytest.raises(ValueError, match="repeated words"):
        Vocab.from_json(clash)
    d["word_list"] = d["itos"] = d["word_list"] + ["<pad>"]  # old head, a new spelling later
    d["word2idx_dict"] = d["stoi"] = {w: i for i, w in enumerate(d["word_list"])}
    d["num_vocab"] += 1
    with pytest.raises(ValueError, match="holds '<pad>' after the special tokens"):
        Vocab.from_json(d)


@pytest.mark.parametrize("key", JSON_KEYS)
def test_from_json_missing_key(key):
    d = Vocab.build(TEXTS).to_json()
    del d[key]
    with pytest.raises(ValueError, match=key):
        Vocab.from_json(d)


@pytest.mark.parametrize(
    "key, value",
    [("word_list", ["a", "b"]), ("word_list", "abc"), ("word2idx_dict", {"<PAD>": 0}),
     ("itos", []), ("stoi", {"x": 5}), ("num_vocab", 3), ("UNK_INDEX", 2), ("PAD_INDEX", 1)],
)
def test_from_json_bad_value(key, value):
    d = Vocab.build(TEXTS).to_json()
    d[key] = value
    with pytest.raises(ValueError, match=key):
        Vocab.from_json(d)
    with pytest.raises(ValueError):
        Vocab.from_json([1, 2])


def test_annotator_texts_deterministic_vocab():
    rng = np.random.default_rng(0)
    descs = [houses.random_description(rng) for _ in range(30)]
    texts = [t for d in descs for t in annotator.annotate(d, np.random.default_rng(1))]
    a, b = Vocab.build(texts), Vocab.build(list(reversed(texts)))
    assert a == b and a.to_json() == b.to_json()
    for t in texts[:20]:
        assert a.decode(a.encode(t)) == " ".join(tokenize(t))
