"""The learned (Speaker-Follower style) hindsight speaker and the language metrics, on a tiny
config and synthetic frames."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.data.vocab import Vocab
from phinav_jax.evaluation.language import bleu, language_metrics, rouge_l
from phinav_jax.speakers import learned
from phinav_jax.speakers.base import Request, SpeakStats, speak

WORDS = ["turn", "left", "right", "walk", "to", "the", "door", "kitchen", "stop", "go", "into",
         "hall"]
B, T, HW = 4, 8, 8


@pytest.fixture(scope="module")
def vocab() -> Vocab:
    return Vocab(WORDS)


@pytest.fixture(scope="module")
def config(vocab) -> learned.SpeakerConfig:
    return learned.SpeakerConfig.preset("tiny", len(vocab), image_shape=(HW, HW), max_len=10,
                                        max_frames=T, dropout=0.0)


@pytest.fixture(scope="module")
def params(config):
    return learned.init(config, jax.random.key(0))


@pytest.fixture(scope="module")
def batch(vocab, config):
    rng = np.random.default_rng(0)
    lengths = np.array([8, 5, 3, 1])
    texts = ["turn left and walk to the door", "go into the hall", "stop", "turn right"]
    tokens = np.stack([learned.target_tokens(np.array(vocab.encode(t, 20)), config.max_len)
                       for t in texts])
    return {
        "frames": rng.integers(0, 256, (B, T, HW, HW, 3)).astype(np.uint8),
        "actions": rng.integers(0, 3, (B, T, 4)).astype(np.float32),
        "step_mask": np.arange(T)[None] < lengths[:, None],
        "bucket": np.array([0, 3, 1, config.no_example_bucket], np.int32),
        "example": np.stack([learned.encode_example(vocab, t, config) for t in
                             ["go into the hall", "stop", "turn left and walk to the door",
                              None]]),
        "tokens": tokens,
    }


def _sample(params, config, batch, key=0, **kw):
    return np.asarray(learned.sample(params, config, batch["frames"], batch["actions"],
                                     batch["step_mask"], batch["bucket"], batch["example"],
                                     jax.random.key(key), **kw))


def _eos_heavy(params):
    """The params with the EOS logit raised, so that rows end at various steps."""
    out = jax.tree.map(lambda x: x, params)
    out["out"] = dict(out["out"], bias=out["out"]["bias"].at[learned.EOS].add(2.5))
    return out


# CONFIG AND STEPS


def test_config_validation_and_json(config):
    assert learned.SpeakerConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(ValueError, match="views"):
        learned.SpeakerConfig(vocab_size=20, views="fisheye")
    with pytest.raises(ValueError, match="length_edges"):
        learned.SpeakerConfig(vocab_size=20, length_edges=(10, 5))
    with pytest.raises(learned.SpeakerFileError, match="'frame_dim'"):
        learned.SpeakerConfig.from_json({**config.to_json(), "frame_dim": "big"})
    with pytest.raises(learned.SpeakerFileError, match="unknown field 'colour'"):
        learned.SpeakerConfig.from_json({**config.to_json(), "colour": 1})
    assert config.num_buckets == len(config.length_edges) + 2
    np.testing.assert_array_equal(learned.length_bucket(np.array([3, 20, 24, 25, 99]), config),
                                  [0, 1, 1, 2, 5])


def test_select_steps_and_action_counts(config):
    np.testing.assert_array_equal(learned.select_steps(7, config), [0, 2, 4, 6])
    np.testing.assert_array_equal(learned.select_steps(6, config), [0, 2, 4, 5])
    keep = learned.select_steps(40, config)  # 21 kept steps thinned to max_frames
    assert len(keep) == config.max_frames and keep[0] == 0 and keep[-1] == 39
    actions = np.array([3, 3, 1, 1, 1, 2, 0])  # R R F F F L STOP
    counts = learned.action_counts(actions, learned.select_steps(7, config))
    np.testing.assert_array_equal(counts, [[0, 0, 0, 2], [0, 2, 0, 0], [0, 1, 1, 0],
                                           [1, 0, 0, 0]])
    np.testing.assert_array_equal(learned.target_tokens(np.array([5, 6, 0, 0]), 4), [5, 6, 3, 0])
    np.testing.assert_array_equal(learned.target_tokens(np.array([5, 6, 7, 8, 9]), 4),
                                  [5, 6, 7, 3])


# LOSS AND SAMPLING


def test_loss_decreases(params, config, batch):
    tc = learned.TrainConfig(steps=30, lr=1e-2, warmup=1)
    opt_state = learned.optimizer(tc).init(params)
    first, _ = learned.loss(params, config, batch)
    p = params
    for _ in range(30):
        p, opt_state, _ = learned.train_step(p, opt_state, batch, config, tc,
                                                   jax.random.key(1))
    last, aux = learned.loss(p, config, batch)
    assert np.isfinite(float(first)) and float(last) < 0.5 * float(first)
    assert float(aux["token_acc"]) > 0.5


def test_fit_logs_every_kth_step_and_the_last(params, config, batch):
    data = learned.SpeakerData(
        split="train", frames=batch["frames"], actions=batch["actions"],
        step_mask=batch["step_mask"], episode_path=np.arange(B, dtype=np.int32),
        tokens=batch["tokens"], num_words=(batch["tokens"] > 0).sum(1).astype(np.int32),
        examples=batch["example"], texts=["a"] * B)
    lines = []
    tc = learned.TrainConfig(steps=5, batch_size=B, lr=1e-2, warmup=1)
    p, history = learned.fit(data, config, tc, seed=0, params=params, log=lines.append,
                             log_every=2)
    assert [row["step"] for row in history] == [0, 2, 4]
    assert len(lines) == 3 and lines[0].startswith("step     0  loss ")
    assert all(np.isfinite(row["loss"]) for row in history)
    assert jax.tree.structure(p) == jax.tree.structure(params)


def test_pano_and_dropout(vocab, batch):
    config = learned.SpeakerConfig.preset("tiny", len(vocab), image_shape=(HW, HW), max_len=4,
                                          max_frames=2, views="pano", dropout=0.5)
    params = learned.init(config, jax.random.key(0))
    rng = np.random.default_rng(0)
    pano = {"frames": rng.integers(0, 256, (2, 2, 4, HW, HW, 3)).astype(np.uint8),
            "actions": np.ones((2, 2, 4), np.float32), "step_mask": np.ones((2, 2), bool),
            "bucket": np.array([0, config.no_example_bucket], np.int32),
            "example": batch["example"][:2], "tokens": batch["tokens"][:2, :4]}
    plain, _ = learned.loss(params, config, pano)
    dropped, _ = learned.loss(params, config, pano, jax.random.key(3))
    assert np.isfinite(float(plain)) and float(plain) != float(dropped)
    tokens = learned.sample(params, config, pano["frames"], pano["actions"], pano["step_mask"],
                            pano["bucket"], pano["example"], jax.random.key(0), greedy=True)
    assert tokens.shape == (2, 4)
    with pytest.raises(ValueError, match="4, H, W, 3"):
        learned.loss(params, config, batch)  # mono frames for a pano speaker


def test_sample_shapes_and_eos_masking(params, config, batch):
    heavy = _eos_heavy(params)
    ended = 0
    for greedy in (False, True):
        tokens = _sample(heavy, config, batch, greedy=greedy)
        assert tokens.shape == (B, config.max_len) and tokens.dtype == np.int32
        for row in tokens:
            eos = np.nonzero(row == learned.EOS)[0]
            stop = eos[0] if len(eos) else len(row)
            assert not np.isin(row[:stop], [learned.PAD, learned.BOS]).any()
            assert (row[stop + 1:] == learned.PAD).all()
            ended += len(eos) > 0
    assert ended > 0
    tokens = _sample(heavy, config, batch)
    texts = learned.decode(Vocab(WORDS), tokens)
    assert len(texts) == B and all(isinstance(t, str) for t in texts)


def test_top_k_1_equals_greedy(params, config, batch):
    greedy = _sample(params, config, batch, greedy=True)
    for key in (1, 2):
        np.testing.assert_array_equal(_sample(params, config, batch, key=key, top_k=1), greedy)
    # Sampling with the paper's settings is random: two keys differ somewhere.
    assert (_sample(params, config, batch, key=1) != _sample(params, config, batch, key=2)).any()


def test_repetition_penalty_as_in_hf():
    logits = jnp.array([[2.0, -1.0, 0.5, 3.0, 0.0, -2.0]])
    seen = jnp.array([[True, True, False, False, True, False]])
    out = np.asarray(learned.apply_repetition_penalty(logits, seen, 2.0))
    np.testing.assert_allclose(out, [[1.0, -2.0, 0.5, 3.0, 0.0, -2.0]])
    # process_logits without the warpers: the penalty, and PAD / BOS (ids 0, 2) removed.
    full = np.asarray(learned.process_logits(logits, seen, temperature=1.0, top_k=0, top_p=1.0,
                                             repetition_penalty=2.0))
    np.testing.assert_allclose(full, [[-np.inf, -2.0, -np.inf, 3.0, 0.0, -2.0]])
    # The penalty lowers the probability of generated tokens (of a non-zero logit) and raises the
    # others'.
    p0, p1 = jax.nn.softmax(logits), jax.nn.softmax(jnp.asarray(out))
    lowered = seen & (logits != 0)
    assert (p1[lowered] < p0[lowered]).all() and (p1[~lowered] > p0[~lowered]).all()
    assert np.asarray(learned.apply_repetition_penalty(logits, seen, 1.0) == logits).all()


def test_warpers_temperature_top_k_top_p():
    probs = np.array([0.05, 0.5, 0.15, 0.3])
    logits = jnp.log(jnp.asarray(probs))[None]
    keep = np.isfinite(np.asarray(learned.warp_logits(logits, 1.0, 2, 1.0)))[0]
    np.testing.assert_array_equal(keep, [False, True, False, True])
    # top-p 0.7: 0.5 + 0.3 is the smallest set reaching 0.7 (HF: remove cumsum <= 0.3 ascending).
    keep = np.isfinite(np.asarray(learned.warp_logits(logits, 1.0, 0, 0.7)))[0]
    np.testing.assert_array_equal(keep, [False, True, False, True])
    keep = np.isfinite(np.asarray(learned.warp_logits(logits, 1.0, 0, 0.9)))[0]
    np.testing.assert_array_equal(keep, [False, True, True, True])
    keep = np.isfinite(np.asarray(learned.warp_logits(logits, 1.0, 0, 0.1)))[0]
    np.testing.assert_array_equal(keep, [False, True, False, False])  # the best always stays
    np.testing.assert_allclose(np.asarray(learned.warp_logits(logits, 0.5, 0, 1.0)),
                               np.asarray(logits) * 2.0, rtol=1e-6)


# SAVE, LOAD, BACKEND


def test_save_load_round_trip(tmp_path, params, config, vocab, batch):
    out = tmp_path / "speaker"
    learned.save(out, params, config, vocab)
    (out / "metrics.json").write_text("{}")
    learned.save(out, params, config, vocab)  # replaces the speaker, keeps the other files
    assert (out / "metrics.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["speaker"]  # no temporary left
    p2, c2, v2 = learned.load(out)
    assert c2 == config and v2 == vocab
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(p2)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(_sample(params, config, batch, key=5),
                                  _sample(p2, c2, batch, key=5))


def test_load_errors(tmp_path, params, config, vocab):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        learned.load(tmp_path / "nowhere")
    out = tmp_path / "speaker"
    learned.save(out, params, config, vocab)
    other = Vocab(["go", *WORDS[1:]])
    with pytest.raises(learned.SpeakerFileError, match=r"speaker_vocab\.json.*differs.*id 4"):
        learned.learned_backend(out, vocab=other)
    with pytest.raises(learned.SpeakerFileError, match="field 'views'"):
        learned.learned_backend(out, views="pano")
    (out / learned.VOCAB_FILE).write_text(json.dumps(Vocab(WORDS[:-1]).to_json()))
    with pytest.raises(learned.SpeakerFileError, match="'vocab_size'"):
        learned.load(out)
    (out / learned.CONFIG_FILE).write_text('{"vocab_size": ')
    with pytest.raises(learned.SpeakerFileError, match=r"speaker_config\.json: not valid JSON"):
        learned.load(out)
    (out / learned.CONFIG_FILE).write_text(json.dumps({**config.to_json(), "max_len": 1.5}))
    with pytest.raises(learned.SpeakerFileError, match=r"speaker_config\.json.*'max_len'"):
        learned.load(out)
    (out / learned.PARAMS_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=r"speaker\.msgpack"):
        learned.load(out)


def test_backend(tmp_path, params, config, vocab):
    out = tmp_path / "speaker"
    learned.save(out, params, config, vocab)
    with pytest.raises(ValueError, match="no 'template' mode"):
        learned.learned_backend(out, mode="template")
    with pytest.raises(ValueError, match="unknown speaker mode"):
        learned.learned_backend(out, mode="poetry")
    backend = learned.learned_backend(out, mode="in_context", batch_size=4, vocab=vocab)
    assert backend.needs.frames and backend.needs.on_device
    rng = np.random.default_rng(0)

    def request(n, example):
        return Request(house=None, pose=np.zeros((n, 3), np.float32),
                       actions=rng.integers(0, 4, n).astype(np.int32), example=example,
                       frames=rng.integers(0, 256, (n, HW, HW, 3)).astype(np.uint8))

    reqs = [request(3, "turn left " * 15), request(9, None), request(17, "go")]
    texts = backend(reqs, np.random.default_rng(1))
    assert len(texts) == 3 and all(isinstance(t, str) for t in texts)
    assert backend.bucket(reqs[0]) == learned.length_bucket(30, config)
    assert backend.bucket(reqs[1]) == config.no_example_bucket  # no example: the "none" bucket
    zero = learned.learned_backend(out, mode="zero_shot", batch_size=4)
    assert zero.bucket(reqs[0]) == config.no_example_bucket
    assert len(zero(reqs * 2, np.random.default_rng(1))) == 6  # two chunks of 4 and 2
    stats = SpeakStats()
    assert len(speak(backend, reqs, np.random.default_rng(2), stats)) == 3
    with pytest.raises(ValueError, match="request 0: the learned speaker needs the frames"):
        backend([Request(house=None, pose=np.zeros((2, 3)), actions=np.zeros(2), example=None)],
                rng)
    bad = Request(house=None, pose=np.zeros((2, 3)), actions=np.zeros(2), example=None,
                  frames=np.zeros((2, 16, 16, 3), np.uint8))
    with pytest.raises(ValueError, match="image_shape"):
        backend([bad], rng)


def test_backend_reads_only_its_frame_steps(tmp_path, params, config, vocab):
    """A caller may render only the steps the encoder reads (`frame_steps`) and pass them with
    Request.frame_steps: the same texts as passing every frame, with the same rng."""
    learned.save(tmp_path / "speaker", params, config, vocab)
    backend = learned.learned_backend(tmp_path / "speaker", batch_size=4)
    rng = np.random.default_rng(3)
    full, kept = [], []
    for n in (1, 4, 9, 23):  # 23 steps: every 2nd and the last, thinned to max_frames (8)
        frames = rng.integers(0, 256, (n, HW, HW, 3)).astype(np.uint8)
        actions = rng.integers(0, 4, n).astype(np.int32)
        steps = backend.frame_steps(n)
        np.testing.assert_array_equal(steps, learned.select_steps(n, config))
        base = dict(house=None, pose=np.zeros((n, 3), np.float32), actions=actions,
                    example="turn left")
        full.append(Request(**base, frames=frames))
        kept.append(Request(**base, frames=frames[steps], frame_steps=steps))
    assert len(kept[-1].frames) == config.max_frames < 23
    assert backend(kept, np.random.default_rng(5)) == backend(full, np.random.default_rng(5))
    wrong = dataclasses.replace(kept[2], frame_steps=kept[2].frame_steps[:-1])
    with pytest.raises(ValueError, match="request 0: frame_steps .* are not the steps"):
        backend([wrong], rng)
    short = dataclasses.replace(kept[2], frames=kept[2].frames[:-1])
    with pytest.raises(ValueError, match="request 0: 4 frames for 5 frame_steps"):
        backend([short], rng)


# THE EXPERT EXAMPLE'S TOKENS


def _logits(params, config, batch, example):
    """The first decoding step's logits [B, V] with `example` [B, example_len] as the example."""
    model = learned.Speaker(config)
    memory, carry = model.apply({"params": params}, batch["frames"], batch["actions"],
                                batch["step_mask"], batch["bucket"], example,
                                method=learned.Speaker.encode)
    return np.asarray(model.apply({"params": params}, memory, carry,
                                  np.full(B, learned.BOS, np.int32),
                                  method=learned.Speaker.decode_step)[0])


