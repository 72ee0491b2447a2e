"""TIAW's scorers of lambda (paper Eqs. 2-5, Eq. 7's weight) and the navclip programs they run:
the executed path's frames re-rendered and embedded on the device (f), I_H and its landmark
phrases embedded from their tokens (g), then `tiaw.batched_tiaw`; `NavCLIPScorer` runs them,
`HFClipScorer` scores with transformers' CLIP on the host instead. Both implement
`scoring.base.Scorer`; training/hindsight.py's `make_lambda_scorer` picks one for a run's config.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.scoring.tiaw import TIAWScores, batched_tiaw
from phinav_jax.sim.env import NavEnv
from phinav_jax.scoring.base import Pairs, Scored, ScorerNeeds


def encode_landmarks(vocab, words: list[tuple[str, ...]], max_landmarks: int,
                     tokens: int) -> tuple[np.ndarray, np.ndarray]:
    """Each text's landmark phrases (the first `max_landmarks`) as ids [B, M, tokens] i32, with
    the mask of the real ones [B, M] bool."""
    marks = np.zeros((len(words), max_landmarks, tokens), np.int32)
    mask = np.zeros((len(words), max_landmarks), bool)
    for i, ws in enumerate(words):
        for j, w in enumerate(ws[:max_landmarks]):
            marks[i, j], mask[i, j] = vocab.encode(w, tokens), True
    return marks, mask


def _embed_path(env: NavEnv, navclip_module, config, p, scene, pose, mask):
    """f of Eq. 2 for one path: frames re-rendered at pose [T,3] -> (frame_emb [T(*4),D], mask
    [T(*4)]); with a panoramic env the 4 views of each pose are 4 frames of the path's video."""
    rgb = jax.vmap(lambda q: env.render_pose(scene, q)["rgb"])(pose)  # [T, (4,) H, W, 3]
    if env.config.views == "pano":  # every view of every step is a frame of the video
        rgb = rgb.reshape((-1,) + rgb.shape[2:])  # [T * 4, H, W, 3]
        mask = jnp.repeat(mask, 4)
    return navclip_module.embed_frames(p, config, rgb), mask


def _embed_texts(navclip_module, config, p, sentence, marks):
    """g of Eqs. 2-4 for one text: (sentence [L] -> [D], landmark phrases [M, Lp] -> [M, D])."""
    return navclip_module.embed_text(p, config, sentence), navclip_module.embed_text(p, config,
                                                                                      marks)


def _path_embedder(env: NavEnv, navclip_module, config, chunk: int) -> Callable:
    def run(p, scenes, pose, mask):
        return jax.lax.map(lambda a: _embed_path(env, navclip_module, config, p, *a),
                           (scenes, pose, mask), batch_size=chunk)

    return run


def _text_scorer(navclip_module, config, chunk: int) -> Callable:
    def run(p, frame_emb, mask, sentence, marks, mark_mask):
        sent, lms = jax.lax.map(lambda a: _embed_texts(navclip_module, config, p, *a),
                                (sentence, marks), batch_size=chunk)  # [B, D], [B, M, D]
        return batched_tiaw(frame_emb, mask, sent, lms, mark_mask)

    return run


def make_scorer(env: NavEnv, navclip_module, config, chunk: int) -> Callable:
    """jit `(params, scenes [B], pose [B,T,3], mask [B,T], sentence [B,L], marks [B,M,Lp],
    mark_mask [B,M]) -> TIAWScores [B]`: frames re-rendered on the device (with a panoramic
    env, the 4 views of each pose are 4 frames of the path's video), `chunk` paths at a time."""
    embed, score = _path_embedder(env, navclip_module, config, chunk), _text_scorer(
        navclip_module, config, chunk)

    def run(p, scenes, pose, mask, sentence, marks, mark_mask):
        frames, frame_mask = embed(p, scenes, pose, mask)
        return score(p, frames, frame_mask, sentence, marks, mark_mask)

    return jax.jit(run)


