"""Trains NavCLIP, the frame/text dual encoder of TIAW (paper Sec. 3.4), on a dataset's train paths.

  python -m experiments.train_navclip --data_dir=data/small --out=runs/navclip \
      [--steps=2000 --extra_houses=150]

Renders the frames along the ground-truth paths of `train`, `val_seen` and `val_unseen` with the
landmark phrases in view, adds the frames of `--extra_houses` new procedural houses (their own seed
stream: none is a val_unseen house) to the frame<->phrase pool, trains frame<->phrase and
trajectory<->instruction InfoNCE on `train`,
prints the retrieval metrics of the two validation splits beside their chance levels, and writes
OUT/navclip.msgpack, OUT/navclip_config.json (`phinav_jax.scoring.navclip.load` reads them back)
and OUT/navclip_eval.json; with --share < 1 it trains on that share of the train split's expert
episodes only (the agent's subset: `experiments.expert_share`), recorded in
OUT/expert_share.json.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
from absl import app, flags

from experiments import expert_share
from experiments.cli import main_for
from phinav_jax.data.dataset import load_split, merge_splits
from phinav_jax.data.presets import get_preset
from phinav_jax.data.r2r_format import AUG_SPLIT, DatasetError, write_report
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.scoring import navclip
from phinav_jax.sim.env import EnvConfig, NavEnv

_DATA = flags.DEFINE_string("data_dir", None, "A dataset built by experiments.build_dataset.")
_OUT = flags.DEFINE_string("out", None, "Folder for the model and navclip_eval.json.")
_STEPS = flags.DEFINE_integer("steps", 2000, "Training steps.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the initial params and the batches.")
_WIDTH = flags.DEFINE_integer("width", 32, "Frame width (pixels).")
_HEIGHT = flags.DEFINE_integer("height", 32, "Frame height (pixels).")
_BATCH = flags.DEFINE_integer("batch_size", 128, "Frame-phrase pairs per step.")
_PATHS = flags.DEFINE_integer("paths_per_batch", 32, "Trajectory-instruction pairs per step.")
_LR = flags.DEFINE_float("lr", 3e-3, "Peak learning rate (AdamW, warm-up then cosine).")
_EVERY = flags.DEFINE_integer("every", 2, "Keep every n-th frame of a path.")
_MIN_PIXELS = flags.DEFINE_integer("min_pixels", 12, "Pixels a landmark must cover to be seen.")
_CANDIDATES = flags.DEFINE_integer(
    "num_candidates", 0, "Paths per retrieval group for trajectory<->instruction R@1; 0: all.")
_EXTRA = flags.DEFINE_integer(
    "extra_houses", 150, "Extra procedural houses (own seed stream, none of the dataset's) whose "
    "frames join the frame<->phrase pool; 0: the train split's frames only.")
_EXTRA_FRAMES = flags.DEFINE_integer("extra_frames_per_house", 64, "Frames per extra house.")
_HARD = flags.DEFINE_float(
    "hard_negative_rate", 0.0, "Landmark-swap hard negatives of the trajectory->instruction "
    "loss: each category mention swapped with this probability (0: none).")
_CALIB = flags.DEFINE_float(
    "calibration_weight", 0.0, "Weight of the hinge that puts categories in view above 0.5 "
    "cosine and the others below 0 (navclip.calibration_loss; 0: off).")
_SIGMOID = flags.DEFINE_float(
    "sigmoid_weight", 0.0, "Weight of the pairwise sigmoid loss that puts every true "
    "trajectory-instruction cosine above one shared threshold and every wrong or landmark-swapped "
    "one below it (navclip.sentence_sigmoid_loss; 0: off).")
_AUGMENT = flags.DEFINE_bool(
    "augment", False, "Also train on the train_aug split's paths and instructions (made by "
    "build_dataset --augment_only): more trajectory-instruction pairs in the train houses.")
_TINY = flags.DEFINE_bool("tiny_model", False, "Use NavCLIPConfig.tiny (for smoke tests).")
flags.mark_flags_as_required(["data_dir", "out"])

EVAL_SPLITS = ("val_seen", "val_unseen")


def check_flags() -> None:
    data_dir = Path(_DATA.value)
    if not data_dir.is_dir():
        raise DatasetError(f"--data_dir={_DATA.value!r}: folder not found")
    for name, value in (("steps", _STEPS.value), ("width", _WIDTH.value),
                        ("height", _HEIGHT.value), ("batch_size", _BATCH.value),
                        ("paths_per_batch", _PATHS.value), ("every", _EVERY.value),
                        ("min_pixels", _MIN_PIXELS.value),
                        ("extra_frames_per_house", _EXTRA_FRAMES.value)):
        if value < 1:
            raise app.UsageError(f"--{name}={value}: must be >= 1")
    if _CALIB.value < 0:
        raise app.UsageError(f"--calibration_weight={_CALIB.value}: must be >= 0")
    if _SIGMOID.value < 0:
        raise app.UsageError(f"--sigmoid_weight={_SIGMOID.value}: must be >= 0")
    if not 0.0 <= _HARD.value <= 1.0:
        raise app.UsageError(f"--hard_negative_rate={_HARD.value}: must be in [0, 1]")


def format_metrics(split: str, m: dict[str, float]) -> str:
    head = (f"{split}: {int(m['frames'])} frames, {int(m['paths'])} paths, "
            f"{int(m['instructions'])} instructions")
    lines = [head]
    lines.append(f"  frame->landmark top-1  {m['frame_landmark_top1']:.3f}   (chance "
                 f"{m['frame_landmark_chance']:.3f}, best constant {m['frame_landmark_prior']:.3f};"
                 f" {int(m['frame_landmark_frames'])} frames, {int(m['categories'])} categories)")
    lines.append(f"  frame->phrase top-1    {m['frame_phrase_top1']:.3f}   (chance "
                 f"{m['frame_phrase_chance']:.3f}, best constant {m['frame_phrase_prior']:.3f}; "
                 f"{int(m['phrases'])} phrases with colours)")
    lines.append(f"  instruction->traj R@1  {m['instr_to_traj_r1']:.3f}   (chance "
                 f"{m['instr_to_traj_chance']:.3f}; {m['candidates']:.0f} candidates)")
    lines.append(f"  traj->instruction R@1  {m['traj_to_instr_r1']:.3f}   (chance "
                 f"{m['traj_to_instr_chance']:.3f})")
    return "\n".join(lines)


def run() -> dict:
    check_flags()
    t0 = time.time()
    splits = {name: load_split(_DATA.value, name) for name in ("train", *EVAL_SPLITS)}
    full = len(splits["train"])
    splits["train"] = share_train = expert_share.from_flags(splits["train"])  # --share
    if _AUGMENT.value and expert_share.SHARE.value < 1.0:
        raise app.UsageError("--augment with --share < 1: train_aug's paths are built from every "
                             "train path; train on the share's episodes alone")
    if _AUGMENT.value:  # a missing train_aug is refused by read_episodes, with its build command
        splits["train"] = merge_splits(splits["train"], load_split(_DATA.value, AUG_SPLIT))
    train = splits["train"]
    m = train.manifest
    env = NavEnv(m.budget, EnvConfig(camera=CameraConfig(_WIDTH.value, _HEIGHT.value),
                                     semantic=True, grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    data = {name: navclip.frame_phrase_data(s, env, train.vocab, every=_EVERY.value,
                                            min_pixels=_MIN_PIXELS.value)
            for name, s in splits.items()}
    if _EXTRA.value > 0:
        extra = navclip.extra_house_data(
            train.vocab, get_preset(m.preset).house, _EXTRA.value, _EXTRA_FRAMES.value,
            CameraConfig(_WIDTH.value, _HEIGHT.value), seed=_SEED.value,
            min_pixels=_MIN_PIXELS.value, grid_resolution=m.grid_resolution,
            agent_radius=m.agent_radius)
        print(f"extra houses: {_EXTRA.value} houses, {extra.num_frames} frames "
              f"({int(extra.visible.any(1).sum())} with a landmark in view)")
    fit_data = data["train"] if _EXTRA.value <= 0 else navclip.merge_frames(data["train"], extra)
    ph = data["train"].phrases
    print(f"rendered {sum(d.num_frames for d in data.values())} frames "
          f"({_WIDTH.value}x{_HEIGHT.value}) in {time.time() - t0:.1f} s; "
          f"{len(ph)} phrases ({ph.num_categories} categories), not in the vocabulary: "
          f"{', '.join(ph.skipped) or 'none'}")
    vocab_size = len(train.vocab)
    config = (navclip.NavCLIPConfig.tiny(vocab_size) if _TINY.value
              else navclip.NavCLIPConfig(vocab_size=vocab_size))
    tc = navclip.TrainConfig(steps=_STEPS.value, batch_size=_BATCH.value,
                             paths_per_batch=_PATHS.value, lr=_LR.value,
                             hard_negative_rate=_HARD.value,
                             calibration_weight=_CALIB.value,
                             sigmoid_weight=_SIGMOID.value)
    t1 = time.time()
    params, history = navclip.fit(fit_data, config, tc, seed=_SEED.value,
                                  log_every=max(_STEPS.value // 10, 1))
    train_s = time.time() - t1
    print(f"trained {tc.steps} steps in {train_s:.1f} s "
          f"({navclip.num_params(params)} parameters)")
    out = Path(_OUT.value)
    navclip.save(out, params, config)  # before the evaluation: a cut run keeps its model
    expert_share.record(out, share_train, full)
    results = {}
    for name in ("train", *EVAL_SPLITS):
        results[name] = navclip.retrieval_metrics(params, config, data[name],
                                                  _CANDIDATES.value or None, seed=_SEED.value)
        print(format_metrics(name, results[name]))
    report = {
        "data_dir": _DATA.value, "seed": _SEED.value, "frame_size": [_HEIGHT.value, _WIDTH.value],
        "every": _EVERY.value, "min_pixels": _MIN_PIXELS.value, "extra_houses": _EXTRA.value,
        "extra_frames_per_house": _EXTRA_FRAMES.value, "augment": _AUGMENT.value,
        "config": config.to_json(),
        "train_config": dataclasses.asdict(tc), "phrases": list(ph.texts),
        "skipped_phrases": list(ph.skipped), "history": history, "train_s": round(train_s, 1),
        "wall_s": round(time.time() - t0, 1), "device": jax.devices()[0].device_kind,
        "metrics": results,
    }
    write_report(out / "navclip_eval.json", report)
    print(f"wrote {out / navclip.PARAMS_FILE}, {out / navclip.CONFIG_FILE} and "
          f"{out / 'navclip_eval.json'} ({time.time() - t0:.1f} s in all)")
    return report


main = main_for(run)


if __name__ == "__main__":
    app.run(main)