def test_the_examples_tokens_change_the_output_and_no_example_ignores_them(params, config, vocab,
                                                                            batch):
    """In context the speaker reads the example's words, not only its length: two examples of
    one length (one bucket) give other logits; an all-PAD example (zero-shot) is no example,
    whatever stood behind the padding."""
    a = np.stack([learned.encode_example(vocab, "turn left and walk to the door", config)] * B)
    b = np.stack([learned.encode_example(vocab, "go right into the hall kitchen stop", config)]
                 * B)
    assert (a != 0).sum(1)[0] == (b != 0).sum(1)[0]  # the same length bucket
    assert np.abs(_logits(params, config, batch, a) - _logits(params, config, batch, b)).max() \
        > 1e-4
    none = np.zeros_like(a)
    np.testing.assert_array_equal(learned.encode_example(vocab, None, config), none[0])
    np.testing.assert_array_equal(_logits(params, config, batch, none),
                                  _logits(params, config, batch, np.zeros_like(b)))


def test_backend_in_context_reads_the_example_zero_shot_does_not(tmp_path, params, config,
                                                                 vocab):
    learned.save(tmp_path / "speaker", params, config, vocab)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (5, HW, HW, 3)).astype(np.uint8)
    actions = rng.integers(0, 4, 5).astype(np.int32)

    def request(example):
        return Request(house=None, pose=np.zeros((5, 3), np.float32), actions=actions,
                       example=example, frames=frames)

    same_length = ["turn left and walk to the door", "go right into the hall kitchen stop"]
    for mode in ("in_context", "zero_shot"):
        backend = learned.learned_backend(tmp_path / "speaker", mode=mode, greedy=True)
        np.testing.assert_array_equal(backend.example(request(same_length[0])),
                                      learned.encode_example(
                                          vocab, same_length[0] if mode == "in_context" else None,
                                          config))
        texts = [backend([request(e)] * 4, np.random.default_rng(1)) for e in same_length]
        logit_rows = [_logits(params, config, {"frames": np.stack([frames[:4]] * B)[:, :T],
                                              "actions": np.zeros((B, 4, 4), np.float32),
                                              "step_mask": np.ones((B, 4), bool),
                                              "bucket": np.full(B, backend.bucket(request(e)),
                                                                np.int32)},
                              np.stack([backend.example(request(e))] * B)) for e in same_length]
        if mode == "zero_shot":
            assert texts[0] == texts[1]
            np.testing.assert_array_equal(*logit_rows)
        else:
            assert np.abs(logit_rows[0] - logit_rows[1]).max() > 1e-4


