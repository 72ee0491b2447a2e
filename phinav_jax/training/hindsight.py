"""The parts of Stage 2 of the Phi-Nav cycle (paper Secs. 3.3-3.4) that training/phinav.py puts
together: the cycle's config (`PhiNavConfig`), the choice of the run's scorer of lambda
(`make_lambda_scorer`: `FixedLambda`, or one of scoring/scorers.py's TIAW scorers of Eqs. 2-5),
and the hindsight entries' targets (Eq. 6: the executed actions, STOP at the described path's
end).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from phinav_jax.data.dataset import SplitData
from phinav_jax.scoring.base import FixedLambda, Scorer
from phinav_jax.scoring.scorers import HFClipScorer, NavCLIPScorer, make_scorer
from phinav_jax.scoring.tiaw import LAMBDA_MODES
from phinav_jax.sim.env import STOP, NavEnv
from phinav_jax.speakers import SPEAKERS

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


def hindsight_targets(traj, stop_at_end: bool):
    """The executed trajectories as Stage 3's targets (Eq. 6): the executed actions, with STOP at
    each path's last visited step where `stop_at_end` (numpy leaves, [B, T])."""
    if not stop_at_end:
        return traj
    last = np.maximum(np.asarray(traj.mask).sum(-1), 1) - 1  # [B]
    action = np.array(traj.action, copy=True)
    action[np.arange(len(last)), last] = STOP
    return traj.replace(action=action)


def executed_paths(traj) -> list[list[list[float]]]:
    """Each row's executed path as rounded (x, y) positions (the path I_H describes), for
    hindsight.jsonl and the qualitative figure (`evaluation/figures.py`)."""
    n = np.maximum(np.asarray(traj.mask).sum(-1), 1)
    return [np.round(np.asarray(p[:k, :2], np.float64), 2).tolist()
            for p, k in zip(np.asarray(traj.pose), n)]


def round_up(n: int, step: int = 16) -> int:
    return max(step, -(-n // step) * step)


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
