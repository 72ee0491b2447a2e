"""The describer hindsight speaker on the tiny dataset's expert paths: its words stay in the
vocabulary, its error rate is the configured one, each error kind changes the text as it says,
and in-context mode reads the example instruction while zero-shot does not."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.data.path_facts import describe_path
from phinav_jax.data.r2r_format import per_action_locations
from phinav_jax.data.vocab import Vocab, tokenize
from phinav_jax.speakers import make_speaker
from phinav_jax.speakers.base import Request
from phinav_jax.speakers.describer import (ERROR_KINDS, PHRASES, ZERO_SHOT_LEVEL,
                                           DescriberConfig, PhraseBank, applicable, describe,
                                           plan)
from tests.conftest import build_tiny


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("describer") / "tiny"
    build_tiny(root)
    split = load_split(root, "train")
    houses = {h.scene_id: h for h in split.houses}
    paths = []
    for i, ep in enumerate(split.episodes):
        gt = split.gt[str(ep["episode_id"])]
        loc = np.asarray(per_action_locations(gt))  # [T + 1, 3]
        yaw = [split.start_yaw[i]]
        for a in gt["actions"]:
            yaw.append(yaw[-1] + {2: np.radians(15), 3: -np.radians(15)}.get(a, 0.0))
        yaw = np.asarray(yaw[: len(loc)])
        house = houses[ep["scene_id"]]
        paths.append((house, loc, yaw, np.asarray(gt["actions"][: len(loc)]),
                      describe_path(house, loc, yaw, gt["actions"]),
                      ep["instruction"]["instruction_text"]))
    # The tiny vocabulary plus the bank's own words, so that every phrase is usable here.
    extra = [t for v in PHRASES.values() for p in v for t in tokenize(p.replace("{", " {"))
             if not t.startswith("{")]
    bank_vocab = Vocab([*split.vocab.words, *extra, "meters", "halt", "next", "to", "in",
                        "front", "of", "beside", *[str(n) for n in range(30)]])
    return split, paths, PhraseBank(bank_vocab)


def _texts(paths, bank, config, seeds=range(3), example=True):
    return [(d, 1000 * i + s, describe(d, bank, config, 1000 * i + s, ex if example else None))
            for i, (_, _, _, _, d, ex) in enumerate(paths) for s in seeds]


def test_words_stay_in_the_vocabulary_and_rate_zero_has_no_errors(tiny):
    split, paths, bank = tiny
    own = PhraseBank(split.vocab)  # the dataset's own vocabulary: phrases outside it are dropped
    assert any(len(own.tables[k]) < len(PHRASES[k]) for k in PHRASES)
    for mode in ("in_context", "zero_shot"):
        for rate in (0.0, 1.0):
            for b in (own, bank):
                for _, _, out in _texts(paths, b, DescriberConfig(mode, rate)):
                    assert out.text and all(t in b.vocab for t in tokenize(out.text)), out.text
                    assert rate > 0 or out.errors == ()
    # A word taken out of the vocabulary is never written.
    words = [w for w in bank.vocab.words if w not in ("kitchen", "walk", "meters")]
    small = PhraseBank(Vocab(words))
    for _, _, out in _texts(paths, small, DescriberConfig(error_rate=0.4)):
        assert not {"kitchen", "walk", "meters"} & set(tokenize(out.text))


@pytest.mark.parametrize("rate", [0.2, 0.4])
def test_error_rate_is_the_configured_one(tiny, rate):
    _, paths, bank = tiny
    seeds = range(12)
    every = _texts(paths, bank, DescriberConfig(error_rate=1.0), seeds)
    assert all(len(o.errors) == 1 for _, _, o in every)  # every path can carry an error
    outs = _texts(paths, bank, DescriberConfig(error_rate=rate), seeds)
    n, k = len(outs), sum(bool(o.errors) for _, _, o in outs)
    assert n >= 200 and abs(k - n * rate) <= 4 * np.sqrt(n * rate * (1 - rate)), (k, n)
    kinds = Counter(e.kind for _, _, o in outs for e in o.errors)
    assert set(kinds) == set(ERROR_KINDS)
    # The same seed words a path the same at any rate: texts differ only where an error is.
    clean = _texts(paths, bank, DescriberConfig(error_rate=0.0), seeds)
    for (_, _, a), (_, _, b) in zip(clean, outs):
        if not b.errors:
            assert a.text == b.text


def _diff(a: str, b: str) -> tuple[Counter, Counter]:
    ta, tb = Counter(tokenize(a)), Counter(tokenize(b))
    return ta - tb, tb - ta


@pytest.mark.parametrize("kind", ERROR_KINDS)
def test_each_error_kind_changes_the_text_as_it_says(tiny, kind):
    _, paths, bank = tiny
    checked = 0
    for desc, seed, bad in _texts(paths, bank, DescriberConfig("zero_shot", 1.0, (kind,))):
        good = describe(desc, bank, DescriberConfig("zero_shot", 0.0), seed)
        if not bad.errors:  # e.g. no left or right turn on the path: nothing to get wrong
            assert not applicable(plan(desc, bank, ZERO_SHOT_LEVEL, True), desc, bank, [kind])
            assert bad == good
            continue
        (err,) = bad.errors
        assert err.kind == kind and bad.text != good.text
        lost, gained = _diff(good.text, bad.text)
        seen = {lm.category for lm in desc.all_landmarks()}
        if kind == "wrong_turn":  # "left" said for "right" (or back), nothing else changed
            was, now = err.was.split()[-1], err.now.split()[-1]
            assert {was, now} == {"left", "right"}
            assert lost == Counter([was]) and gained == Counter([now])
        elif kind in ("wrong_room", "absent_object"):  # one name for another
            want_lost, want_gained = _diff(err.was, err.now)
            assert lost == want_lost and gained == want_gained
            if kind == "absent_object":
                assert err.now not in seen and err.was in seen
            else:
                assert err.now != err.was
        elif kind == "skip_segment":  # one clause fewer, the others as they were
            assert len(bad.clauses) == len(good.clauses) - 1
            i = next((j for j, (x, y) in enumerate(zip(good.clauses, bad.clauses)) if x != y),
                     len(bad.clauses))
            assert good.clauses[:i] + good.clauses[i + 1:] == bad.clauses
        elif kind == "merge_segments":  # two legs as one: one clause fewer, one turn lost
            n = len(bad.clauses)
            assert n == len(good.clauses) - 1
            assert any(bad.clauses[:j] == good.clauses[:j] and bad.clauses[j + 1:]
                       == good.clauses[j + 2:] and bad.clauses[j] != good.clauses[j]
                       for j in range(n))
        elif kind == "wrong_stop":  # the stop by a landmark seen elsewhere on the path
            category = err.now.split(" the ", 1)[1]
            near = {lm.category for lm in desc.stop.landmarks}
            assert category in seen and category not in near
            assert bad.clauses[:-1] == good.clauses[:-1] and category in bad.clauses[-1]
        checked += 1
    assert checked >= 6  # a few paths of the tiny set at least (wrong_stop: 3)


def test_in_context_reads_the_example_and_zero_shot_does_not(tiny):
    _, paths, bank = tiny
    short, long = "Go left and stop.", " ".join(["walk ahead then turn left."] * 12)
    lengths = {"short": [], "long": []}
    for _, _, _, _, desc, _ in paths:
        for s in range(2):
            a = describe(desc, bank, DescriberConfig("in_context"), s, short)
            b = describe(desc, bank, DescriberConfig("in_context"), s, long)
            lengths["short"].append(len(tokenize(a.text)))
            lengths["long"].append(len(tokenize(b.text)))
            # Sentence structure: one sentence like the short example; more like the long one.
            assert a.text.count(".") == 1
            assert b.text.count(".") == min(12, len(b.clauses))
            z1 = describe(desc, bank, DescriberConfig("zero_shot"), s, short)
            z2 = describe(desc, bank, DescriberConfig("zero_shot"), s, long)
            assert z1 == z2 == describe(desc, bank, DescriberConfig("zero_shot"), s, None)
    assert np.mean(lengths["short"]) + 5 < np.mean(lengths["long"])
    # Word choice: the example's words are preferred where the bank offers them.
    halts = halt_words = 0
    for _, _, _, _, desc, _ in paths:
        text = describe(desc, bank, DescriberConfig("in_context"), 0,
                        "Go into the hall and halt in the bedroom.").text
        halts += 1
        halt_words += "halt" in tokenize(text)
    assert halt_words == halts


def test_backend_records_errors_and_refuses_bad_options(tiny):
    split, paths, bank = tiny
    reqs = [Request(house=h, pose=np.concatenate([loc[:, :2], yaw[:, None]], 1).astype(
        np.float32), actions=acts, example=ex) for h, loc, yaw, acts, _, ex in paths]
    speaker = make_speaker("describer", "in_context", vocab=bank.vocab, error_rate=0.4)
    texts = speaker(reqs, np.random.default_rng(0))
    again = make_speaker("describer", "in_context", vocab=bank.vocab, error_rate=0.4)(
        reqs, np.random.default_rng(0))
    assert texts == again and len(texts) == len(reqs)
    assert [d.text for d in speaker.last] == texts
    assert sum(speaker.error_counts.values()) == sum(len(d.errors) for d in speaker.last) > 0
    assert speaker.error_rate() == pytest.approx(np.mean([bool(d.errors) for d in speaker.last]))
    with pytest.raises(ValueError, match="no template mode"):
        make_speaker("describer", "template", vocab=bank.vocab)
    with pytest.raises(ValueError, match="needs the dataset's vocabulary"):
        make_speaker("describer", "in_context")
    with pytest.raises(ValueError, match="unknown or no error kind"):
        make_speaker("describer", vocab=bank.vocab, kinds=("typo",))
    with pytest.raises(ValueError, match=r"error_rate must be in \[0, 1\]"):
        make_speaker("describer", vocab=bank.vocab, error_rate=1.5)
