"""Does TIAW (Eqs. 2-5) separate faithful instructions from unfaithful ones? (paper Table 4)

On the ground-truth paths of a split, scores several instruction sources with a trained navclip
and prints lambda, S_coarse and S_fine per source for both TIAW modes:
  reference       the dataset's own instruction for the path (the "expert" of Table 4)
  narrator h=0    the narrator in context (example from train), faithful
  narrator h=0.5  the same with half of the landmark mentions swapped for unseen categories
  zero-shot       the narrator without an example (the other instruction style)
  template        the narrator's fixed template
  mismatched      the reference instruction of another path (a negative control)
with AUROCs: narrator h=0 against h=0.5 (all of its texts, and only those in which a landmark was
swapped), reference against mismatched and against zero-shot; and the paired rate at which the
faithful text outscores its corrupted twin on the same path.

The frames of the paths are rendered and embedded once (f of Eq. 2), then every source's texts
are embedded (g) and scored against them; `--landmark_workers` parses the texts' landmarks in
that many processes.

  python -m experiments.train_navclip --data_dir=data/small --out=runs/navclip
  python -m experiments.tiaw_analysis --data_dir=data/small --navclip_dir=runs/navclip
"""

from __future__ import annotations

import sys
import time

import jax
import numpy as np
from absl import app, flags

from phinav_jax.data.dataset import load_split
from phinav_jax.data.poses import path_poses
from phinav_jax.data.r2r_format import DatasetError, write_report
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.scoring import navclip
from phinav_jax.scoring.landmarks import LandmarkExtractor
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.speakers.narrator import NarratorConfig, narrate_trajectory
from phinav_jax.scoring.scorers import encode_landmarks, make_path_embedder, make_text_scorer

_DATA = flags.DEFINE_string("data_dir", "data/small", "Dataset folder.")
_CLIP = flags.DEFINE_string("navclip_dir", "runs/navclip", "A trained navclip.")
_SPLIT = flags.DEFINE_string("split", "val_unseen", "Split whose paths are scored.")
_NUM = flags.DEFINE_integer("num", 0, "Episodes to score (0: all).")
_WIDTH = flags.DEFINE_integer("width", 32, "Frame width (and height) rendered for navclip.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the narrator and the examples.")
_WORKERS = flags.DEFINE_integer("landmark_workers", 0, "spaCy's processes (0: this one).")
_OUT = flags.DEFINE_string("out", None, "JSON file for the figures (default: navclip_dir/"
                           "tiaw_analysis_<split>.json).")

MAX_LANDMARKS, LANDMARK_TOKENS = 8, 6