def test_training_examples_are_other_paths_of_the_same_length_bucket(config):
    rng = np.random.default_rng(0)
    n = 60
    num_words = rng.integers(3, 50, n).astype(np.int32)
    data = learned.SpeakerData(
        split="train", frames=np.zeros((20, 1, HW, HW, 3), np.uint8),
        actions=np.zeros((20, 1, 4), np.float32), step_mask=np.ones((20, 1), bool),
        episode_path=np.arange(n, dtype=np.int32) % 20, tokens=np.zeros((n, 10), np.int32),
        num_words=num_words,
        examples=np.arange(n, dtype=np.int32)[:, None] + np.zeros((1, config.example_len),
                                                                   np.int32) + 4,
        texts=["a"] * n)
    idx = np.arange(n)
    bucket, example = learned.training_examples(data, idx, rng, config)
    given = bucket != config.no_example_bucket
    assert 0.6 < given.mean() < 0.95  # no_example_prob 0.2 (and a few without a partner)
    k = example[given, 0] - 4  # the example's instruction
    np.testing.assert_array_equal(bucket[given], learned.length_bucket(num_words[k], config))
    np.testing.assert_array_equal(bucket[given], learned.length_bucket(num_words[given], config))
    assert (data.episode_path[k] != data.episode_path[idx[given]]).all()
    assert (example[~given] == learned.PAD).all()


