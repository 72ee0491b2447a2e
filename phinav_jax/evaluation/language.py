"""Instruction-generation metrics (paper Sec. 4, "Instruction generation"): corpus BLEU (sacrebleu)
and ROUGE-L (rouge-score) against several references per hypothesis, on the paper's 0-100 scale.

Each path of the dataset has several instructions (episodes that share a `trajectory_id`); a
generated instruction is scored against all of them. By default both sides are first normalised
with the dataset's own tokenizer (`phinav_jax.data.vocab.tokenize`: lowercase words, punctuation
dropped), which is what a speaker decoding the vocabulary writes, so that commas and capitals of
the human references cost nothing.

BLEU is corpus-level (Papineni et al.: clipped n-gram counts summed over the corpus, brevity
penalty from the closest reference length), without smoothing, so texts sharing no word score 0.
ROUGE-L is the mean over hypotheses of the best LCS F1 over its references.
"""

from __future__ import annotations

from collections.abc import Sequence

from rouge_score import rouge_scorer
from sacrebleu.metrics import BLEU

from phinav_jax.data.vocab import tokenize


def normalize(text: str) -> str:
    """The dataset tokenizer's words joined by single spaces."""
    return " ".join(tokenize(text))


def _check(hypotheses: Sequence[str], references_list: Sequence[Sequence[str]],
           normalise: bool) -> tuple[list[str], list[list[str]]]:
    if isinstance(hypotheses, str) or isinstance(references_list, str):
        raise TypeError("hypotheses must be a list of texts and references_list a list of lists "
                        "of texts")
    if len(hypotheses) != len(references_list):
        raise ValueError(f"{len(hypotheses)} hypotheses but {len(references_list)} reference "
                         "lists")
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
        hyps.append(normalize(h) if normalise else h)
        refs.append([normalize(r) if normalise else r for r in rs])
    return hyps, refs


def bleu(hypotheses: Sequence[str], references_list: Sequence[Sequence[str]], max_order: int = 4,
         normalise: bool = True) -> float:
    """Corpus BLEU-`max_order` (BLEU-1, BLEU-4, ...) of hypotheses [N] against references_list
    [N][R_i] (any number of references each), 0-100.

    Args:
      hypotheses: one text each (None or "" counts as an empty text).
      references_list: the references of each hypothesis.
      max_order: the longest n-gram.
      normalise: tokenise both sides with the dataset tokenizer first (else sacrebleu's "13a").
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


_ROUGE = rouge_scorer.RougeScorer(["rougeL"], use_stemmer=False)


def rouge_l(hypotheses: Sequence[str], references_list: Sequence[Sequence[str]],
            normalise: bool = True) -> float:
    """Mean over hypotheses of the best ROUGE-L F1 over its references, 0-100 (rouge-score's
    LCS, no stemming)."""
    hyps, refs = _check(hypotheses, references_list, normalise)
    total = 0.0
    for h, rs in zip(hyps, refs):
        total += max(_ROUGE.score(r, h)["rougeL"].fmeasure for r in rs)
    return 100.0 * total / len(hyps)


def language_metrics(hypotheses: Sequence[str],
                     references_list: Sequence[Sequence[str]]) -> dict[str, float]:
    """BLEU-1, BLEU-4 and ROUGE-L (0-100) and the hypotheses' mean length in words."""
    hyps, _ = _check(hypotheses, references_list, True)
    return {
        "bleu1": bleu(hypotheses, references_list, 1),
        "bleu4": bleu(hypotheses, references_list, 4),
        "rouge_l": rouge_l(hypotheses, references_list),
        "words": sum(len(h.split()) for h in hyps) / len(hyps),
    }
