"""experiments/instruction_alignment.py (paper Table 3): the lexical and structural metrics on hand
examples, the in-context example never taken from the described path, the table and JSON of the
narrator in all three modes on a tiny dataset, failures counted, and the errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import instruction_alignment as ia
from phinav_jax.data.dataset import group_paths, load_split
from tests.conftest import build_tiny

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tagger():
    return ia.POSTagger()


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):

    root = tmp_path_factory.mktemp("alignment") / "data"
    build_tiny(root)
    return root


def test_metrics_on_hand_examples(tagger):
    ref = "Walk past the red chair and stop next to the door."
    same = ia.alignment_metrics([ref], [[ref, "Turn left and wait by the sofa."]], tagger)
    for group in ("lexical", "structural"):
        for k in ("bleu1", "bleu4", "rouge_l", "sacrebleu_bleu4"):
            assert same[group][k] == pytest.approx(100.0), (group, k)
        assert same[group]["cider"] == 0.0  # CIDEr's IDF over a corpus of one path is 0
    # The same parts of speech (VERB ADP DET ADJ NOUN CCONJ VERB ...), other words.
    hyp = "run past the blue table and wait close to the window"
    assert tagger.tags([hyp]) == tagger.tags([ref])
    assert tagger.tags([ref])[0].split()[:5] == ["VERB", "ADP", "DET", "ADJ", "NOUN"]
    m = ia.alignment_metrics([hyp], [[ref]], tagger)
    for k in ("bleu1", "bleu4", "rouge_l"):
        assert m["structural"][k] == pytest.approx(100.0), k
    assert m["lexical"]["bleu4"] < 20.0 and m["lexical"]["bleu1"] < 60.0
    assert m["lexical"]["rouge_l"] < 60.0
    # Normalised before tagging: capitals and punctuation change nothing.
    assert tagger.tags(["WALK past the red chair, and stop next to the door"]) == \
        tagger.tags([ref])
    # A failure (None) is scored as an empty text: worse than any text.
    two = ia.alignment_metrics([ref, None], [[ref], [ref]], tagger)
    assert two["lexical"]["bleu1"] < 100.0 and two["structural"]["rouge_l"] == pytest.approx(50.0)
    # CIDEr over two paths: the copy scores the toolkit's 10 (x100), the empty text 0.
    other = "Turn left and wait by the sofa."
    pair = ia.alignment_metrics([ref, None], [[ref], [other]], tagger)
    assert pair["lexical"]["cider"] == pytest.approx(500.0)


def test_in_context_example_never_from_the_path(tiny_data):
    train = load_split(tiny_data, "train")
    val = load_split(tiny_data, "val_unseen")
    naive_hits = 0
    for split in (train, val):
        firsts, refs = ia.unique_paths(split)
        traj = [split.episodes[i]["trajectory_id"] for i in firsts]
        assert len(set(traj)) == len(firsts) and sum(map(len, refs)) == len(split)
        for seed in range(15):
            rng = np.random.default_rng(seed)
            examples = ia.sample_examples(split, train, firsts, refs, rng)
            requests = ia.build_requests(split, train, firsts, "in_context", examples)
            assert len(requests) == len(firsts)
            for k, (r, j) in enumerate(zip(requests, examples)):
                assert r.example is not None and r.example not in refs[k]
                assert r.example == train.episodes[j]["instruction"]["instruction_text"]
                if split is train:
                    assert train.episodes[j]["trajectory_id"] != traj[k]
                np.testing.assert_allclose(r.example_pose, ia.expert_path(train, j)[0])
                assert len(r.pose) == len(r.actions) and r.actions[-1] == 0  # ends with STOP
            if split is train:  # what drawing from the whole train split would have given
                draws = np.random.default_rng(seed).integers(len(train), size=len(firsts))
                naive_hits += sum(train.episodes[int(j)]["trajectory_id"] == t
                                  for j, t in zip(draws, traj))
        for mode in ("zero_shot", "template"):
            rs = ia.build_requests(split, train, firsts, mode, examples)
            assert all(r.example is None and r.example_pose is None for r in rs)
    assert naive_hits > 0  # the exclusion is exercised: unrestricted sampling hits the own path
    # A train split of one path has nothing to offer.
    one = ia.unique_paths(train)
    with pytest.raises(ia.DatasetError, match="no train instruction outside path"):
        ia.sample_examples(train, train, one[0][:1], [[e["instruction"]["instruction_text"]
                                                       for e in train.episodes]],
                           np.random.default_rng(0))


def test_table_and_json_narrator_all_modes(tiny_data, tmp_path):
    out = tmp_path / "sub" / "alignment.json"
    log: list[str] = []
    rep = ia.run(str(tiny_data), "val_unseen", ["narrator", "lvlm"], list(ia.MODES), out=str(out),
                 log=log.append)
    assert json.loads(out.read_text()) == json.loads(json.dumps(rep))
    assert rep["paths"] == 2 and rep["instructions"] == 6 and rep["speakers"] == ["narrator"]
    assert [(r["speaker"], r["mode"], r["status"]) for r in rep["rows"]] == [
        ("narrator", m, "ok") for m in ("zero_shot", "template", "in_context")]
    for r in rep["rows"]:
        assert r["failures"] == 0 and r["paths"] == 2 and r["words"] > 0
        for group in ("lexical", "structural"):
            assert set(r[group]) == {"bleu1", "bleu4", "rouge_l", "cider", "sacrebleu_bleu4"}
            assert all(0.0 <= r[group][k] <= 100.0 for k in ("bleu1", "bleu4", "rouge_l"))
            assert r[group]["cider"] >= 0.0
        assert rep["metrics"][f"narrator/{r['mode']}"]["lexical"] == r["lexical"]
    ic = rep["rows"][2]["examples"][0]
    assert ic["example"] and ic["example"] not in ic["references"] and len(ic["references"]) == 3
    assert rep["rows"][0]["examples"][0]["example"] is None
    assert rep["human"] is not None and "lvlm skipped" in rep["notes"][0]
    lines = rep["table"].splitlines()
    assert "Lexical" in lines[0] and "Structural (POS)" in lines[0]
    assert lines[1].split() == ["speaker", "mode", "|", "BLEU-1", "BLEU-4", "ROUGE-L", "CIDEr",
                                "|", "BLEU-1", "BLEU-4", "ROUGE-L", "CIDEr", "|", "failed",
                                "words"]
    assert [ln.split("|")[0].split()[0] for ln in lines[3:]] == ["narrator"] * 3 + ["human"]
    assert "Expert-In-Context" in lines[5] and "Zero-shot" in lines[3]
    first = [float(x) for x in lines[5].split("|")[1].split()]
    assert first == pytest.approx([rep["rows"][2]["lexical"][k] for k in ia.METRICS], abs=0.01)
    assert any("Template" in s for s in log)
    # The same seed gives the same table; --limit cuts the paths.
    again = ia.run(str(tiny_data), "val_unseen", ["narrator"], ["in_context"], limit=1,
                   log=lambda s: None)
    assert again["paths"] == 1 and again["instructions"] == 3


def test_the_describer_a_non_oracle_speaker_in_the_table(tiny_data):
    rep = ia.run(str(tiny_data), "val_unseen", ["describer"], list(ia.MODES), log=lambda s: None)
    assert [(r["speaker"], r["mode"], r["status"]) for r in rep["rows"]] == [
        ("describer", "zero_shot", "ok"), ("describer", "template", "n/a"),
        ("describer", "in_context", "ok")]
    assert all(r["failures"] == 0 and r["words"] > 0 for r in rep["rows"] if r["status"] == "ok")
    with pytest.raises(ia.AlignmentError, match="unknown speaker.*'own_instruction'"):
        ia.run(str(tiny_data), "val_unseen", ["own_instruction"], ["in_context"],
               log=lambda s: None)


def test_failures_are_counted_not_fatal(tiny_data, monkeypatch):
    def failing_speaker(name, mode, style, **options):
        def backend(requests, rng):
            if len(requests) > 1 or requests[0].pose[0, 0] == first_x:
                raise RuntimeError("the speaker fell over")
            return ["walk to the door and stop"]
        return backend

    split = load_split(tiny_data, "val_unseen")
    first_x = ia.expert_path(split, ia.unique_paths(split)[0][0])[0][0, 0]
    monkeypatch.setattr(ia, "make_speaker", failing_speaker)
    rep = ia.run(str(tiny_data), "val_unseen", ["narrator"], ["zero_shot"], log=lambda s: None)
    (row,) = rep["rows"]
    assert row["status"] == "ok" and row["failures"] == 1 and row["paths"] == 2
    assert row["examples"][0]["text"] is None
    assert row["examples"][1]["text"] == "walk to the door and stop"
    assert "  1/2" in rep["table"]


@pytest.mark.slow
def test_errors(tmp_path):
    with pytest.raises(ia.AlignmentError, match=r"unknown speaker\(s\) 'poet'"):
        ia.check_names(["narrator", "poet"], ["zero_shot"], None)
    with pytest.raises(ia.AlignmentError, match=r"unknown mode\(s\) 'few_shot'"):
        ia.check_names(["narrator"], ["few_shot"], None)
    with pytest.raises(ia.AlignmentError, match="needs --speaker_dir"):
        ia.check_names(["learned"], ["zero_shot"], None)
    with pytest.raises(ia.AlignmentError, match="no trained speaker there"):
        ia.check_names(["learned"], ["zero_shot"], str(tmp_path))
    with pytest.raises(ia.AlignmentError, match="at least one mode"):
        ia.check_names(["narrator"], [], None)
    ia.check_names(["narrator", "lvlm"], list(ia.MODES), None)  # fine
    with pytest.raises(ia.AlignmentError, match="unknown split"):
        ia.run(str(tmp_path), "test", ["narrator"])
    proc = subprocess.run([sys.executable, "-m", "experiments.instruction_alignment",
                           "--speakers=narrator,poet", f"--data_dir={tmp_path}"], cwd=ROOT,
                          capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert proc.returncode == 1 and "unknown speaker(s) 'poet'" in proc.stderr


def test_group_paths_and_unique_paths(tiny_data):
    """Episodes group by trajectory_id in the order the paths first appear; one without a
    trajectory_id is a path of its own; unique_paths' limit keeps the first paths."""
    split = load_split(tiny_data, "train")
    episode_path, first = group_paths(split)
    traj = [ep["trajectory_id"] for ep in split.episodes]
    assert episode_path.shape == (len(split),) and episode_path.dtype == np.int32
    assert [traj[i] for i in first] == list(dict.fromkeys(traj))
    for i, p in enumerate(episode_path):
        assert traj[i] == traj[first[p]]
    del split.episodes[-1]["trajectory_id"]
    episode_path, first2 = group_paths(split)
    assert len(first2) == len(first) + (sum(t == traj[-1] for t in traj) > 1)
    assert episode_path[-1] == len(first2) - 1 and first2[-1] == len(split) - 1
    firsts, refs = ia.unique_paths(split, limit=1)
    assert firsts == [0] and refs[0] == [split.episodes[i]["instruction"]["instruction_text"]
                                         for i in range(len(split)) if episode_path[i] == 0]
