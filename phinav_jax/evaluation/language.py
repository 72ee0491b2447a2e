"""Instruction-generation metrics (paper Sec. 4, "Instruction generation") as the speaker papers
report them: the COCO caption evaluation toolkit (`pycocoevalcap`) BLEU-1, BLEU-4, ROUGE-L and
CIDEr of hypotheses against several references each, on a 0-100 scale.

Speaker-Follower (Fried et al. 2018) and EnvDrop (Tan et al. 2019) score generated instructions
with that toolkit. Its scorers are called here directly (pure Python), on texts tokenised by
`tokenize` below instead of the toolkit's PTBTokenizer (which needs Java):

  BLEU-n   `pycocoevalcap.bleu.Bleu`: corpus BLEU (clipped n-gram counts summed over the
           corpus, geometric mean up to n, brevity penalty from the closest reference length).
  ROUGE-L  `pycocoevalcap.rouge.Rouge`: per hypothesis, the LCS precision and recall are each
           maximised over the references separately, then F with beta = 1.2; the mean over
           hypotheses. (rouge-score's best-reference F1, used before, reads lower.)
  CIDEr    `pycocoevalcap.cider.Cider` (its implementation is CIDEr-D's: Gaussian length
           penalty sigma = 6, clipped counts, x10): TF-IDF n-gram similarity whose IDF is
           computed over the references of the evaluated corpus itself, so the same hypothesis
           scores differently in another corpus, and a corpus of one path scores 0.

All scores are multiplied by 100 (CIDEr is not bounded by 100). `sacrebleu_bleu` keeps the
sacrebleu corpus BLEU of earlier reports as a secondary number; no table prints it.

Each path of the dataset has several instructions (episodes that share a `trajectory_id`); a
generated instruction is scored against all of them.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from pycocoevalcap.bleu.bleu import Bleu
from pycocoevalcap.cider.cider import Cider
from pycocoevalcap.rouge.rouge import Rouge
from sacrebleu.metrics import BLEU

from phinav_jax.data.vocab import tokenize as vocab_tokenize

LANGUAGE_KEYS = ("bleu1", "bleu4", "rouge_l", "cider")

# A run of characters that are neither letters nor digits separates words and is dropped.
_SEPARATOR = re.compile(r"[\W_]+")


def tokenize(text: str | None) -> list[str]:
    """The speaker papers' caption tokenisation: lower-case, every run of punctuation or
    whitespace is a separator (punctuation removed), then the words.

    Speaker-Follower splits instructions at non-word characters; the COCO toolkit's PTB
    tokenizer drops punctuation tokens. Unlike `phinav_jax.data.vocab.tokenize`, an apostrophe
    also splits ("you'll" -> you, ll).

    Args:
        text: A text; None counts as an empty text.

    Returns:
        The words, e.g. "Turn left, then you'll see 2 chairs." -> [turn, left, then, you, ll,
        see, 2, chairs].
    """
    return [w for w in _SEPARATOR.split((text or "").lower()) if w]


def normalize_caption(text: str | None) -> str:
    """`tokenize`'s words joined by single spaces (what the toolkit's scorers split on)."""
    return " ".join(tokenize(text))


def normalize(text: str) -> str:
    """The dataset tokenizer's words joined by single spaces (keeps in-word apostrophes; the
    form the POS tagger of experiments/instruction_alignment.py reads)."""
    return " ".join(vocab_tokenize(text))


def _check(hypotheses: Sequence[str | None], references_list: Sequence[Sequence[str]],
           normalise: bool) -> tuple[list[str], list[list[str]]]:
    if isinstance(hypotheses, str) or isinstance(references_list, str):
        raise TypeError("hypotheses must be a list of texts and references_list a list of lists "
                        "of texts")
    if len(hypotheses) != len(references_list):
        raise ValueError(f"{len(hypotheses)} hypotheses but {len(references_list)} reference "
                         "lists: give one list of references per hypothesis")
    if not hypotheses:
        raise ValueError("no hypotheses to score")
    hyps, refs = [], []
    for i, (h, rs) in enumerate(zip(hypotheses, references_list)):
        if isinstance(rs, str):
            raise TypeError(f"references_list[{i}] must be a list of texts, got a string")
        rs = [r for r in rs if r is not None]
        if not rs:
            raise ValueError(f"hypothesis {i} has no reference")
        h = h or ""
        hyps.append(normalize_caption(h) if normalise else " ".join(h.split()))
        refs.append([normalize_caption(r) if normalise else " ".join(r.split()) for r in rs])
    return hyps, refs


def _corpus(hyps: list[str], refs: list[list[str]]) -> tuple[dict, dict]:
    """The toolkit's (gts, res) dicts: id -> references, id -> [hypothesis]."""
    return {i: rs for i, rs in enumerate(refs)}, {i: [h] for i, h in enumerate(hyps)}


