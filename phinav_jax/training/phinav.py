"""The Phi-Nav cycle on one page (paper Sec. 3, Fig. 2): three stages as functions of explicit
inputs.

  Stage 1  `stage1_rollout`: the policy rolls out on train episodes, the expert's action mixed in
           with probability beta (DAgger) or the teacher ratio (scheduled sampling).
  Stage 2  `stage2_hindsight`: a hindsight speaker writes I_H for every executed path (Sec. 3.3)
           and a scorer gives its weight lambda (TIAW, Eqs. 2-5, or a fixed one, Sec. 3.4):
           a `Hindsight(tokens, lam, records, stats)`.
  Stage 3  `stage3_update`: one step of Adam on Eq. 7, L = L_expert + lambda L_hindsight, over a
           batch of expert entries and hindsight pairs (training/update.py, losses.phinav_loss).

Stage 2 has a device part (the frames' re-render for a speaker or scorer that reads pixels, the
generation of a speaker that runs on the device) and a host part (a host speaker, spaCy's
landmarks, the scorer). `stage2_prepare` runs the first, `stage2_finish` the second;
`overlapped` uses the gap to dispatch the next chunk's rollout, so the device rolls out chunk
c + 1 while the host writes chunk c's instructions:

    job[0] = dispatch(0)
    for c:  pending = prepare(c, job[c])   # waits for rollout c; Stage 2's device part
            job[c + 1] = dispatch(c + 1)   # the device rolls out c + 1 ...
            finish(pending)                # ... while the host finishes chunk c's Stage 2

A speaker failure or an empty text gives lambda = 0 for that episode (counted); a non-finite
lambda becomes 0 (counted, in `tiaw.batched_tiaw`); an I_H longer than the buffer's token width
is truncated (counted).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.scoring.base import Pairs, Scorer
from phinav_jax.scoring.landmarks import LandmarkExtractor
from phinav_jax.scoring.scorers import scenes_of
from phinav_jax.sim.env import NavEnv
from phinav_jax.sim.frames import make_path_renderer
from phinav_jax.speakers import make_speaker
from phinav_jax.speakers.base import (
    Request,
    SpeakStats,
    Speaker,
    SpeakerNeeds,
    speak,
    speaker_needs,
)
from phinav_jax.training.hindsight import (
    PhiNavConfig,
    executed_paths,
    make_lambda_scorer,
    phase,
    round_up,
)
from phinav_jax.training.rollout import Trajectory

# Stage 2 stats that are counts (summed over chunks and seeds); the others are means.
COUNT_STATS = ("hindsight_pairs", "hindsight_kept", "speaker_failures", "hindsight_truncated",
               "clip_truncated", "lambda_nan", "speaker_s")


# --- Stage 1 -----------------------------------------------------------------------------

def stage1_rollout(rollout: Callable, params, episodes, tokens: jax.Array, beta: float,
                   keys: jax.Array) -> Trajectory:
    """Stage 1: `rollout` (`rollout.make_rollout(seeds=True)`) of the seeds' `params` [K, ...] on
    `episodes` (leaves [K, n, ...]) with their instructions `tokens` [K, n, L], expert share
    `beta` and `keys` [K]: the device Trajectory [K, n, T]."""
    traj, _ = rollout(params, episodes, tokens, beta, keys)
    return traj


def overlapped(n_chunks: int, dispatch: Callable[[int], Any], prepare: Callable[[int, Any], Any],
               finish: Callable[[Any], None], overlap: bool, stage2: bool) -> None:
    """Runs chunks 0..n_chunks-1 of a collection: `dispatch(c)` starts chunk c's rollout on the
    device and returns its job; `prepare(c, job)` waits for it and runs the device part of its
    host work; `finish(pending)` the rest. With `overlap`, chunk c + 1 is dispatched after chunk
    c's `prepare` (where a Stage 2 runs: its device programs then do not queue behind the next
    rollout) or before it (`stage2` False); without, after chunk c's `finish` (the same results,
    the device idle during the host work)."""
    job = dispatch(0)
    for c in range(n_chunks):
        nxt = None
        more = c + 1 < n_chunks
        if overlap and not stage2 and more:
            nxt = dispatch(c + 1)
        pending = prepare(c, job)
        if overlap and stage2 and more:
            nxt = dispatch(c + 1)
        finish(pending)
        if not overlap and more:
            nxt = dispatch(c + 1)
        job = nxt


# --- Stage 2 -----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Stage2:
    """What Stage 2 holds for a run (built once by `make_stage2`): the speaker and the scorer
    with their declared needs, the landmark parser and the frame renderer where asked for."""

    cfg: PhiNavConfig
    train: SplitData
    max_tokens: int  # L, the buffer's token width
    speaker: Speaker
    speaker_needs: SpeakerNeeds
    scorer: Scorer
    landmarks: LandmarkExtractor | None  # scorer.needs.landmarks
    render: Callable | None  # make_path_renderer's, where frames are read

    @property
    def reads_frames(self) -> bool:
        return self.speaker_needs.frames or self.scorer.needs.frames


def make_stage2(cfg: PhiNavConfig, train: SplitData, env: NavEnv, max_tokens: int) -> Stage2:
    """Stage 2's parts for `cfg`: its speaker (`speakers.make_speaker`), the lambda scorer
    (`hindsight.make_lambda_scorer`), spaCy and the renderer where they are needed."""
    options = cfg.speaker_options(env.config.views)
    if cfg.speaker in ("learned", "describer"):
        options["vocab"] = train.vocab  # learned: one of another dataset is refused; describer:
        # its words are the dataset's
    speaker = make_speaker(cfg.speaker, cfg.mode, train.manifest.style, **options)
    needs = speaker_needs(speaker)
    scorer = make_lambda_scorer(cfg, train, env)
    reads = needs.frames or scorer.needs.frames
    return Stage2(cfg=cfg, train=train, max_tokens=max_tokens, speaker=speaker,
                  speaker_needs=needs, scorer=scorer,
                  landmarks=(LandmarkExtractor(workers=cfg.landmark_workers)
                             if scorer.needs.landmarks else None),
                  render=make_path_renderer(env, cfg.score_chunk) if reads else None)


@dataclasses.dataclass(frozen=True)
class Hindsight:
    """Stage 2's answer for n executed paths."""

    tokens: np.ndarray  # [n, L] i32 I_H in the run's vocabulary (0s where the speaker failed)
    lam: np.ndarray  # [n] f32 Eq. 7's lambda, 0 where the speaker failed or TIAW was not finite
    records: list[dict]  # n: what hindsight.jsonl records (text, lambda, TIAW's parts, path)
    stats: dict  # counts (`COUNT_STATS`) and means of the batch


