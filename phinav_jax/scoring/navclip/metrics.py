"""NavCLIP's retrieval metrics on a (held-out) split, each beside its chance level."""

from __future__ import annotations

import numpy as np

from phinav_jax.scoring.navclip.data import FramePhraseData
from phinav_jax.scoring.navclip.model import NavCLIPConfig, Params, embed_frames_np, embed_text_np


def retrieval_metrics(params: Params, config: NavCLIPConfig, data: FramePhraseData,
                      num_candidates: int | None = None, seed: int = 0) -> dict[str, float]:
    """Retrieval on a (held-out) split, with the chance level of each number.

    frame -> landmark: each frame with some category in view ranks the category phrases;
    `frame_landmark_top1` is the fraction whose best is in view; `..._chance` is a random
    ranking's (the mean fraction of categories in view), `..._prior` the best constant answer's
    (the frequency of the category most often in view, measured on this split itself).
    `frame_phrase_top1` is the same over every phrase, colour-category ones included.

    trajectory <-> instruction: the paths are split at random into groups of `num_candidates`
    (all in one group if None); in each group every instruction ranks the group's paths by the
    cosine of its embedding and the path's mean frame embedding (`instr_to_traj_r1`), and every
    path ranks the group's instructions (`traj_to_instr_r1`: the best is one of its own).
    """
    ph = data.phrases
    frames = embed_frames_np(params, config, data.rgb)  # [F, D]
    texts = embed_text_np(params, config, ph.tokens)  # [P, D]
    out: dict[str, float] = {"frames": float(data.num_frames), "paths": float(data.num_paths),
                             "instructions": float(len(data.episode_path)),
                             "categories": float(ph.num_categories), "phrases": float(len(ph))}
    c = ph.num_categories
    vis_cat = data.visible[:, :c]  # [F, C]
    rows = vis_cat.any(1)
    sim = frames[rows] @ texts[:c].T  # [F', C]
    best = np.argmax(sim, 1)
    out["frame_landmark_frames"] = float(rows.sum())
    out["frame_landmark_top1"] = float(np.mean(vis_cat[rows][np.arange(len(best)), best]))
    out["frame_landmark_chance"] = float(np.mean(vis_cat[rows].sum(1) / c))
    out["frame_landmark_prior"] = float(vis_cat[rows].mean(0).max())
    rows_all = data.visible.any(1)
    sim_all = frames[rows_all] @ texts.T  # [F'', P]
    best_all = np.argmax(sim_all, 1)
    out["frame_phrase_top1"] = float(np.mean(data.visible[rows_all][np.arange(len(best_all)),
                                                                     best_all]))
    out["frame_phrase_chance"] = float(np.mean(data.visible[rows_all].sum(1) / len(ph)))
    out["frame_phrase_prior"] = float(data.visible[rows_all].mean(0).max())

    path_emb = np.stack([frames[s: s + n].mean(0) for s, n in zip(data.path_start,
                                                                  data.path_len)])
    path_emb /= np.maximum(np.linalg.norm(path_emb, axis=1, keepdims=True), 1e-12)  # [K, D]
    instr_emb = embed_text_np(params, config, data.instruction_tokens)  # [N, D]
    k = data.num_paths
    size = k if not num_candidates else min(int(num_candidates), k)
    order = np.random.default_rng(seed).permutation(k)
    groups = [order[s: s + size] for s in range(0, k, size)]
    if len(groups) > 1 and len(groups[-1]) < size:  # no group smaller than asked for
        groups[-2] = np.concatenate([groups[-2], groups[-1]])
        groups = groups[:-1]
    i2t, i2t_chance, t2i, t2i_chance = [], [], [], []
    for g in groups:
        eps = np.nonzero(np.isin(data.episode_path, g))[0]
        s = instr_emb[eps] @ path_emb[g].T  # [n_eps, |g|]
        i2t += list(g[np.argmax(s, 1)] == data.episode_path[eps])
        i2t_chance += [1.0 / len(g)] * len(eps)
        own = data.episode_path[eps][None, :] == g[:, None]  # [|g|, n_eps]
        t2i += list(own[np.arange(len(g)), np.argmax(s.T, 1)])
        t2i_chance += list(own.sum(1) / len(eps))
    out["candidates"] = float(np.mean([len(g) for g in groups]))
    out["instr_to_traj_r1"] = float(np.mean(i2t))
    out["instr_to_traj_chance"] = float(np.mean(i2t_chance))
    out["traj_to_instr_r1"] = float(np.mean(t2i))
    out["traj_to_instr_chance"] = float(np.mean(t2i_chance))
    return out
