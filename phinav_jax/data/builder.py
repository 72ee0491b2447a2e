"""Builds a dataset: houses, sampled paths, expert ground truth, annotator instructions, files.

Everything is written into a hidden partial folder beside the target and renamed into place at
the end, so an interrupted build leaves nothing half-written. Same seed, same bytes.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from phinav_jax.data import annotator, path_facts
from phinav_jax.data.presets import Preset, get_preset
from phinav_jax.data.r2r_format import (
    AUG_SPLIT,
    FORMAT_VERSION,
    SPLITS,
    DatasetError,
    atomic_write_bytes,
    drop_repeats,
    dumps_json,
    episodes_file,
    read_episodes,
    write_json_gz,
)
from phinav_jax.data.vocab import Vocab, tokenize
from phinav_jax.scenes.generator import generate_house
from phinav_jax.scenes.house import House, dumps_metadata
from phinav_jax.scenes.mjcf import CameraConfig, GeomBudget, to_mjcf
from phinav_jax.scenes.occupancy import largest_component
from phinav_jax.sim import batch, geodesic
from phinav_jax.sim.env import FORWARD, EnvConfig, NavEnv, quat_xyzw_to_yaw, yaw_to_quat_xyzw
from phinav_jax.sim.expert import expert_rollout

MAX_INSTRUCTION_TOKENS = 200  # VLN-CE pads instruction_tokens to 200


def scene_file(name: str) -> str:
    """The `scene_id` of a house: its MJCF path relative to the dataset folder."""
    return f"scenes/{name}.xml"


def write_scene(root: Path, house: House, budget: GeomBudget, camera: CameraConfig) -> None:
    base = root / house.scene_id[: -len(".xml")]
    atomic_write_bytes(f"{base}.xml", to_mjcf(house, budget, camera).encode())
    atomic_write_bytes(f"{base}.json", dumps_metadata(house).encode())
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, occupied=house.grid.occupied, navigable=house.grid.navigable,
                        room_index=house.grid.room_index)
    atomic_write_bytes(f"{base}.npz", buf.getvalue())


# the houses each split's paths lie in: val_seen's are the train houses (R2R's layout)
SPLIT_HOUSES = {"train": "train", "val_seen": "train", "val_unseen": "unseen", "test": "test"}


def _test_houses(scene_seq: np.random.SeedSequence, preset: Preset, budget: GeomBudget,
                 grid_shape: tuple[int, ...]) -> list[House]:
    """The test split's houses (issue 42): the next seeds of the scene stream after the train and
    unseen ones (which stay what they were), each kept only if it fits the geom budget and grid
    of those houses, so that their scene files stay byte-identical. Named test_000, ..."""
    first = preset.train_scenes + preset.unseen_scenes
    want = preset.test_scenes
    out: list[House] = []
    tries = 0
    while len(out) < want:
        tries += 1
        if tries > 50 * want + 50:
            raise RuntimeError(f"preset {preset.name}: only {len(out)} of {want} test houses "
                               f"fit the budget {budget} of the other houses in {tries} draws")
        seed = int(scene_seq.generate_state(first + tries)[-1])
        house = generate_house(scene_file(f"test_{len(out):03d}"), seed, preset.house)
        need = GeomBudget.fitting([house]).counts()
        if all(a <= b for a, b in zip(need, budget.counts())) and all(
                a <= b for a, b in zip(house.grid.navigable.shape, grid_shape)):
            out.append(house)
    return out


def _sample_paths(house: House, n: int, preset: Preset, rng: np.random.Generator):
    """n (start_xy, goal_xy, yaw) with geodesic length in the preset's range."""
    grid = house.grid
    comp = largest_component(grid.navigable)
    cells = np.argwhere(comp)
    graph = geodesic.visibility_field(grid.navigable, grid.resolution)  # the env's geodesic
    lo, hi = preset.path_length
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 50 * n + 100:
            raise RuntimeError(f"{house.scene_id}: cannot sample paths of {lo}-{hi} m")
        s = cells[rng.integers(len(cells))]
        field = graph.fields(s[None])[0]
        target = float(np.clip(rng.normal(preset.path_mean, preset.path_std), lo, hi))
        in_range = comp & (field >= lo) & (field <= hi)
        cand = np.argwhere(in_range & (np.abs(field - target) < 0.5))
        if len(cand) == 0:
            cand = np.argwhere(in_range)
            if len(cand) == 0:
                continue
        g = cand[rng.integers(len(cand))]
        # The yaw the env uses is the one the file stores (a rounded quaternion), exactly.
        quat = [round(v, 6) for v in yaw_to_quat_xyzw(float(rng.uniform(-math.pi, math.pi)))]
        out.append((grid.cell_to_world(s), grid.cell_to_world(g), quat))
    return out