def auroc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(a positive scores above a negative), ties counted half (Mann-Whitney U / n1 n2)."""
    pos, neg = np.asarray(pos)[:, None], np.asarray(neg)[None, :]
    return float(np.mean((pos > neg) + 0.5 * (pos == neg)))


def main(argv):
    del argv
    t0 = time.time()
    try:
        split = load_split(_DATA.value, _SPLIT.value)
        train = load_split(_DATA.value, "train")
        params, config = navclip.load(_CLIP.value)
    except (DatasetError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    m = split.manifest
    env = NavEnv(m.budget, EnvConfig(camera=CameraConfig(_WIDTH.value, _WIDTH.value),
                                     semantic=False), agent_radius=m.agent_radius)
    n = len(split) if _NUM.value <= 0 else min(_NUM.value, len(split))
    rng = np.random.default_rng(_SEED.value)
    poses = [path_poses(split, i) for i in range(n)]
    actions = [np.asarray(split.gt[str(split.episodes[i]["episode_id"])]["actions"] + [0])
               for i in range(n)]
    t_max = max(len(p) for p in poses)
    pose = np.stack([np.concatenate([p, np.repeat(p[-1:], t_max - len(p), 0)]) for p in poses])
    mask = np.arange(t_max)[None] < np.array([len(p) for p in poses])[:, None]
    houses = split.houses
    examples = [train.episodes[int(j)]["instruction"]["instruction_text"]
                for j in rng.integers(len(train), size=n)]

    def narrator(cfg: NarratorConfig) -> list[str]:
        # One generator per path, the same for every narrator source: h = 0 and h = 0.5 word a
        # path alike and differ only in the landmarks swapped (narrator.narrate).
        return [narrate_trajectory(houses[int(split.scene_index[i])], poses[i], actions[i],
                                   len(poses[i]), np.random.default_rng([_SEED.value, i]), cfg,
                                   examples[i]) for i in range(n)]

    refs = [split.episodes[i]["instruction"]["instruction_text"] for i in range(n)]
    shift = rng.permutation(n)
    # Another path's instruction: a derangement over trajectories (never the same path).
    traj_id = np.array([split.episodes[i]["trajectory_id"] for i in range(n)])
    for _ in range(100):
        if not np.any(traj_id[shift] == traj_id):
            break
        shift = rng.permutation(n)
    sources = {
        "reference": refs,
        "narrator h=0": narrator(NarratorConfig(style=m.style)),
        "narrator h=0.5": narrator(NarratorConfig(style=m.style, hallucination_rate=0.5)),
        # The same swaps, reworded with one more where they left the text faithful (narrate).
        "narrator h=0.5 >=1": narrator(NarratorConfig(style=m.style, hallucination_rate=0.5,
                                                      min_hallucinations=1)),
        "zero-shot": narrator(NarratorConfig(mode="zero_shot", style=m.style)),
        "template": narrator(NarratorConfig(mode="template", style=m.style)),
        "mismatched": [refs[j] for j in shift],
    }
    extractor = LandmarkExtractor(workers=_WORKERS.value)
    scenes = jax.tree.map(lambda x: x[split.scene_index[:n]], split.scenes)
    frame_emb, mask = make_path_embedder(env, navclip, config, 16)(params, scenes, pose,
                                                                   mask)  # [n, T, D], [n, T]
    score = make_text_scorer(navclip, config, 64)
    vocab = split.vocab
    width = split.instruction_tokens.shape[1]
    results: dict = {}
    for mode in ("tiaw_landmark", "tiaw"):
        results[mode] = {}
        for name, texts in sources.items():
            tokens = np.array([vocab.encode(t, width) for t in texts], np.int32)
            marks, mark_mask = encode_landmarks(vocab, extractor.batch(texts, mode),
                                                MAX_LANDMARKS, LANDMARK_TOKENS)
            scores = jax.tree.map(np.asarray, score(params, frame_emb, mask, tokens, marks,
                                                    mark_mask))  # TIAWScores, [n] each
            # "lambda": TIAW as computed, the score Table 4 ranks; "lam": Eq. 7's weight of the
            # pair in training (`tiaw.batched_tiaw`: non-finite -> 0, clipped at 0).
            results[mode][name] = {"lambda": scores.tiaw.tolist(), "lam": scores.lam.tolist(),
                                   "coarse": scores.coarse.tolist(),
                                   "fine": scores.fine.tolist(),
                                   "landmarks": mark_mask.sum(1).tolist()}
    summary = {}
    print(f"TIAW on {n} {_SPLIT.value} paths of {_DATA.value} (navclip {_CLIP.value})")
    for mode, per in results.items():
        print(f"\n{mode}:  {'source':<19} {'lambda':>8} {'coarse':>8} {'fine':>8} {'|M|':>6}")
        summary[mode] = {}
        for name, r in per.items():
            row = {k: float(np.mean(r[k])) for k in ("lambda", "coarse", "fine", "landmarks")}
            summary[mode][name] = row
            print(f"{'':<{len(mode) + 3}}{name:<19} {row['lambda']:>8.4f} {row['coarse']:>8.4f} "
                  f"{row['fine']:>8.4f} {row['landmarks']:>6.2f}")
        a_h = auroc(per["narrator h=0"]["lambda"], per["narrator h=0.5"]["lambda"])
        a_m = auroc(per["reference"]["lambda"], per["mismatched"]["lambda"])
        a_z = auroc(per["reference"]["lambda"], per["zero-shot"]["lambda"])
        h0 = np.asarray(per["narrator h=0"]["lambda"])
        h5 = np.asarray(per["narrator h=0.5"]["lambda"])
        changed = np.array([a != b for a, b in zip(sources["narrator h=0"],
                                                   sources["narrator h=0.5"])])
        # Paired: on the same path, does the faithful text outscore its corrupted twin? (over
        # the paths where the corruption changed the text; ties count a half)
        paired = float(np.mean((h0 > h5)[changed]) + 0.5 * np.mean((h0 == h5)[changed]))
        # h = 0.5 swaps each mention with probability 0.5, so a path with one or two mentions
        # often keeps its faithful text: those "hallucinated" texts are faithful ones. Against
        # the h = 0.5 texts that do hold a swapped landmark, the comparison is the one asked.
        a_c = auroc(h0, h5[changed])
        # With min_hallucinations=1 every text that names a landmark holds a swapped one.
        a_1 = auroc(h0, per["narrator h=0.5 >=1"]["lambda"])
        changed_1 = int(sum(a != b for a, b in zip(sources["narrator h=0"],
                                                   sources["narrator h=0.5 >=1"])))
        summary[mode]["auroc"] = {"h0_vs_h0.5": a_h, "h0_vs_h0.5_swapped": a_c,
                                  "h0_vs_h0.5_at_least_one": a_1,
                                  "reference_vs_mismatched": a_m, "reference_vs_zero_shot": a_z}
        summary[mode]["paths_changed_by_h0.5_at_least_one"] = changed_1
        summary[mode]["paired_h0_over_h0.5"] = paired
        summary[mode]["paths_changed_by_h0.5"] = int(changed.sum())
        print(f"{'':<{len(mode) + 3}}AUROC narrator h=0 vs h=0.5: {a_h:.3f}; reference vs "
              f"mismatched: {a_m:.3f}; reference vs zero-shot: {a_z:.3f}")
        print(f"{'':<{len(mode) + 3}}AUROC narrator h=0 vs the {int(changed.sum())} h=0.5 texts "
              f"with a swapped landmark: {a_c:.3f}")
        print(f"{'':<{len(mode) + 3}}AUROC narrator h=0 vs h=0.5 with at least one swap "
              f"({changed_1} of {n} texts changed): {a_1:.3f}")
        print(f"{'':<{len(mode) + 3}}paired, same path: h=0 above h=0.5 on {paired:.3f} of the "
              f"{int(changed.sum())} paths whose text h=0.5 changed")
    out = _OUT.value or f"{_CLIP.value}/tiaw_analysis_{_SPLIT.value}.json"
    record = {"data_dir": _DATA.value, "split": _SPLIT.value, "episodes": n, "seed": _SEED.value,
              "navclip_dir": _CLIP.value, "width": _WIDTH.value, "summary": summary,
              "examples": {k: v[:3] for k, v in sources.items()}, "per_episode": results}
    write_report(out, record)
    print(f"\nwrote {out} in {time.time() - t0:.1f} s")


if __name__ == "__main__":
    app.run(main)