def make_path_embedder(env: NavEnv, navclip_module, config, chunk: int) -> Callable:
    """jit `(params, scenes [B], pose [B,T,3], mask [B,T]) -> (frame_emb [B,T(*4),D], mask
    [B,T(*4)])`: the first half of `make_scorer`, `chunk` paths at a time; with
    `make_text_scorer`, for scoring many texts against the same paths (their frames once)."""
    return jax.jit(_path_embedder(env, navclip_module, config, chunk))


def make_text_scorer(navclip_module, config, chunk: int) -> Callable:
    """jit `(params, frame_emb [B,T,D], mask [B,T], sentence [B,L], marks [B,M,Lp], mark_mask
    [B,M]) -> TIAWScores [B]`: the second half of `make_scorer`."""
    return jax.jit(_text_scorer(navclip_module, config, chunk))


def scenes_of(train: SplitData, episodes: np.ndarray):
    """The train scenes of `episodes` [B] (leaves [B, ...])."""
    return jax.tree.map(lambda x: x[train.scene_index[episodes]], train.scenes)


@dataclasses.dataclass(frozen=True)
class NavCLIPScorer:
    """TIAW (Eqs. 2-5) with a trained navclip: the frames re-rendered and embedded on the device
    (`make_scorer`'s program), I_H and its landmarks embedded from their tokens."""

    program: Callable  # make_scorer's jitted program
    params: dict  # navclip's
    train: SplitData
    max_landmarks: int
    landmark_tokens: int
    needs: ScorerNeeds = ScorerNeeds(landmarks=True)

    def __call__(self, pairs: Pairs) -> Scored:
        marks, mark_mask = encode_landmarks(self.train.vocab, pairs.landmarks,
                                            self.max_landmarks, self.landmark_tokens)
        scores = jax.tree.map(np.asarray, self.program(
            self.params, scenes_of(self.train, pairs.episodes), pairs.pose, pairs.mask,
            pairs.tokens, marks, mark_mask))
        return _scored(scores, pairs.landmarks, mark_mask, self.max_landmarks, {})


@dataclasses.dataclass(frozen=True)
class HFClipScorer:
    """TIAW with transformers' CLIP on the host (`scoring.hf_clip`), on frames the device
    re-rendered; texts past CLIP's length are cut (counted as `clip_truncated`)."""

    clip: object  # hf_clip.HFClip
    max_landmarks: int
    needs: ScorerNeeds = ScorerNeeds(frames=True, landmarks=True)

    def __call__(self, pairs: Pairs) -> Scored:
        m, t = self.max_landmarks, pairs.frames.shape[1]
        out = self.clip.score(pairs.frames, pairs.mask[:, :t], pairs.texts, pairs.landmarks, m)
        mark_mask = np.array([[j < len(ws) for j in range(m)] for ws in pairs.landmarks])
        scores = TIAWScores(*(np.asarray(out[k]) for k in ("lambda", "coarse", "fine", "tiaw")))
        return _scored(scores, pairs.landmarks, mark_mask, m,
                       {"clip_truncated": int(out["truncated"])})


def _scored(scores: TIAWScores, words, mark_mask: np.ndarray, m: int, stats: dict) -> Scored:
    """A TIAW scorer's `Scored`: lambda = `batched_tiaw`'s lam; each pair's record the raw TIAW,
    S_coarse, S_fine and landmarks; the batch's non-finite count and means."""
    records = [{"tiaw": float(la), "coarse": float(c), "fine": float(f),
                "landmarks": list(ws[:m])}
               for la, c, f, ws in zip(scores.tiaw, scores.coarse, scores.fine, words)]
    stats = {**stats, "lambda_nan": int((~np.isfinite(scores.tiaw)).sum()),
             "coarse_mean": float(np.nanmean(scores.coarse)),
             "fine_mean": float(np.nanmean(scores.fine)),
             "landmarks_mean": float(mark_mask.sum(1).mean())}
    return Scored(lam=np.asarray(scores.lam, np.float32), records=records, stats=stats)
