"""phinav_jax/evaluation/language.py: the caption tokeniser, and BLEU / ROUGE-L / CIDEr against
the COCO caption toolkit's own scorers (pycocoevalcap) and hand computations on fixed texts with
several references, the empty hypothesis and bad input."""

from __future__ import annotations

import math

import pytest
from pycocoevalcap.bleu.bleu import Bleu
from pycocoevalcap.cider.cider import Cider
from pycocoevalcap.rouge.rouge import Rouge

from phinav_jax.evaluation import language as lang

HYPS = [
    "Walk past the red chair, and stop next to the door.",
    "turn left and go up the stairs",
    "Exit the bedroom; you'll see a sofa. Wait there!",
]
REFS = [
    ["walk past the chair and stop by the door", "Go past the red chair. Stop at the door.",
     "walk forward past the chair and wait next to the door"],
    ["Turn left, walk up the stairs and stop.", "go up the stairs on your left"],
    ["Leave the bedroom and wait by the sofa.", "exit the room, then wait near the couch",
     "walk out of the bedroom and stop in front of the sofa", "go to the sofa"],
]


def _toolkit(hyps: list[str], refs: list[list[str]]) -> tuple[dict, dict]:
    """The toolkit's (gts, res) dicts of texts tokenised by hand (no PTBTokenizer: no Java)."""
    gts = {i: [" ".join(lang.tokenize(r)) for r in rs] for i, rs in enumerate(refs)}
    res = {i: [" ".join(lang.tokenize(h))] for i, h in enumerate(hyps)}
    return gts, res


def test_tokenize_lowercases_and_drops_punctuation() -> None:
    assert lang.tokenize("Turn left, then you'll see 2 chairs.") == [
        "turn", "left", "then", "you", "ll", "see", "2", "chairs"]
    assert lang.tokenize("  Go--UP the stairs!!  (slowly)\n") == ["go", "up", "the", "stairs",
                                                                 "slowly"]
    assert lang.tokenize("") == [] and lang.tokenize(None) == [] and lang.tokenize("?!.") == []
    assert lang.normalize_caption("Stop. At the DOOR") == "stop at the door"


def test_scores_equal_the_toolkit_scorers() -> None:
    gts, res = _toolkit(HYPS, REFS)
    bleu, _ = Bleu(4).compute_score(gts, res, verbose=0)
    rouge, _ = Rouge().compute_score(gts, res)
    cider, _ = Cider().compute_score(gts, res)
    want = {"bleu1": 100 * bleu[0], "bleu4": 100 * bleu[3], "rouge_l": 100 * rouge,
            "cider": 100 * cider}
    got = lang.caption_scores(HYPS, REFS)
    assert set(got) == set(lang.LANGUAGE_KEYS)
    for k in lang.LANGUAGE_KEYS:
        assert got[k] == pytest.approx(want[k], rel=1e-12), k
    assert lang.bleu(HYPS, REFS, 1) == pytest.approx(want["bleu1"], rel=1e-12)
    assert lang.bleu(HYPS, REFS, 4) == pytest.approx(want["bleu4"], rel=1e-12)
    assert lang.bleu(HYPS, REFS, 2) == pytest.approx(100 * bleu[1], rel=1e-12)
    assert lang.rouge_l(HYPS, REFS) == pytest.approx(want["rouge_l"], rel=1e-12)
    assert lang.cider(HYPS, REFS) == pytest.approx(want["cider"], rel=1e-12)
    # Non-trivial values: partial matches, BLEU-4 below BLEU-1, CIDEr positive.
    assert 0 < got["bleu4"] < got["bleu1"] < 100 and 0 < got["rouge_l"] < 100
    assert got["cider"] > 0
    m = lang.language_metrics(HYPS, REFS)
    assert m["words"] == pytest.approx((11 + 7 + 10) / 3) and m["cider"] == got["cider"]


