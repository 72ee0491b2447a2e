"""Stage 2 of the Phi-Nav cycle (paper Secs. 3.3-3.4) on the host, between the jitted stages: a
hindsight speaker writes I_H for each executed trajectory (with one expert example (tau*, I*)
from the train split in its context; for a speaker that reads pixels, both paths' frames are
re-rendered on the device first), spaCy finds I_H's landmark nouns, and TIAW's lambda (Eqs. 2-5)
comes from a jitted navclip program that re-renders and embeds the frames on the device, or from
transformers' CLIP on the host (`hf_clip`). The pairs go into the buffer as hindsight entries,
supervised by their own executed actions with weight lambda (Eq. 7).

A speaker failure or an empty text gives lambda = 0 for that episode (counted); a non-finite
lambda becomes 0 (counted); an I_H longer than the buffer's token width is truncated (counted).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.scoring.tiaw import LAMBDA_MODES, batched_tiaw
from phinav_jax.sim.env import STOP, NavEnv
from phinav_jax.speakers import SPEAKERS, make_speaker
from phinav_jax.speakers.base import Request, SpeakStats, speak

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


def _paths(traj) -> list[list[list[float]]]:
    """Each row's executed path as rounded (x, y) positions (the path I_H describes), for
    hindsight.jsonl and the qualitative figure (`evaluation/figures.py`)."""
    n = np.maximum(np.asarray(traj.mask).sum(-1), 1)
    return [np.round(np.asarray(p[:k, :2], np.float64), 2).tolist()
            for p, k in zip(np.asarray(traj.pose), n)]


def _round_up(n: int, step: int = 16) -> int:
    return max(step, -(-n // step) * step)


class HindsightStage:
    """`stage(traj, idx, rng) -> (tokens [n, L], weight [n], stats, texts)` for one seed's
    rollouts `traj` of train episodes `idx` [n]; `self.last` then holds each pair's record."""

    def __init__(self, cfg: PhiNavConfig, train: SplitData, env: NavEnv, max_tokens: int,
                 log: Callable[[str], None] = print):
        self.cfg, self.train, self.env, self.max_tokens = cfg, train, env, max_tokens
        self.log = log
        options = cfg.speaker_options(env.config.views)
        if cfg.speaker == "learned":
            options["vocab"] = train.vocab  # a speaker trained on another dataset is refused
        self.speaker = make_speaker(cfg.speaker, cfg.mode, train.manifest.style, **options)
        self.needs_frames = bool(getattr(self.speaker, "needs_frames", False))
        # the example path's frames: a second render (and copy) of a whole chunk, for lvlm only
        self.needs_example_frames = self.needs_frames and bool(
            getattr(self.speaker, "needs_example_frames", False))
        self.stats = SpeakStats()
        self.scorer = self.hf_clip = None
        if self.needs_frames or (cfg.scorer == "hf_clip" and cfg.lambda_mode != "fixed"):
            self.render_paths = make_path_renderer(env, cfg.score_chunk)
        if cfg.lambda_mode != "fixed":
            from phinav_jax.scoring.landmarks import LandmarkExtractor

            self.landmarks = LandmarkExtractor(workers=cfg.landmark_workers)
            if cfg.scorer == "hf_clip":
                from phinav_jax.scoring import hf_clip

                self.hf_clip = hf_clip.load(cfg.hf_clip_dir, device=cfg.hf_device)
            else:
                from phinav_jax.scoring import navclip

                self.navclip_params, self.navclip_config = navclip.load(cfg.navclip_dir)
                if self.navclip_config.vocab_size != len(train.vocab):
                    raise ValueError(f"{cfg.navclip_dir}: navclip vocab_size "
                                     f"{self.navclip_config.vocab_size} != the dataset's "
                                     f"{len(train.vocab)}; train it on this dataset")
                self.scorer = make_scorer(env, navclip, self.navclip_config, cfg.score_chunk)
        # A speaker that reads only some steps of a path (the learned one's `frame_steps`) gets
        # those steps' frames alone, unless a host scorer needs every frame.
        self.frame_steps = (getattr(self.speaker, "frame_steps", None)
                            if self.hf_clip is None else None)
        self.houses = train.houses
        self.last: list[dict] = []  # per pair of the latest call: text, lambda (and TIAW parts)
        # Called (once per call) where this stage stops needing the JAX device for a while: after
        # the frames for a speaker on the host (narrator, lvlm), after the generation for one
        # on the device (learned). Trainer.collect dispatches the next rollout there.
        self.host_phase: Callable[[], None] | None = None
        self.speaker_on_device = bool(getattr(self.speaker, "runs_on_device", False))

    def _release(self) -> None:
        if self.host_phase is not None:
            self.host_phase()

    def scenes_of(self, episodes: np.ndarray):
        """The train scenes of `episodes` [B] (leaves [B, ...])."""
        return jax.tree.map(lambda x: x[self.train.scene_index[episodes]], self.train.scenes)

    def frames(self, episodes: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Re-rendered frames [B, T, (4,) H, W, 3] u8 of poses [B, T, 3] in the episodes' scenes
        (T padded to a multiple of 16, so that few shapes compile)."""
        t = pose.shape[1]
        padded = np.concatenate([pose, np.repeat(pose[:, -1:], _round_up(t) - t, 1)], 1)
        return np.asarray(self.render_paths(self.scenes_of(episodes), padded))[:, :t]

    def speaker_frames(self, traj, idx: np.ndarray
                       ) -> tuple[np.ndarray | None, list[np.ndarray] | None]:
        """The executed paths' frames for the speaker (and a host scorer): (frames [B, T, ...]
        u8, None) of every valid step; or, for a speaker with `frame_steps`, (frames [B, K,
        ...], steps) of only the steps [k_i <= K] it reads of each row, about half of them and
        at most its `max_frames` (rendered and copied to the host that much less); (None,
        None) where nothing reads pixels."""
        if not (self.needs_frames or self.hf_clip is not None):
            return None, None
        n_valid = np.maximum(np.asarray(traj.mask).sum(-1), 1)  # [B]
        if self.frame_steps is None:
            return self.frames(idx, np.asarray(traj.pose)[:, :int(n_valid.max())]), None
        steps = [np.asarray(self.frame_steps(int(n)), np.int64) for n in n_valid]
        k = max(len(s) for s in steps)
        index = np.stack([np.r_[s, np.repeat(s[-1:], k - len(s))] for s in steps])  # [B, K]
        pose = np.take_along_axis(np.asarray(traj.pose), index[..., None], 1)  # [B, K, 3]
        return self.frames(idx, pose), steps

    def requests(self, traj, idx: np.ndarray, rng: np.random.Generator,
                 frames: np.ndarray | None = None,
                 steps: list[np.ndarray] | None = None) -> list[Request]:
        """One Request per episode; `frames` and `steps` those of `speaker_frames`, needed where
        the speaker reads pixels."""
        from phinav_jax.scoring.navclip import path_poses

        n_valid = np.maximum(traj.mask.sum(-1), 1)
        examples = rng.integers(len(self.train), size=len(idx))
        in_context = self.cfg.mode == "in_context"
        ex_pose = [path_poses(self.train, int(x)) for x in examples]  # tau*: [m, 3] each
        ex_frames = None
        if self.needs_example_frames and in_context:
            m = max(len(p) for p in ex_pose)
            stacked = np.stack([np.concatenate([p, np.repeat(p[-1:], m - len(p), 0)])
                                for p in ex_pose])
            ex_frames = self.frames(examples, stacked)
        out = []
        for i, (e, n) in enumerate(zip(idx, n_valid)):
            n = int(n)
            ex = self.train.episodes[int(examples[i])]
            out.append(Request(
                house=self.houses[int(self.train.scene_index[e])], pose=traj.pose[i, :n],
                actions=traj.action[i, :n], example=ex["instruction"]["instruction_text"],
                example_pose=ex_pose[i],
                frames=None if frames is None else frames[i, :n if steps is None
                                                           else len(steps[i])],
                example_frames=None if ex_frames is None else ex_frames[i, : len(ex_pose[i])],
                frame_steps=None if steps is None else steps[i]))
        return out

    def __call__(self, traj, idx: np.ndarray, rng: np.random.Generator):
        cfg = self.cfg
        # Rendered once, for the speaker and for a host scorer alike, up to the longest path.
        t_max = int(max(traj.mask.sum(-1).max(), 1))
        with phase("frames"):
            frames, steps = self.speaker_frames(traj, idx)
        if not self.speaker_on_device:
            self._release()
        with phase("speaker"):  # the example's frames, the requests and the generation
            texts = speak(self.speaker, self.requests(traj, idx, rng, frames, steps), rng,
                          self.stats, cfg.speaker_timeout_s or None)
        if self.speaker_on_device:
            self._release()
        vocab = self.train.vocab
        tokens = np.zeros((len(idx), self.max_tokens), np.int32)
        truncated = 0
        for i, t in enumerate(texts):
            if t is not None:
                ids, cut = vocab.encode(t, self.max_tokens, return_truncated=True)
                tokens[i] = ids
                truncated += cut > 0
        ok = np.array([t is not None for t in texts])
        stats = {"hindsight_pairs": int(ok.sum()), "speaker_failures": int((~ok).sum()),
                 "hindsight_truncated": int(truncated)}
        if cfg.lambda_mode == "fixed":
            weight = np.where(ok, cfg.fixed_lambda, 0.0).astype(np.float32)
            stats["lambda_mean"] = float(weight[ok].mean()) if ok.any() else 0.0
            self.last = [{"text": t, "lambda": float(w), "path": p}
                         for t, w, p in zip(texts, weight, _paths(traj))]
            return tokens, weight, stats, texts
        with phase("landmarks"):
            words = self.landmarks.batch([t or "" for t in texts], cfg.lambda_mode)
        m = cfg.max_landmarks
        mask = traj.mask.copy()
        mask[:, 0] = True  # at least one frame
        with phase("scorer"):
            if self.hf_clip is not None:  # frames rendered on the device, CLIP on the host
                scored = self.hf_clip.score(frames, mask[:, :t_max],
                                            [t or "" for t in texts], words, m)
                lam, raw, coarse, fine = (scored[k] for k in ("lambda", "tiaw", "coarse", "fine"))
                stats["clip_truncated"] = int(scored["truncated"])  # past CLIP's text length
                mark_mask = np.array([[j < len(ws) for j in range(m)] for ws in words])
            else:
                marks, mark_mask = encode_landmarks(vocab, words, m, cfg.landmark_tokens)
                lam, coarse, fine, raw = (np.asarray(x) for x in self.scorer(
                    self.navclip_params, self.scenes_of(idx), traj.pose, mask, tokens, marks,
                    mark_mask))
        bad = ~np.isfinite(raw)
        weight = np.where(ok, lam, 0.0).astype(np.float32)  # batched_tiaw: NaN -> 0, clip at 0
        self.last = [{"text": t, "lambda": float(w), "tiaw": float(la), "coarse": float(c),
                      "fine": float(f), "landmarks": list(ws[:m]), "path": p}
                     for t, w, la, c, f, ws, p in zip(texts, weight, raw, coarse, fine, words,
                                                      _paths(traj))]
        stats.update(lambda_nan=int(bad.sum()),
                     lambda_mean=float(weight[ok].mean()) if ok.any() else 0.0,
                     coarse_mean=float(np.nanmean(coarse)), fine_mean=float(np.nanmean(fine)),
                     landmarks_mean=float(mark_mask.sum(1).mean()))
        return tokens, weight, stats, texts
