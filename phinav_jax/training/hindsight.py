"""The parts of Stage 2 of the Phi-Nav cycle (paper Secs. 3.3-3.4) that training/phinav.py puts
together: the cycle's config (`PhiNavConfig`), the scorers of lambda (`FixedLambda`, or TIAW of
Eqs. 2-5 with a jitted navclip program that re-renders and embeds the frames on the device,
`NavCLIPScorer`, or with transformers' CLIP on the host, `HFClipScorer`), the path renderer for
speakers and scorers that read pixels, and the hindsight entries' targets (Eq. 6: the executed
actions, STOP at the described path's end).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.scoring.tiaw import LAMBDA_MODES, TIAWScores, batched_tiaw
from phinav_jax.sim.env import STOP, NavEnv
from phinav_jax.speakers import SPEAKERS
from phinav_jax.speakers.base import FixedLambda, Pairs, Scored, Scorer, ScorerNeeds

SCORERS = ("navclip", "hf_clip", "none")
SPEAKER_MODES = ("in_context", "zero_shot", "template")
STAGE2_PHASES = ("frames", "speaker", "landmarks", "scorer")  # traced as phinav/stage2/<phase>


def phase(name: str) -> jax.profiler.TraceAnnotation:
    """A profiler annotation around one part of Stage 2 (free when no trace is captured):
    experiments/profile_phinav.py reads each part's host time and device overlap from it."""
    return jax.profiler.TraceAnnotation(f"phinav/stage2/{name}")


@dataclasses.dataclass(frozen=True)
class PhiNavConfig:
    """`--config.phinav.*`: the hindsight cycle's switches."""

    enabled: bool = False
    speaker: str = "narrator"
    mode: str = "in_context"  # in_context | zero_shot | template
    scorer: str = "navclip"  # navclip | none (lambda_mode fixed only)
    lambda_mode: str = "tiaw_landmark"  # tiaw_landmark | tiaw | fixed
    fixed_lambda: float = 1.0
    navclip_dir: str = "runs/navclip"  # a trained navclip (experiments/train_navclip.py)
    hf_clip_dir: str = ""  # scorer hf_clip: a local transformers CLIPModel directory
    speaker_dir: str = "runs/speaker"  # speaker learned: experiments/train_speaker.py's --out
    lvlm_model: str = "Qwen/Qwen2.5-VL-7B-Instruct"  # speaker lvlm: a local directory or hub id
    lvlm_max_new_tokens: int = 160
    hf_device: str = "cpu"  # where the HF models (lvlm, hf_clip) run on the host: cpu | cuda
    max_landmarks: int = 8  # M of Eqs. 3-4 (more are dropped)
    landmark_tokens: int = 6  # tokens per landmark phrase
    hallucination_rate: float = 0.0  # narrator only
    omission_rate: float = 0.0  # narrator only
    describer_error_rate: float = 0.0  # describer only: the share of its texts with an error
    speaker_timeout_s: float = 0.0  # > 0: a speaker call slower than this counts as failed
    speaker_workers: int = 0  # speaker narrator: processes writing the texts (0: this one)
    landmark_workers: int = 0  # processes parsing I_H's landmarks with spaCy (0: this one)
    # speaker learned: requests generated at once (one device program each; fewer round trips
    # with more, but a smaller Stage 2 pads up to the next power of two below it)
    speaker_batch: int = 32
    score_chunk: int = 16  # trajectories re-rendered and embedded at once
    # The path I_H describes ends at the last visited pose, so a hindsight entry's target there
    # is STOP, also where the rollout was cut at `rollout_steps` before the agent stopped (else
    # every cut rollout teaches "keep going" at the place its instruction says to stop).
    stop_at_end: bool = True

    def __post_init__(self):
        checks = (("speaker", SPEAKERS), ("mode", SPEAKER_MODES), ("scorer", SCORERS),
                  ("lambda_mode", LAMBDA_MODES))
        for field, allowed in checks:
            if getattr(self, field) not in allowed:
                raise ValueError(f"phinav.{field}: unknown value {getattr(self, field)!r}; "
                                 f"expected one of {allowed}")
        if self.speaker_batch < 1:
            raise ValueError(f"phinav.speaker_batch must be >= 1, got {self.speaker_batch}")
        if self.lambda_mode != "fixed" and self.scorer == "none":
            raise ValueError(f"phinav.lambda_mode {self.lambda_mode!r} needs a scorer "
                             "(phinav.scorer='navclip' or 'hf_clip')")
        if self.scorer == "hf_clip" and self.lambda_mode != "fixed" and not self.hf_clip_dir:
            raise ValueError("phinav.scorer 'hf_clip' needs phinav.hf_clip_dir (a local "
                             "transformers CLIP directory)")

    def speaker_options(self, views: str = "mono") -> dict:
        """The keyword arguments of `make_speaker` for this speaker (`views`: the env's)."""
        if self.speaker == "narrator":
            return dict(hallucination_rate=self.hallucination_rate,
                        omission_rate=self.omission_rate, workers=self.speaker_workers)
        if self.speaker == "learned":
            return dict(directory=self.speaker_dir, views=views, batch_size=self.speaker_batch)
        if self.speaker == "describer":
            return dict(error_rate=self.describer_error_rate)
        if self.speaker in ("own_instruction", "random_instruction"):
            return {}
        return dict(model=self.lvlm_model, max_new_tokens=self.lvlm_max_new_tokens,
                    device=self.hf_device, views=views)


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