def test_rouge_l_is_the_toolkit_definition_by_hand() -> None:
    # LCS with "walk to the red door": 4 -> P 4/4, R 4/5; with "go to the door now please":
    # 3 -> P 3/4, R 3/6. Best P = 1 and best R = 0.8, taken separately:
    # F = (1 + 1.2^2) P R / (R + 1.2^2 P).
    hyp, refs = ["walk to the door"], [["walk to the red door", "go to the door now please"]]
    p, r = 1.0, 0.8
    want = (1 + 1.44) * p * r / (r + 1.44 * p)
    assert lang.rouge_l(hyp, refs) == pytest.approx(100 * want, abs=1e-9)
    # Best precision and best recall from different references: "a b" against "a b x y z q"
    # (LCS 2: P 1, R 2/6) and "b a" (LCS 1: P 1/2, R 1/2) gives P = 1 and R = 1/2.
    assert lang.rouge_l(["a b"], [["a b x y z q", "b a"]]) == pytest.approx(
        100 * (2.44 * 1.0 * 0.5) / (0.5 + 1.44 * 1.0), abs=1e-9)


def test_bleu_is_corpus_level_with_brevity_penalty() -> None:
    # "the door" against "walk to the door": unigram precision 1, BP = exp(1 - 4 / 2).
    assert lang.bleu(["the door"], [["walk to the door"]], 1) == pytest.approx(
        100 * math.exp(-1.0), rel=1e-6)
    # The closest reference length is used: with a 2-word reference beside it, BP = 1.
    assert lang.bleu(["the door"], [["walk to the door", "a door"]], 1) == pytest.approx(
        100.0, rel=1e-6)
    # Corpus-level: counts summed over hypotheses, not a mean of sentence scores.
    hyps, refs = ["the door", "walk to the stairs"], [["walk to the door"], ["walk to the stairs"]]
    assert lang.bleu(hyps, refs, 1) == pytest.approx(100 * math.exp(1 - 8 / 6), rel=1e-6)
    assert lang.bleu(["Walk to the door."], [["walk to the DOOR"]], 4) == pytest.approx(100.0)
    assert lang.sacrebleu_bleu(["Walk to the door."], [["walk to the DOOR"]], 4) == \
        pytest.approx(100.0)


def test_cider_idf_is_over_the_corpus() -> None:
    # One path: every n-gram is in the one document, IDF = log(1) - log(1) = 0.
    assert lang.cider(["walk to the door"], [["walk to the door"]]) == 0.0
    # A hypothesis equal to its one reference scores the toolkit's maximum, 10 (x100).
    same = lang.cider(["walk to the door", "go up the stairs"],
                      [["walk to the door"], ["go up the stairs"]])
    assert same == pytest.approx(1000.0)
    # Partial matches score between; the first pair alone (a corpus of one) scores 0.
    hyps, refs = ["walk to the door", "go up the stairs"], [["walk to the red door"],
                                                            ["go up the stairs now"]]
    assert 0 < lang.cider(hyps, refs) < 1000.0
    assert lang.cider(hyps[:1], refs[:1]) == 0.0


def test_empty_hypothesis_scores_zero() -> None:
    for empty in ("", None, " ,. "):
        scores = lang.caption_scores([empty], [["walk to the door", "go to the door"]])
        assert scores == {"bleu1": 0.0, "bleu4": 0.0, "rouge_l": 0.0, "cider": 0.0}, empty
    # Beside a perfect one: the empty text scores 0, the corpus does not crash.
    scores = lang.caption_scores(["", "go up the stairs", "walk to the door"],
                                 [["walk to the door"], ["go up the stairs"], ["walk to the door"]])
    assert scores["rouge_l"] == pytest.approx(200.0 / 3)
    assert 0 < scores["bleu1"] < 100 and scores["cider"] > 0
    assert lang.language_metrics([None], [["a b"]])["words"] == 0.0


def test_bad_input_is_a_one_line_error() -> None:
    with pytest.raises(ValueError, match="2 hypotheses but 1 reference lists") as err:
        lang.caption_scores(["a", "b"], [["a"]])
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="hypothesis 0 has no reference"):
        lang.rouge_l(["a b"], [[]])
    with pytest.raises(ValueError, match="no hypotheses"):
        lang.bleu([], [])
    with pytest.raises(TypeError, match="list of texts"):
        lang.cider("a b", [["a b"]])
    with pytest.raises(ValueError, match="max_order must be 1 to 4"):
        lang.bleu(["a"], [["a"]], 5)