def bleu(hypotheses: Sequence[str | None], references_list: Sequence[Sequence[str]],
         max_order: int = 4, normalise: bool = True) -> float:
    """The toolkit's corpus BLEU-`max_order` of hypotheses [N] against references_list [N][R_i]
    (any number of references each), 0-100.

    Args:
        hypotheses: One text each (None or "" counts as an empty text).
        references_list: The references of each hypothesis.
        max_order: The longest n-gram, 1 to 4 as the toolkit reports.
        normalise: Tokenise both sides with `tokenize` first (else split on whitespace only).

    Returns:
        BLEU-`max_order` x 100.
    """
    if not 1 <= max_order <= 4:
        raise ValueError(f"max_order must be 1 to 4 (the toolkit's BLEU-1..4), got {max_order}")
    hyps, refs = _check(hypotheses, references_list, normalise)
    gts, res = _corpus(hyps, refs)
    scores, _ = Bleu(max_order).compute_score(gts, res, verbose=0)
    return 100.0 * float(scores[max_order - 1])


def rouge_l(hypotheses: Sequence[str | None], references_list: Sequence[Sequence[str]],
            normalise: bool = True) -> float:
    """The toolkit's ROUGE-L (beta 1.2; best LCS precision and best recall over the references
    taken separately), mean over hypotheses, 0-100.

    Args:
        hypotheses: One text each (None or "" counts as an empty text, scoring 0).
        references_list: The references of each hypothesis.
        normalise: Tokenise both sides with `tokenize` first.

    Returns:
        ROUGE-L x 100.
    """
    hyps, refs = _check(hypotheses, references_list, normalise)
    gts, res = _corpus(hyps, refs)
    score, _ = Rouge().compute_score(gts, res)
    return 100.0 * float(score)


def cider(hypotheses: Sequence[str | None], references_list: Sequence[Sequence[str]],
          normalise: bool = True) -> float:
    """The toolkit's CIDEr (IDF over this corpus's references), mean over hypotheses, x100.

    Args:
        hypotheses: One text each (None or "" counts as an empty text, scoring 0).
        references_list: The references of each hypothesis.
        normalise: Tokenise both sides with `tokenize` first.

    Returns:
        CIDEr x 100 (the toolkit's value is about 0-10; 0 for a corpus of one hypothesis).
    """
    hyps, refs = _check(hypotheses, references_list, normalise)
    gts, res = _corpus(hyps, refs)
    score, _ = Cider().compute_score(gts, res)
    return 100.0 * float(score)


def sacrebleu_bleu(hypotheses: Sequence[str | None], references_list: Sequence[Sequence[str]],
                   max_order: int = 4, normalise: bool = True) -> float:
    """sacrebleu's corpus BLEU (no smoothing, closest reference length), 0-100: the BLEU of
    reports made before the toolkit's scores; a secondary number that no table prints.

    Args:
        hypotheses: One text each (None or "" counts as an empty text).
        references_list: The references of each hypothesis.
        max_order: The longest n-gram.
        normalise: Tokenise both sides with `tokenize` first (else sacrebleu's "13a").

    Returns:
        BLEU-`max_order` x 100.
    """
    if max_order < 1:
        raise ValueError(f"max_order must be >= 1, got {max_order}")
    hyps, refs = _check(hypotheses, references_list, normalise)
    width = max(len(r) for r in refs)
    # sacrebleu wants reference streams of equal length; None marks a missing reference.
    streams = [[r[j] if j < len(r) else None for r in refs] for j in range(width)]
    metric = BLEU(max_ngram_order=max_order, smooth_method="none",
                  tokenize="none" if normalise else "13a")
    return float(metric.corpus_score(hyps, streams).score)


def caption_scores(hypotheses: Sequence[str | None], references_list: Sequence[Sequence[str]],
                   normalise: bool = True) -> dict[str, float]:
    """The toolkit's BLEU-1, BLEU-4, ROUGE-L and CIDEr (x100) of one corpus, keys
    `LANGUAGE_KEYS`, the texts tokenised once.

    Args:
        hypotheses: One text each (None or "" counts as an empty text).
        references_list: The references of each hypothesis.
        normalise: Tokenise both sides with `tokenize` first.

    Returns:
        {"bleu1", "bleu4", "rouge_l", "cider"} -> score.
    """
    hyps, refs = _check(hypotheses, references_list, normalise)
    gts, res = _corpus(hyps, refs)
    b, _ = Bleu(4).compute_score(gts, res, verbose=0)
    r, _ = Rouge().compute_score(gts, res)
    c, _ = Cider().compute_score(gts, res)
    return {"bleu1": 100.0 * float(b[0]), "bleu4": 100.0 * float(b[3]),
            "rouge_l": 100.0 * float(r), "cider": 100.0 * float(c)}


def language_metrics(hypotheses: Sequence[str | None],
                     references_list: Sequence[Sequence[str]]) -> dict[str, float]:
    """`caption_scores` (BLEU-1, BLEU-4, ROUGE-L, CIDEr; 0-100) and the hypotheses' mean length
    in `tokenize` words.

    Args:
        hypotheses: One text each (None or "" counts as an empty text).
        references_list: The references of each hypothesis.

    Returns:
        {"bleu1", "bleu4", "rouge_l", "cider", "words"} -> value.
    """
    hyps, _ = _check(hypotheses, references_list, True)
    return {**caption_scores(hypotheses, references_list),
            "words": sum(len(h.split()) for h in hyps) / len(hyps)}