@dataclasses.dataclass(frozen=True)
class Pending:
    """Stage 2 of n paths after its device part (`stage2_prepare`)."""

    traj: Any  # numpy, pose [n, T, 3], action [n, T], mask [n, T]
    idx: np.ndarray  # [n] train episodes
    frames: np.ndarray | None  # [n, T', (4,) H, W, 3] u8 where read, else None
    steps: list[np.ndarray] | None  # the steps of `frames` (a speaker's frame_steps), else None
    texts: list[str | None] | None  # I_H where the speaker runs on the device, else None
    speaker_s: float


def render_frames(s2: Stage2, episodes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Re-rendered frames [B, T, (4,) H, W, 3] u8 of poses [B, T, 3] in the episodes' scenes
    (T padded to a multiple of 16, so that few shapes compile)."""
    t = pose.shape[1]
    padded = np.concatenate([pose, np.repeat(pose[:, -1:], round_up(t) - t, 1)], 1)
    return np.asarray(s2.render(scenes_of(s2.train, episodes), padded))[:, :t]


def path_frames(s2: Stage2, traj, idx: np.ndarray
                ) -> tuple[np.ndarray | None, list[np.ndarray] | None]:
    """The executed paths' frames for the speaker and the scorer: (frames [B, T, ...] u8, None)
    of every valid step; or, for a speaker with `frame_steps` (and a scorer that reads none),
    (frames [B, K, ...], steps) of only the steps [k_i <= K] it reads of each row; (None, None)
    where nothing reads pixels."""
    if not s2.reads_frames:
        return None, None
    n_valid = np.maximum(np.asarray(traj.mask).sum(-1), 1)  # [B]
    if not s2.speaker_needs.frame_steps or s2.scorer.needs.frames:
        return render_frames(s2, idx, np.asarray(traj.pose)[:, :int(n_valid.max())]), None
    steps = [np.asarray(s2.speaker.frame_steps(int(n)), np.int64) for n in n_valid]
    k = max(len(s) for s in steps)
    index = np.stack([np.r_[s, np.repeat(s[-1:], k - len(s))] for s in steps])  # [B, K]
    pose = np.take_along_axis(np.asarray(traj.pose), index[..., None], 1)  # [B, K, 3]
    return render_frames(s2, idx, pose), steps


def requests(s2: Stage2, traj, idx: np.ndarray, rng: np.random.Generator,
             frames: np.ndarray | None = None,
             steps: list[np.ndarray] | None = None) -> list[Request]:
    """One Request per path, each with an expert example (tau*, I*) drawn from the train split by
    `rng`; `frames` and `steps` those of `path_frames`."""
    from phinav_jax.data.poses import path_poses

    train = s2.train
    n_valid = np.maximum(traj.mask.sum(-1), 1)
    examples = rng.integers(len(train), size=len(idx))
    in_context = s2.cfg.mode == "in_context"
    ex_pose = [path_poses(train, int(x)) for x in examples]  # tau*: [m, 3] each
    ex_frames = None
    if s2.speaker_needs.example_frames and in_context:
        m = max(len(p) for p in ex_pose)
        stacked = np.stack([np.concatenate([p, np.repeat(p[-1:], m - len(p), 0)])
                            for p in ex_pose])
        ex_frames = render_frames(s2, examples, stacked)
    houses = train.houses
    out = []
    for i, (e, n) in enumerate(zip(idx, n_valid)):
        n = int(n)
        ex = train.episodes[int(examples[i])]
        out.append(Request(
            house=houses[int(train.scene_index[e])], pose=traj.pose[i, :n],
            actions=traj.action[i, :n], example=ex["instruction"]["instruction_text"],
            instruction=train.episodes[int(e)]["instruction"]["instruction_text"],
            example_pose=ex_pose[i],
            frames=None if frames is None else frames[i, :n if steps is None else len(steps[i])],
            example_frames=None if ex_frames is None else ex_frames[i, : len(ex_pose[i])],
            frame_steps=None if steps is None else steps[i]))
    return out


def _speak(s2: Stage2, traj, idx, rng, frames, steps) -> tuple[list[str | None], float]:
    with phase("speaker"):  # the example's frames, the requests and the generation
        stats = SpeakStats()
        texts = speak(s2.speaker, requests(s2, traj, idx, rng, frames, steps), rng, stats,
                      s2.cfg.speaker_timeout_s or None)
    return texts, stats.seconds


def stage2_prepare(s2: Stage2, traj, idx: np.ndarray, rng: np.random.Generator) -> Pending:
    """Stage 2's device part for one seed's numpy paths `traj` [n, T] of train episodes `idx`
    [n]: the frames where read, and the texts where the speaker runs on the device."""
    with phase("frames"):
        frames, steps = path_frames(s2, traj, idx)
    texts, secs = None, 0.0
    if s2.speaker_needs.on_device:
        texts, secs = _speak(s2, traj, idx, rng, frames, steps)
    return Pending(traj=traj, idx=idx, frames=frames, steps=steps, texts=texts, speaker_s=secs)


def stage2_finish(s2: Stage2, p: Pending, rng: np.random.Generator) -> Hindsight:
    """Stage 2's host part: the speaker (on the host), I_H's tokens, landmarks and lambda."""
    texts, secs = p.texts, p.speaker_s
    if texts is None:
        texts, secs = _speak(s2, p.traj, p.idx, rng, p.frames, p.steps)
    vocab = s2.train.vocab
    tokens = np.zeros((len(p.idx), s2.max_tokens), np.int32)  # [n, L]
    truncated = 0
    for i, t in enumerate(texts):
        if t is not None:
            ids, cut = vocab.encode(t, s2.max_tokens, return_truncated=True)
            tokens[i] = ids
            truncated += cut > 0
    ok = np.array([t is not None for t in texts])  # [n]
    stats = {"hindsight_pairs": int(ok.sum()), "speaker_failures": int((~ok).sum()),
             "hindsight_truncated": int(truncated), "speaker_s": secs}
    plain = [t or "" for t in texts]
    words = None
    if s2.scorer.needs.landmarks:
        with phase("landmarks"):
            words = s2.landmarks.batch(plain, s2.cfg.lambda_mode)
    mask = np.asarray(p.traj.mask).copy()
    mask[:, 0] = True  # at least one frame
    with phase("scorer"):
        scored = s2.scorer(Pairs(episodes=p.idx, pose=np.asarray(p.traj.pose), mask=mask,
                                 texts=plain, tokens=tokens, landmarks=words,
                                 frames=p.frames if s2.scorer.needs.frames else None))
    lam = np.where(ok, scored.lam, 0.0).astype(np.float32)  # [n]
    stats.update(scored.stats, lambda_mean=float(lam[ok].mean()) if ok.any() else 0.0)
    records = [{"text": t, "lambda": float(w), **r, "path": path}
               for t, w, r, path in zip(texts, lam, scored.records, executed_paths(p.traj))]
    return Hindsight(tokens=tokens, lam=lam, records=records, stats=stats)


def stage2_hindsight(s2: Stage2, traj, idx: np.ndarray, rng: np.random.Generator) -> Hindsight:
    """Stage 2 on one seed's numpy paths `traj` [n, T] of train episodes `idx` [n], with nothing
    to overlap it with: `stage2_finish(stage2_prepare(...))`."""
    return stage2_finish(s2, stage2_prepare(s2, traj, idx, rng), rng)


def no_hindsight(max_tokens: int) -> Hindsight:
    """Stage 2 of no path (a process with no rows of a chunk)."""
    return Hindsight(tokens=np.zeros((0, max_tokens), np.int32), lam=np.zeros(0, np.float32),
                     records=[], stats={})


# --- Stage 3 -----------------------------------------------------------------------------

def stage3_update(update: Callable, state, batch, num_seeds: int) -> tuple[Any, dict]:
    """Stage 3: `update` (`update.make_update(seeds=True)`, or the ETP agent's) of `state`
    [K, ...] on `batch` [K, B, ...]: (the new state, its metrics as numpy float64 [K])."""
    state, metrics = update(state, batch)
    return state, {k: np.broadcast_to(np.asarray(v, np.float64), (num_seeds,))
                   for k, v in metrics.items()}


# --- Stage 2's stats over a collection ---------------------------------------------------

def add_stats(totals: dict, stats: dict, n: int) -> None:
    """Adds one Stage 2 call's `stats` over `n` episodes into `totals`: counts summed, means
    weighted by episodes (`stats_summary` turns them back into means)."""
    for key, v in stats.items():
        totals[key] = totals.get(key, 0) + v * (1 if key in COUNT_STATS else n)
    totals["_n"] = totals.get("_n", 0) + n


def stats_summary(totals: dict) -> dict:
    """The counts and means of a collection's Stage 2 (`add_stats`'s totals; `example_text`
    kept as it is)."""
    totals = dict(totals)
    n = max(totals.pop("_n", 1), 1)
    return {k: (v if k in COUNT_STATS or k == "example_text" else v / n)
            for k, v in totals.items()}