def test_old_speakers_without_example_len_still_load(tmp_path, vocab, batch):
    """A speaker saved before the example encoder (no example_len in its config) loads as the
    length-bucket-only model it is, and ignores the example's tokens."""
    old = learned.SpeakerConfig.preset("tiny", len(vocab), image_shape=(HW, HW), max_len=10,
                                       max_frames=T, example_len=0)
    params = learned.init(old, jax.random.key(0))
    assert "example_encoder" not in params
    learned.save(tmp_path / "old", params, old, vocab)
    cfg_file = tmp_path / "old" / learned.CONFIG_FILE
    d = json.loads(cfg_file.read_text())
    del d["example_len"]
    cfg_file.write_text(json.dumps(d))
    p2, c2, _ = learned.load(tmp_path / "old")
    assert c2 == old and c2.example_len == 0
    tokens = learned.sample(p2, c2, batch["frames"], batch["actions"], batch["step_mask"],
                            batch["bucket"], np.zeros((B, 0), np.int32), jax.random.key(0),
                            greedy=True)
    assert tokens.shape == (B, 10)


# LANGUAGE METRICS


def test_bleu_rouge():
    hyps = ["Turn left and walk into the kitchen.", "go up the stairs and stop at the top"]
    refs = [["turn left and walk into the kitchen"],
            ["walk to the door", "Go up the stairs, and stop at the top!"]]
    for n in (1, 4):
        assert bleu(hyps, refs, n) == pytest.approx(100.0)
    assert rouge_l(hyps, refs) == pytest.approx(100.0)
    disjoint = [["exit via a red door please"], ["wait near one blue sofa"]]
    # The toolkit's BLEU adds 1e-15 to each count, so no overlap reads ~1e-14, not 0.
    assert bleu(hyps, disjoint, 1) == pytest.approx(0.0, abs=1e-9)
    assert bleu(hyps, disjoint, 4) == pytest.approx(0.0, abs=1e-9)
    assert rouge_l(hyps, disjoint) == 0.0
    m = language_metrics(["turn left and walk to the door"], [["turn right and walk to the door"]])
    assert 0 < m["bleu4"] < m["bleu1"] < 100 and 0 < m["rouge_l"] < 100 and m["words"] == 7
    with pytest.raises(ValueError, match="reference"):
        bleu(hyps, refs[:1])
    with pytest.raises(ValueError, match="no reference"):
        rouge_l(["a b"], [[]])
