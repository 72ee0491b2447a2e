"""hf_clip on a tiny random CLIP saved to disk: loading, the embeddings (against CLIPModel's own
forward), TIAW against `tiaw` on the same embeddings, truncation of long texts, load errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

import torch

from phinav_jax.scoring import hf_clip
from phinav_jax.scoring.tiaw import tiaw
from tests.tiny_clip import EOS, MAX_TEXT_TOKENS, make_tiny_clip

LONG = ("walk past the red armchair and go through the kitchen then turn left at the wooden table "
        "and wait by the large mirror next to the stairs")


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory) -> str:
    return make_tiny_clip(tmp_path_factory.mktemp("tiny_clip") / "clip")


@pytest.fixture(scope="module")
def clip(clip_dir) -> hf_clip.HFClip:
    return hf_clip.load(clip_dir)


def frames(rng, *shape) -> np.ndarray:
    return rng.integers(0, 256, (*shape, 20, 24, 3), dtype=np.uint8)


# LOADING


def test_load_round_trip(clip, clip_dir, tmp_path):
    from safetensors.torch import load_file

    saved = load_file(str(Path(clip_dir) / "model.safetensors"))
    state = clip.model.state_dict()
    assert saved and set(saved) <= set(state)
    for name, value in saved.items():
        torch.testing.assert_close(state[name], value, rtol=0, atol=0)
    assert not clip.model.training
    assert not any(p.requires_grad for p in clip.model.parameters())
    assert clip.max_text_tokens == MAX_TEXT_TOKENS and clip.embed_dim == 16
    assert clip.tokenizer.eos_token == EOS
    assert clip.tokenizer.eos_token_id == clip.model.config.text_config.eos_token_id
    # The same seed writes the same checkpoint; another seed other weights.
    again = load_file(make_tiny_clip(tmp_path / "again") + "/model.safetensors")
    other = load_file(make_tiny_clip(tmp_path / "other", seed=1) + "/model.safetensors")
    assert all(torch.equal(again[k], v) for k, v in saved.items())
    assert not all(torch.equal(other[k], v) for k, v in saved.items())


def test_tokenizer_has_no_unknown_tokens(clip):
    """Every byte has a token, so <|endoftext|> (where CLIP pools) only ends a text."""
    ids = clip.tokenizer("Turn LEFT @ the sofa; 3 m, then émile's desk!")["input_ids"]
    assert ids.count(clip.tokenizer.eos_token_id) == 1 and ids[-1] == clip.tokenizer.eos_token_id


# EMBEDDINGS


def test_embeddings_are_clips_own_normalised_embeddings(clip):
    rng = np.random.default_rng(0)
    rgb = frames(rng, 7)
    texts = ["stop next to the sofa", "go through the door and wait", "bed"]
    f = clip.embed_frames(rgb)
    g, truncated = clip.embed_text(texts)
    assert f.shape == (7, 16) and g.shape == (3, 16) and truncated == 0
    assert f.dtype == g.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.0, rtol=1e-5)
    # CLIPModel.forward's image_embeds and text_embeds: the L2-normalised projections.
    pixels = clip.image_processor(images=list(rgb), return_tensors="pt")["pixel_values"]
    enc = clip.tokenizer(texts, padding=True, return_tensors="pt")
    with torch.inference_mode():
        out = clip.model(pixel_values=pixels, **enc)
    np.testing.assert_allclose(f, out.image_embeds.numpy(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(g, out.text_embeds.numpy(), rtol=1e-5, atol=1e-6)
    assert np.abs(f[0] - f[1]).max() > 1e-3  # different frames, different embeddings
    # Chunking changes nothing.
    small = hf_clip.HFClip(clip.model, clip.tokenizer, clip.image_processor, batch_size=3)
    np.testing.assert_allclose(small.embed_frames(rgb), f, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(small.embed_text(texts + texts)[0], np.r_[g, g], rtol=1e-5,
                               atol=1e-6)
    assert clip.embed_text([])[0].shape == (0, 16)
    assert clip.embed_frames(rgb[:0]).shape == (0, 16)
    with pytest.raises(ValueError, match="uint8"):
        clip.embed_frames(rgb.astype(np.float32))


def test_long_instruction_is_truncated_and_counted(clip):
    tok = clip.tokenizer
    ids = tok(LONG, verbose=False)["input_ids"]
    assert len(ids) > MAX_TEXT_TOKENS
    g, truncated = clip.embed_text([LONG, "stop", LONG])
    assert truncated == 2 and np.isfinite(g).all()
    # The same as the first max_position_embeddings - 1 tokens and the end-of-text token.
    cut = torch.tensor([ids[: MAX_TEXT_TOKENS - 1] + [tok.eos_token_id]])
    with torch.inference_mode():
        ref = clip.model.get_text_features(input_ids=cut)
    ref = hf_clip._unit(hf_clip._features(ref))[0]
    np.testing.assert_allclose(g[0], ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(g[2], ref, rtol=1e-5, atol=1e-6)


# SCORE


def test_score_is_tiaw_on_the_embeddings(clip):
    rng = np.random.default_rng(1)
    rgb = frames(rng, 4, 5)  # [B, T, H, W, 3]
    mask = np.arange(5) < np.array([5, 2, 1, 3])[:, None]
    sentences = ["walk past the red armchair and stop", "go through the door", LONG, "wait"]
    marks = [("red armchair", "door"), (), ("kitchen", "wooden table", "large mirror", "stairs"),
             ("bed",)]
    m = 3
    out = clip.score(rgb, mask, sentences, marks, max_landmarks=m)
    assert set(out) == {"lambda", "tiaw", "coarse", "fine", "truncated", "landmarks_truncated"}
    assert out["truncated"] == 1 and out["landmarks_truncated"] == 0
    for i in range(4):
        f = clip.embed_frames(rgb[i][mask[i]])  # only the valid frames
        s = clip.embed_text([sentences[i]])[0][0]
        kept = marks[i][:m]
        lm = clip.embed_text(list(kept))[0] if kept else np.zeros((0, 16), np.float32)
        lm = np.r_[lm, np.zeros((m - len(kept), 16), np.float32)]
        lam, coarse, fine = tiaw(f, np.ones(len(f), bool), s, lm, np.arange(m) < len(kept))
        np.testing.assert_allclose(out["tiaw"][i], lam, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out["lambda"][i], max(float(lam), 0.0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out["coarse"][i], coarse, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(out["fine"][i], fine, rtol=1e-5, atol=1e-6)
    assert out["fine"][1] == 0.0  # no landmark
    assert out["fine"][0] > 0.0
    # Padded frames are not looked at.
    noisy = rgb.copy()
    noisy[~mask] = 255 - noisy[~mask]
    again = clip.score(noisy, mask, sentences, marks, max_landmarks=m)
    for k in ("lambda", "tiaw", "coarse", "fine"):
        np.testing.assert_allclose(again[k], out[k], rtol=1e-6, atol=1e-7)
    # Panoramic steps: a step's embedding is the normalised mean of its views'.
    pano = np.stack([rgb, rgb[:, :, :, ::-1]], axis=2)  # [B, T, 2, H, W, 3]
    got = clip.score(pano, mask, sentences, marks, max_landmarks=m)
    f = clip.embed_frames(pano[0, :5].reshape(-1, 20, 24, 3)).reshape(5, 2, 16).mean(1)
    f /= np.linalg.norm(f, axis=1, keepdims=True)
    lm = np.r_[clip.embed_text(list(marks[0]))[0], np.zeros((1, 16), np.float32)]
    ref = tiaw(f, np.ones(5, bool), clip.embed_text([sentences[0]])[0][0], lm,
               np.arange(m) < 2)
    np.testing.assert_allclose([got[k][0] for k in ("lambda", "coarse", "fine")], ref,
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="sentences"):
        clip.score(rgb, mask, sentences[:3], marks, max_landmarks=m)
    with pytest.raises(ValueError, match="max_landmarks"):
        clip.score(rgb, mask, sentences, marks, max_landmarks=0)


# ERRORS


def test_missing_directory(tmp_path):
    missing = tmp_path / "no_such_clip"
    with pytest.raises(FileNotFoundError, match="no_such_clip"):
        hf_clip.load(missing)
    with pytest.raises(FileNotFoundError, match="config.json"):
        hf_clip.load(tmp_path)


def test_not_a_clip_checkpoint(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "qwen2_5_vl"}))
    with pytest.raises(ValueError) as e:
        hf_clip.load(tmp_path)
    msg = str(e.value)
    assert str(tmp_path / "config.json") in msg and "model_type" in msg and "qwen2_5_vl" in msg
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="config.json"):
        hf_clip.load(tmp_path)


def test_missing_tokenizer_or_preprocessor(clip_dir, tmp_path):
    for name in ("config.json", "preprocessor_config.json"):
        (tmp_path / name).write_bytes((Path(clip_dir) / name).read_bytes())
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        hf_clip.load(tmp_path)
    (tmp_path / "preprocessor_config.json").unlink()
    with pytest.raises(FileNotFoundError, match="preprocessor_config.json"):
        hf_clip.load(tmp_path)