def hindsight_targets(traj, stop_at_end: bool):
    """The executed trajectories as Stage 3's targets (Eq. 6): the executed actions, with STOP at
    each path's last visited step where `stop_at_end` (numpy leaves, [B, T])."""
    if not stop_at_end:
        return traj
    last = np.maximum(np.asarray(traj.mask).sum(-1), 1) - 1  # [B]
    action = np.array(traj.action, copy=True)
    action[np.arange(len(last)), last] = STOP
    return traj.replace(action=action)


def make_path_renderer(env: NavEnv, chunk: int) -> Callable:
    """jit `(scenes [B], pose [B,T,3]) -> rgb [B,T,H,W,3] u8` (mono) or `[B,T,4,H,W,3]` (pano):
    the frames of whole paths, for speakers and scorers that read pixels on the host."""

    def run(scenes, pose):
        def one(a):
            scene, p = a
            return jax.vmap(lambda q: env.render_pose(scene, q)["rgb"])(p)

        return jax.lax.map(one, (scenes, pose), batch_size=chunk)

    return jax.jit(run)


def executed_paths(traj) -> list[list[list[float]]]:
    """Each row's executed path as rounded (x, y) positions (the path I_H describes), for
    hindsight.jsonl and the qualitative figure (`evaluation/figures.py`)."""
    n = np.maximum(np.asarray(traj.mask).sum(-1), 1)
    return [np.round(np.asarray(p[:k, :2], np.float64), 2).tolist()
            for p, k in zip(np.asarray(traj.pose), n)]


def round_up(n: int, step: int = 16) -> int:
    return max(step, -(-n // step) * step)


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


def make_lambda_scorer(cfg: PhiNavConfig, train: SplitData, env: NavEnv) -> Scorer:
    """The run's scorer of lambda: `FixedLambda` (lambda_mode fixed), else TIAW with the
    configured dual encoder (navclip, checked against the dataset's vocabulary, or hf_clip)."""
    if cfg.lambda_mode == "fixed":
        return FixedLambda(cfg.fixed_lambda)
    if cfg.scorer == "hf_clip":
        from phinav_jax.scoring import hf_clip

        return HFClipScorer(hf_clip.load(cfg.hf_clip_dir, device=cfg.hf_device),
                            cfg.max_landmarks)
    from phinav_jax.scoring import navclip

    params, config = navclip.load(cfg.navclip_dir)
    if config.vocab_size != len(train.vocab):
        raise ValueError(f"{cfg.navclip_dir}: navclip vocab_size {config.vocab_size} != the "
                         f"dataset's {len(train.vocab)}; train it on this dataset")
    return NavCLIPScorer(make_scorer(env, navclip, config, cfg.score_chunk), params, train,
                         cfg.max_landmarks, cfg.landmark_tokens)