def _corners(positions: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Sparse reference path: the start, each place where the agent turned, and the end."""
    keep = [0]
    for t in range(1, len(actions)):
        if actions[t] != FORWARD and actions[t - 1] == FORWARD:
            keep.append(t)
    keep.append(len(positions) - 1)
    pts = positions[sorted(set(keep))]
    return pts


def build_dataset(
    preset: Preset,
    out_dir: str | os.PathLike,
    style: str = "r2r",
    seed: int = 0,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Writes the dataset of `preset` into `out_dir` and returns its statistics.

    Nothing the builder did not make is removed: the dataset is built in a hidden sibling folder
    and renamed into place. `out_dir` may be absent or an empty folder; an existing dataset (a
    folder with `dataset.json`) is replaced only with `overwrite`, and any other existing path
    is refused, `overwrite` or not.

    Args:
      preset: the sizes (houses, episodes, path lengths).
      out_dir: the dataset folder to write.
      style: instruction style, "r2r" or "rxr".
      seed: seed of houses, paths and instructions.
      overwrite: replace a dataset already in `out_dir`.
      log: progress lines.

    Returns:
      The statistics written to `out_dir/dataset.json`.

    Raises:
      FileExistsError: `out_dir` exists and is not an empty folder or (with `overwrite`) a
        dataset.
    """
    out_dir = Path(out_dir)
    replace_old = False
    if out_dir.exists() or out_dir.is_symlink():
        is_dataset = out_dir.is_dir() and (out_dir / "dataset.json").is_file()
        if out_dir.is_dir() and not is_dataset and not any(out_dir.iterdir()):
            pass  # an empty folder: nothing in it to lose
        elif not is_dataset:
            raise FileExistsError(
                f"{out_dir} exists and is not a dataset (no dataset.json); the builder writes "
                "only into a new or empty folder: pick another --out_dir/--data_dir")
        elif not overwrite:
            raise FileExistsError(f"{out_dir} already holds a dataset; pass --overwrite "
                                  "(overwrite=True) to replace it, or pick a new folder")
        else:
            replace_old = True
    if style not in ("r2r", "rxr"):
        raise ValueError(f"unknown instruction style {style!r}; expected 'r2r' or 'rxr'")
    tmp = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    old = out_dir.parent / f".{out_dir.name}.replaced-{os.getpid()}"
    if tmp.exists():  # a leftover of this builder (its own name pattern)
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        stats = _build_into(tmp, preset, style, seed, log)
        if replace_old:  # set the old dataset aside first: a failed rename loses nothing
            os.replace(out_dir, old)
        try:
            os.replace(tmp, out_dir)  # onto an absent path or an empty folder
        except OSError:
            if replace_old:
                os.replace(old, out_dir)
            raise
        if replace_old:
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return stats


def _build_into(root: Path, preset: Preset, style: str, seed: int, log) -> dict:
    ss = np.random.SeedSequence([seed, 0x5EED])
    scene_seq, path_seq, text_seq = ss.spawn(3)
    scene_seeds = scene_seq.generate_state(preset.train_scenes + preset.unseen_scenes)
    houses = {"train": [], "unseen": [], "test": []}
    for k, s in enumerate(scene_seeds):
        group = "train" if k < preset.train_scenes else "unseen"
        idx = k if group == "train" else k - preset.train_scenes
        houses[group].append(generate_house(scene_file(f"{group}_{idx:03d}"), int(s), preset.house))
    all_houses = houses["train"] + houses["unseen"]
    budget = GeomBudget.fitting(all_houses)
    grid_shape = tuple(int(v) for v in np.max([h.grid.navigable.shape for h in all_houses], axis=0))
    houses["test"] = _test_houses(scene_seq, preset, budget, grid_shape) if "test" in SPLITS else []
    all_houses = all_houses + houses["test"]
    camera = CameraConfig()
    for h in all_houses:
        write_scene(root, h, budget, camera)
    log(f"scenes: {len(houses['train'])} train, {len(houses['unseen'])} unseen, "
        f"{len(houses['test'])} test; budget {budget}")

    env = NavEnv(budget, EnvConfig(render=False, grid_resolution=preset.house.grid_resolution),
                 agent_radius=preset.house.agent_radius)
    path_rngs = {s: np.random.default_rng(q) for s, q in zip(SPLITS, path_seq.spawn(len(SPLITS)))}
    text_rng = np.random.default_rng(text_seq)
    split_records: dict[str, list] = {}
    for split in SPLITS:
        group = houses[SPLIT_HOUSES[split]]
        n_paths = math.ceil(preset.episodes[split] / preset.instructions_per_path)
        per_scene = [n_paths // len(group) + (i < n_paths % len(group)) for i in range(len(group))]
        records = []
        for house, n in zip(group, per_scene):
            records += _expert_paths(env, house, n, preset, path_rngs[split], grid_shape)
        split_records[split] = records
        log(f"{split}: {len(records)} paths")

    # INSTRUCTIONS: three per path from the annotator, in the path's own order.
    texts: dict[str, list[list[str]]] = {}
    for split in SPLITS:
        texts[split] = [
            annotator.annotate(r["facts"], text_rng, style=style, num=preset.instructions_per_path)
            for r in split_records[split]
        ]
    vocab = Vocab.build([t for ts in texts["train"] for t in ts])

    stats = {"preset": preset.name, "style": style, "seed": seed, "format_version": FORMAT_VERSION,
             "budget": budget.__dict__, "grid_shape": list(grid_shape),
             "grid_resolution": preset.house.grid_resolution,
             "agent_radius": preset.house.agent_radius,
             "camera": camera.__dict__,
             "intrinsics": {"fx": camera.focal_px, "fy": camera.focal_px, "cx": camera.width / 2,
                            "cy": camera.height / 2, "vfov_deg": camera.vfov_deg},
             "splits": {}}
    for split in SPLITS:
        episodes, gt = [], {}
        eid = 0
        for tid, (rec, ins) in enumerate(zip(split_records[split], texts[split]), start=1):
            for text in ins:
                if eid >= preset.episodes[split]:
                    break
                eid += 1
                episodes.append(_episode_json(eid, tid, rec, text, vocab))
                gt[str(eid)] = rec["gt"]
        write_split(root, split, episodes, vocab, gt)
        lengths = np.array([e["info"]["geodesic_distance"] for e in episodes])
        words = np.array([len(tokenize(e["instruction"]["instruction_text"])) for e in episodes])
        stats["splits"][split] = {
            "episodes": len(episodes),
            "paths": len({e["trajectory_id"] for e in episodes}),
            "scenes": len({e["scene_id"] for e in episodes}),
            "path_length_mean": round(float(lengths.mean()), 3),
            "path_length_std": round(float(lengths.std()), 3),
            "path_length_min": round(float(lengths.min()), 3),
            "path_length_max": round(float(lengths.max()), 3),
            "instruction_words_mean": round(float(words.mean()), 2),
            "instruction_words_std": round(float(words.std()), 2),
        }
    stats["vocab_size"] = len(vocab)
    atomic_write_bytes(root / "dataset.json", dumps_json(stats))
    return stats


def write_split(root: Path, split: str, episodes: list[dict], vocab: Vocab,
                gt: dict[str, dict]) -> None:
    """Writes a split in VLN-CE's layout: `root/{split}/{split}_gt.json.gz`, then
    `root/{split}/{split}.json.gz` (the episodes last: a split exists once they do).

    Args:
      root: the dataset folder.
      split: the split's name.
      episodes: R2R-CE episode objects.
      vocab: the vocabulary stored as `instruction_vocab`.
      gt: `{episode_id: {actions, forward_steps, locations}}`.
    """
    write_json_gz(root / split / f"{split}_gt.json.gz", gt)
    write_json_gz(root / split / f"{split}.json.gz",
                  {"episodes": episodes, "instruction_vocab": vocab.to_json()})


def format_stats(stats: dict) -> str:
    """The statistics table the builder prints."""
    lines = [f"dataset preset={stats['preset']} style={stats['style']} seed={stats['seed']} "
             f"vocab={stats['vocab_size']} words"]
    lines.append(f"{'split':<11} {'episodes':>8} {'paths':>6} {'scenes':>6} "
                 f"{'path m (mean±std, min-max)':>28} {'words (mean±std)':>17}")
    for split, s in stats["splits"].items():
        lines.append(
            f"{split:<11} {s['episodes']:>8} {s['paths']:>6} {s['scenes']:>6} "
            f"{s['path_length_mean']:>9.2f} ± {s['path_length_std']:<5.2f} "
            f"{s['path_length_min']:>5.2f}-{s['path_length_max']:<6.2f} "
            f"{s['instruction_words_mean']:>8.1f} ± {s['instruction_words_std']:<5.1f}"
        )
    return "\n".join(lines)


def _expert_paths(env: NavEnv, house: House, n: int, preset: Preset, rng, grid_shape):
    """Samples n paths in `house` and records the expert's ground truth; failures are resampled."""
    scene = batch.scene_from_house(house, env.budget, grid_shape)
    out = []
    while len(out) < n:
        need = n - len(out)
        paths = _sample_paths(house, need, preset, rng)
        # unfilled, as when the datasets were first built: the same seed gives the same paths
        fields = batch.goal_fields(house, np.array([p[1] for p in paths]), grid_shape,
                                   fill=False)
        eps = batch.stack([batch.make_episode(scene, s, quat_xyzw_to_yaw(q), g, f)
                           for (s, g, q), f in zip(paths, fields)])
        roll = expert_rollout(env, eps)
        for i, (s, g, quat) in enumerate(paths):
            n_pos = int(roll["path_len"][i])
            final_geo = float(roll["geodesic_to_goal"][i, n_pos - 1])
            if not roll["stop_called"][i] or final_geo > env.config.expert_stop_distance + 0.05:
                continue  # the expert could not finish this one: draw another path
            positions = roll["positions"][i, :n_pos]
            actions = roll["actions"][i, : n_pos - 1]
            locations = drop_repeats(np.round(positions, 4))
            if len(locations) != int(np.sum(actions == FORWARD)) + 1:
                continue  # a FORWARD that did not move: the gt could not be expanded per action
            yaws = roll["yaws"][i, :n_pos]
            start_geo = float(roll["geodesic_to_goal"][i, 0])
            facts = path_facts.describe_path(house, positions, yaws, actions.tolist())
            out.append({
                "scene_id": house.scene_id,
                "start": [round(float(s[0]), 4), round(float(s[1]), 4), 0.0],
                "rotation": quat,
                "goal": [round(float(g[0]), 4), round(float(g[1]), 4), 0.0],
                "geodesic": round(start_geo, 4),
                "reference": drop_repeats(np.round(_corners(positions, actions), 4)),
                "facts": facts,
                "gt": {
                    "actions": [int(a) for a in actions],
                    "forward_steps": int(np.sum(actions == FORWARD)),
                    "locations": locations,  # R2R-CE's: each place once, turns add none
                },
            })
    return out


def _episode_json(eid: int, tid: int, rec: dict, text: str, vocab: Vocab) -> dict:
    return {
        "episode_id": eid,
        "trajectory_id": tid,
        "scene_id": rec["scene_id"],
        "start_position": rec["start"],
        "start_rotation": rec["rotation"],
        "goals": [{"position": rec["goal"], "radius": 3.0}],
        "instruction": {
            "instruction_text": text,
            "instruction_tokens": vocab.encode(text, MAX_INSTRUCTION_TOKENS),
        },
        "reference_path": rec["reference"],
        "info": {"geodesic_distance": rec["geodesic"]},
    }


# Personas of the augmentation pairs: a narrower, more formulaic mix than the training set's
# six (EnvDrop's speaker writes shorter, more regular text than people do).
AUG_STYLES = ("terse", "directional", "precise")


def build_augmentation(
    data_dir: str | os.PathLike,
    paths_per_train_path: float = 2.0,
    seed: int = 1,
    styles: tuple[str, ...] = AUG_STYLES,
    overwrite: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Adds `train_aug` (the "-Aug" pairs) to a built dataset: new paths in the train houses,
    one instruction each from the annotator with its own seed and persona mix, encoded with the
    train vocabulary (unknown words become UNK). Writes `train_aug/train_aug.json.gz`,
    `train_aug/train_aug_gt.json.gz` and `train_aug_stats.json`; returns the statistics. A
    dataset of an older format version is refused (convert it first).
    """
    from phinav_jax.data.dataset import load_house, require_current

    root = Path(data_dir)
    manifest = require_current(root, f"adding {AUG_SPLIT}")
    out = episodes_file(root, AUG_SPLIT)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists; pass overwrite=True (--overwrite) to replace it")
    episodes, vocab_json = read_episodes(root, "train")
    vocab = Vocab.from_json(vocab_json)
    scene_ids = sorted({ep["scene_id"] for ep in episodes})
    n_train_paths = len({ep["trajectory_id"] for ep in episodes})
    n_paths = max(1, round(paths_per_train_path * n_train_paths))
    try:
        preset = get_preset(manifest.preset)
    except ValueError as e:
        raise DatasetError(f"{root / 'dataset.json'}: field 'preset': {e}") from e
    houses = [load_house(root, sid, f"{episodes_file(root, 'train')}: ") for sid in scene_ids]
    env = NavEnv(manifest.budget, EnvConfig(render=False, grid_resolution=manifest.grid_resolution),
                 agent_radius=manifest.agent_radius)
    path_seq, text_seq = np.random.SeedSequence([seed, 0xA06]).spawn(2)
    path_rng, text_rng = np.random.default_rng(path_seq), np.random.default_rng(text_seq)
    per_house = [n_paths // len(houses) + (i < n_paths % len(houses)) for i in range(len(houses))]
    records = []
    for house, n in zip(houses, per_house):
        records += _expert_paths(env, house, n, preset, path_rng, manifest.grid_shape)
    eps, gt = [], {}
    unknown = 0
    for eid, rec in enumerate(records, start=1):
        (text,) = annotator.annotate(rec["facts"], text_rng, style=manifest.style, num=1,
                                     styles=styles)
        ep = _episode_json(eid, eid, rec, text, vocab)
        unknown += sum(t == Vocab.UNK for t in ep["instruction"]["instruction_tokens"])
        eps.append(ep)
        gt[str(eid)] = rec["gt"]
    write_split(root, AUG_SPLIT, eps, vocab, gt)
    lengths = np.array([e["info"]["geodesic_distance"] for e in eps])
    words = np.array([len(tokenize(e["instruction"]["instruction_text"])) for e in eps])
    stats = {"split": AUG_SPLIT, "seed": seed, "styles": list(styles), "episodes": len(eps),
             "scenes": len(houses), "path_length_mean": round(float(lengths.mean()), 3),
             "instruction_words_mean": round(float(words.mean()), 2),
             "unknown_tokens": int(unknown)}
    atomic_write_bytes(root / f"{AUG_SPLIT}_stats.json", dumps_json(stats))
    log(f"{AUG_SPLIT}: {len(eps)} episodes in {len(houses)} train scenes, styles {styles}, "
        f"{words.mean():.1f} words, {unknown} unknown tokens")
    return stats
