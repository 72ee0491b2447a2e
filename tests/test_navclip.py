"""NavCLIP, the dual encoder of TIAW, on the tiny dataset: embedding shapes and norms, padding
invariance, the multi-positive InfoNCE on a hand example, learning over 40 steps, save/load and
its errors, and the landmark phrases in view against the semantic pixels.

One dataset, one set of rendered frames and one trained model serve the module (every jit
compile costs seconds on a CPU).
"""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from phinav_jax.data.dataset import load_split
from phinav_jax.data.poses import path_poses
from phinav_jax.data.presets import get_preset
from phinav_jax.scenes.catalogue import SEMANTIC_ID
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.scoring import navclip
from phinav_jax.sim.env import FORWARD, EnvConfig, NavEnv
from tests.conftest import build_tiny

SIZE = 16
TRAIN = navclip.TrainConfig(steps=40, batch_size=32, paths_per_batch=6, frames_per_path=4,
                            lr=3e-3, warmup=5)


@dataclasses.dataclass
class Kit:
    split: object  # SplitData, train
    env: NavEnv
    data: navclip.FramePhraseData
    config: navclip.NavCLIPConfig
    params0: dict  # at init
    params: dict  # after TRAIN.steps steps
    fixed_loss: tuple[float, float]  # loss of one fixed batch before and after training


@pytest.fixture(scope="module")
def kit(tmp_path_factory) -> Kit:
    root = tmp_path_factory.mktemp("navclip") / "tiny"
    build_tiny(root)
    split = load_split(root, "train")
    m = split.manifest
    env = NavEnv(m.budget, EnvConfig(camera=CameraConfig(SIZE, SIZE), semantic=True),
                 agent_radius=m.agent_radius)
    data = navclip.frame_phrase_data(split, env, split.vocab, every=1, chunk=64)
    config = navclip.NavCLIPConfig.tiny(len(split.vocab))
    params0 = navclip.init(config, jax.random.key(0), (SIZE, SIZE))
    fixed = navclip.sample_batch(data, np.random.default_rng(123), TRAIN)
    before = float(navclip.loss(params0, config, fixed)[0])
    params, _ = navclip.fit(data, config, TRAIN, seed=0, params=params0, log=lambda s: None)
    after = float(navclip.loss(params, config, fixed)[0])
    return Kit(split, env, data, config, params0, params, (before, after))


def test_embeddings_have_the_leading_axes_and_unit_norm(kit):
    c = kit.config
    rgb = kit.data.rgb[:6].reshape(2, 3, SIZE, SIZE, 3)
    f = navclip.embed_frames(kit.params, c, rgb)
    assert f.shape == (2, 3, c.embed_dim)
    np.testing.assert_allclose(np.linalg.norm(f, axis=-1), 1.0, atol=1e-5)
    tokens = np.stack([kit.data.phrases.tokens[:3], kit.data.phrases.tokens[3:6]])  # [2, 3, Lp]
    t = navclip.embed_text(kit.params, c, tokens)
    assert t.shape == (2, 3, c.embed_dim)
    np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1.0, atol=1e-5)
    one = navclip.embed_text(kit.params, c, kit.data.instruction_tokens[0])  # [L] -> [D]
    assert one.shape == (c.embed_dim,)
    np.testing.assert_allclose(one, navclip.embed_text(kit.params, c,
                                                       kit.data.instruction_tokens[:1])[0],
                               atol=1e-6)
    # the encoders are not constant
    assert float(jnp.min(f[0, 0] @ f.reshape(-1, c.embed_dim)[1:].T)) < 0.999
    assert float(t[0, 0] @ t[0, 1]) < 0.999


def test_embed_text_ignores_padding(kit):
    c, p = kit.config, kit.params
    tokens = kit.data.instruction_tokens[:4]  # [4, L], PAD at the end
    base = navclip.embed_text(p, c, tokens)
    longer = np.concatenate([tokens, np.zeros((4, 7), np.int32)], 1)
    np.testing.assert_allclose(navclip.embed_text(p, c, longer), base, atol=1e-5)
    # PAD anywhere (here in front) is ignored too
    shifted = np.concatenate([np.zeros((4, 3), np.int32), tokens], 1)
    np.testing.assert_allclose(navclip.embed_text(p, c, shifted), base, atol=1e-5)
    # ...but the words are not
    changed = tokens.copy()
    changed[:, 0] = np.where(changed[:, 0] == 5, 6, 5)
    assert np.abs(np.asarray(navclip.embed_text(p, c, changed)) - np.asarray(base)).max() > 1e-3


def test_multi_positive_mask_and_loss_on_a_hand_example():
    visible = np.array([[1, 0, 1, 0],
                        [0, 1, 1, 0],
                        [1, 0, 1, 1]], bool)  # 3 frames x 4 phrases
    phrase_id = np.array([0, 1, 2])  # frame i's own phrase, in view there
    pos = np.asarray(navclip.multi_positive_mask(visible, phrase_id))
    # pos[i, j]: the phrase of frame j is in view in frame i
    np.testing.assert_array_equal(pos, [[1, 0, 1],
                                        [0, 1, 1],
                                        [1, 0, 1]])
    logits = np.array([[2.0, 0.5, 1.5],
                       [0.1, 1.0, 3.0],
                       [0.7, -1.0, 0.2]])
    got = float(navclip.contrastive_loss(jnp.asarray(logits), jnp.asarray(pos)))
    # by hand: a row (frame) keeps its own column and the columns whose phrase it does not show
    rows = [-logits[0, 0] + math.log(math.exp(logits[0, 0]) + math.exp(logits[0, 1])),
            -logits[1, 1] + math.log(math.exp(logits[1, 1]) + math.exp(logits[1, 0])),
            -logits[2, 2] + math.log(math.exp(logits[2, 2]) + math.exp(logits[2, 1]))]
    # a column (phrase) keeps its own row and the rows of frames it is not in view in
    cols = [-logits[0, 0] + math.log(math.exp(logits[0, 0]) + math.exp(logits[1, 0])),
            -logits[1, 1] + math.log(math.exp(logits[1, 1]) + math.exp(logits[0, 1])
                                     + math.exp(logits[2, 1])),
            0.0]  # phrase 2 is in view in all three frames: no negative is left
    assert got == pytest.approx(0.5 * (np.mean(rows) + np.mean(cols)), rel=1e-5)
    # with only the diagonal positive it is CLIP's symmetric cross-entropy
    eye = np.eye(3, dtype=bool)
    clip = 0.5 * (optax.softmax_cross_entropy_with_integer_labels(logits, np.arange(3)).mean()
                  + optax.softmax_cross_entropy_with_integer_labels(logits.T, np.arange(3)).mean())
    assert float(navclip.contrastive_loss(jnp.asarray(logits), eye)) == pytest.approx(
        float(clip), rel=1e-5)


def test_loss_decreases_and_retrieval_is_sane(kit):
    before, after = kit.fixed_loss
    assert np.isfinite(before) and after < 0.7 * before, (before, after)
    m = navclip.retrieval_metrics(kit.params, kit.config, kit.data)
    d = kit.data
    c = d.phrases.num_categories
    vis = d.visible[:, :c][d.visible[:, :c].any(1)]
    assert m["frame_landmark_chance"] == pytest.approx(np.mean(vis.sum(1) / c))
    assert m["frame_landmark_frames"] == len(vis)
    assert m["instr_to_traj_chance"] == pytest.approx(1.0 / d.num_paths)
    assert m["traj_to_instr_chance"] == pytest.approx(1.0 / d.num_paths)  # 3 instructions each
    for k in ("frame_landmark_top1", "frame_phrase_top1", "instr_to_traj_r1", "traj_to_instr_r1"):
        assert 0.0 <= m[k] <= 1.0
    # trained on these frames, it must do better than a random ranking on them
    assert m["frame_landmark_top1"] > 2 * m["frame_landmark_chance"]
    assert m["instr_to_traj_r1"] > 2 * m["instr_to_traj_chance"]
    # groups of 3 candidates: chance 1/3
    g = navclip.retrieval_metrics(kit.params, kit.config, kit.data, num_candidates=3)
    assert g["candidates"] == 3 and g["instr_to_traj_chance"] == pytest.approx(1 / 3)


def test_save_load_round_trip_and_errors(kit, tmp_path):
    c = kit.config
    navclip.save(tmp_path, kit.params, c)
    params, config = navclip.load(tmp_path)
    assert config == c
    jax.tree.map(np.testing.assert_array_equal, params, kit.params)
    tokens = kit.data.phrases.tokens[:5]
    np.testing.assert_allclose(navclip.embed_text(params, config, tokens),
                               navclip.embed_text(kit.params, c, tokens), atol=1e-6)
    cfg_file = tmp_path / navclip.CONFIG_FILE
    good = cfg_file.read_text()
    # another architecture
    cfg_file.write_text(json.dumps(dataclasses.replace(c, embed_dim=c.embed_dim + 1).to_json()))
    with pytest.raises(navclip.NavCLIPFileError, match=r"navclip\.msgpack.*does not match.*shape"):
        navclip.load(tmp_path)
    cfg_file.write_text(json.dumps(dataclasses.replace(c, channels=(8, 16),
                                                       strides=(2, 2)).to_json()))
    with pytest.raises(navclip.NavCLIPFileError,
                       match=r"navclip\.msgpack.*unexpected parameter 'frame_encoder/Conv_2"):
        navclip.load(tmp_path)
    # a malformed config
    cfg_file.write_text(good.replace('"embed_dim"', '"embedding_dim"'))
    with pytest.raises(navclip.NavCLIPFileError, match=r"navclip_config\.json.*embedding_dim"):
        navclip.load(tmp_path)
    cfg_file.write_text("{")
    with pytest.raises(navclip.NavCLIPFileError, match=r"navclip_config\.json"):
        navclip.load(tmp_path)
    cfg_file.write_text(good)
    # a truncated and a missing parameter file
    par_file = tmp_path / navclip.PARAMS_FILE
    par_file.write_bytes(par_file.read_bytes()[:100])
    with pytest.raises(navclip.NavCLIPFileError, match=r"navclip\.msgpack"):
        navclip.load(tmp_path)
    par_file.unlink()
    with pytest.raises(FileNotFoundError, match=r"navclip\.msgpack"):
        navclip.load(tmp_path)


def test_visible_phrases_match_the_semantic_pixels(kit):
    d, split = kit.data, kit.split
    ph = d.phrases
    assert ph.num_categories > 0 and all(split.vocab.encode(t, 4).count(1) == 0 for t in ph.texts)
    # re-render a few frames on their own: the same pixels as the stored ones
    render = jax.jit(kit.env.render_pose)
    some = np.r_[np.nonzero(d.visible.any(1))[0][:3], np.nonzero(~d.visible.any(1))[0][:1]]
    for f in some:
        scene = jax.tree.map(lambda x, s=d.frame_scene[f]: x[s], split.scenes)
        obs = render(scene, jnp.asarray(d.pose[f]))
        np.testing.assert_array_equal(obs["rgb"], d.rgb[f])
        np.testing.assert_array_equal(obs["semantic"], d.semantic[f])
        np.testing.assert_array_equal(obs["instance"], d.instance[f])
    # the phrases in view, counted pixel by pixel
    for f in range(d.num_frames):
        house = split.houses[d.frame_scene[f]]
        objects = {o.index: o for o in house.objects}
        sem, inst = d.semantic[f], d.instance[f]
        expected = []
        for p, text in enumerate(ph.texts):
            if p < ph.num_categories:
                seen = np.sum(sem == SEMANTIC_ID[text]) >= d.min_pixels
            else:
                colour, category = text.split(" ", 1)
                seen = any(np.sum(inst == i) >= d.min_pixels for i, o in objects.items()
                           if o.category == category and o.colour == colour)
            expected.append(seen)
        np.testing.assert_array_equal(d.visible[f], expected, err_msg=f"frame {f}")
    # instance pixels belong to their object's category
    has = d.instance >= 0
    for f in range(d.num_frames):
        objects = {o.index: o for o in split.houses[d.frame_scene[f]].objects}
        for i in np.unique(d.instance[f][has[f]]):
            assert np.all(d.semantic[f][d.instance[f] == i] == SEMANTIC_ID[objects[i].category])
    assert 0 < d.visible.any(1).mean() < 1  # some frames show landmarks, some do not


def test_paths_and_poses(kit):
    d, split = kit.data, kit.split
    assert d.path_start[0] == 0 and np.all(np.diff(d.path_start) == d.path_len[:-1])
    assert d.path_start[-1] + d.path_len[-1] == d.num_frames
    assert np.all(np.bincount(d.episode_path) == 3)  # the tiny preset: 3 instructions per path
    # The headings rebuilt from the turns point along the FORWARD moves: exactly along the
    # unobstructed ones, and never against a slide along a wall.
    along, moves = 0, 0
    for i, ep in enumerate(split.episodes):
        pose = path_poses(split, i)  # [n, 3]
        actions = np.asarray(split.gt[str(ep["episode_id"])]["actions"])
        assert len(pose) == len(actions) + 1
        step = pose[1:, :2] - pose[:-1, :2]  # [n - 1, 2]
        length = np.linalg.norm(step, axis=1)
        heading = np.stack([np.cos(pose[:-1, 2]), np.sin(pose[:-1, 2])], 1)
        moved = (actions == FORWARD) & (length > 1e-3)
        assert np.all(np.sum(step * heading, 1)[moved] > 0.0)
        assert np.all(length[actions != FORWARD] < 1e-3)
        err = np.linalg.norm(step / 0.25 - heading, axis=1)
        along += int(np.sum(moved & (err < 2e-3)))
        moves += int(moved.sum())
    assert moves > 20 and along >= 0.9 * moves, (along, moves)


def test_errors(kit):
    flat = NavEnv(kit.split.manifest.budget, EnvConfig(camera=CameraConfig(SIZE, SIZE),
                                                       semantic=False))
    with pytest.raises(ValueError, match="semantic=True"):
        navclip.frame_phrase_data(kit.split, flat)
    with pytest.raises(ValueError, match="vocab_size"):
        navclip.NavCLIPConfig(vocab_size=1)


def test_extra_houses_are_new_houses_whose_frames_join_the_phrase_pool(kit):
    m = kit.split.manifest
    preset = get_preset("tiny")
    extra = navclip.extra_house_data(kit.split.vocab, preset.house, 2, 6, CameraConfig(SIZE, SIZE),
                                     seed=0, grid_resolution=m.grid_resolution,
                                     agent_radius=m.agent_radius, chunk=16)
    again = navclip.extra_house_data(kit.split.vocab, preset.house, 2, 6,
                                     CameraConfig(SIZE, SIZE), seed=0,
                                     grid_resolution=m.grid_resolution,
                                     agent_radius=m.agent_radius, chunk=16)
    assert extra.num_frames == 12 and extra.num_paths == 0
    np.testing.assert_array_equal(extra.rgb, again.rgb)  # seeded
    assert extra.phrases.texts == kit.data.phrases.texts
    # the semantic pixels decide what is visible, as for the split's own frames
    cats = extra.visible[:, : extra.phrases.num_categories]
    for f in range(extra.num_frames):
        for p in range(extra.phrases.num_categories):
            seen = np.sum(extra.semantic[f] == SEMANTIC_ID[extra.phrases.texts[p]]) >= 12
            assert cats[f, p] == seen
    merged = navclip.merge_frames(kit.data, extra)
    assert merged.num_frames == kit.data.num_frames + 12 and merged.num_paths == kit.data.num_paths
    np.testing.assert_array_equal(merged.rgb[: kit.data.num_frames], kit.data.rgb)
    assert np.all(merged.frame_path[kit.data.num_frames:] == -1)
    assert np.all(merged.frame_scene[kit.data.num_frames:] == -1)
    batch = navclip.sample_batch(merged, np.random.default_rng(0), TRAIN)  # paths still sampled
    assert batch["path_frames"].shape[0] == TRAIN.paths_per_batch
    with pytest.raises(ValueError, match="num_houses"):
        navclip.extra_house_data(kit.split.vocab, preset.house, 0, 6, CameraConfig(SIZE, SIZE))


def test_swap_landmarks_replaces_mentions_with_unseen_categories(kit):
    ph = kit.data.phrases
    vocab = kit.split.vocab
    names = [ph.texts[c] for c in range(ph.num_categories)]
    a, b = names[0], names[1]
    tokens = np.asarray(vocab.encode(f"walk past the {a} and stop at the {b}", 24), np.int32)
    mentions = navclip.category_mentions(tokens, ph)
    assert [c for _, _, c in mentions] == [0, 1]
    seen = np.zeros(ph.num_categories, bool)
    seen[:2] = True  # both mentioned categories are in view: a swap must pick another one
    rng = np.random.default_rng(0)
    for rate in (0.0, 1.0):
        neg, changed = navclip.swap_landmarks(tokens, ph, seen, rng, rate)
        assert changed and neg.shape == tokens.shape
        got = [c for _, _, c in navclip.category_mentions(neg, ph)]
        assert len(got) == 2 and (sum(g >= 2 for g in got) == (2 if rate == 1.0 else 1))
        assert vocab.decode(neg).startswith("walk past the ")  # the rest of the text stays
    plain = np.asarray(vocab.encode("turn left and stop", 24), np.int32)
    same, changed = navclip.swap_landmarks(plain, ph, seen, rng, 1.0)
    assert not changed and np.array_equal(same, plain)
    everything = np.ones(ph.num_categories, bool)  # nothing unseen to swap in
    assert not navclip.swap_landmarks(tokens, ph, everything, rng, 1.0)[1]


def test_hard_negatives_only_add_wrong_columns_to_the_sentence_loss(kit):
    tc = dataclasses.replace(TRAIN, hard_negative_rate=0.5)
    batch = navclip.sample_batch(kit.data, np.random.default_rng(7), tc)
    assert batch["negative_tokens"].shape == batch["instruction_tokens"].shape
    assert batch["negative_valid"].any()
    _, plain = navclip.loss(kit.params, kit.config,
                            {k: v for k, v in batch.items() if not k.startswith("negative")})
    off = dict(batch, negative_valid=np.zeros_like(batch["negative_valid"]))
    _, masked = navclip.loss(kit.params, kit.config, off)
    _, hard = navclip.loss(kit.params, kit.config, batch)
    np.testing.assert_allclose(float(masked["sentence_loss"]), float(plain["sentence_loss"]),
                               rtol=1e-5)
    assert float(hard["sentence_loss"]) > float(plain["sentence_loss"])
    np.testing.assert_allclose(float(hard["phrase_loss"]), float(plain["phrase_loss"]), rtol=1e-6)
    with pytest.raises(ValueError, match="hard_negative_rate"):
        navclip.TrainConfig(hard_negative_rate=1.5)


def test_calibration_loss_on_a_hand_example_and_in_the_training_loss(kit):
    frames = jnp.array([[1.0, 0.0], [0.0, 1.0]])  # [B=2, D=2]
    cats = jnp.array([[1.0, 0.0], [0.6, 0.8], [0.0, -1.0]])  # [C=3, D]
    visible = jnp.array([[True, False, False], [False, True, False]])
    # cosines [[1, .6, 0], [0, .8, -1]]: in view 1 and .8 (>= .5: no cost); out of view
    # .6, 0, 0, -1 above 0 by .6, 0, 0, 0 -> mean .15
    np.testing.assert_allclose(float(navclip.calibration_loss(frames, cats, visible)), 0.15,
                               rtol=1e-6)
    low = jnp.array([[True, True, False], [False, False, False]])  # .6 in view now: no cost
    # in view: 1, .6 (both >= .5) -> 0; out of view: 0, 0, .8, -1 -> .8 / 4
    np.testing.assert_allclose(float(navclip.calibration_loss(frames, cats, low)), 0.2, rtol=1e-6)
    tc = dataclasses.replace(TRAIN, calibration_weight=2.0)
    batch = navclip.sample_batch(kit.data, np.random.default_rng(7), tc)
    assert batch["category_tokens"].shape[0] == kit.data.phrases.num_categories
    total, m = navclip.loss(kit.params, kit.config, batch, 1.0, 2.0)
    plain = {k: v for k, v in batch.items() if k != "category_tokens"}
    base, _ = navclip.loss(kit.params, kit.config, plain, 1.0, 2.0)
    np.testing.assert_allclose(float(total), float(base) + 2.0 * float(m["calibration_loss"]),
                               rtol=1e-5)
    assert float(m["calibration_loss"]) > 0
    with pytest.raises(ValueError, match="calibration_weight"):
        navclip.TrainConfig(calibration_weight=-1.0)


def test_sentence_sigmoid_loss_on_a_hand_example_and_in_the_training_loss(kit):
    from jax.nn import softplus

    s, c = navclip.SIGMOID_SCALE, navclip.SIGMOID_CENTER
    cos = jnp.array([[0.8, 0.1], [0.3, 0.5]])  # [K=2, K] true pairs on the diagonal
    z = lambda x: s * (x - c)  # noqa: E731
    want = (float(softplus(-z(0.8)) + softplus(-z(0.5))) / 2
            + float(softplus(z(0.1)) + softplus(z(0.3))) / 2)
    np.testing.assert_allclose(float(navclip.sentence_sigmoid_loss(cos)), want, rtol=1e-6)
    # the hard negatives: only the valid ones, their mean as a third term
    hard = jnp.array([0.6, -0.2])
    with_hard = navclip.sentence_sigmoid_loss(cos, hard, jnp.array([True, False]))
    np.testing.assert_allclose(float(with_hard), want + float(softplus(z(0.6))), rtol=1e-6)
    none_valid = navclip.sentence_sigmoid_loss(cos, hard, jnp.array([False, False]))
    np.testing.assert_allclose(float(none_valid), want, rtol=1e-6)
    # one threshold for every path: raising a wrong pair's cosine always costs more
    assert float(navclip.sentence_sigmoid_loss(cos.at[0, 1].set(0.7))) > want
    tc = dataclasses.replace(TRAIN, hard_negative_rate=0.5, sigmoid_weight=3.0)
    batch = navclip.sample_batch(kit.data, np.random.default_rng(7), tc)
    total, m = navclip.loss(kit.params, kit.config, batch, 1.0, 0.0, 3.0)
    base, plain = navclip.loss(kit.params, kit.config, batch, 1.0, 0.0, 0.0)
    assert "sigmoid_loss" not in plain  # off: not in the program at all
    np.testing.assert_allclose(float(total), float(base) + 3.0 * float(m["sigmoid_loss"]),
                               rtol=1e-5)
    assert float(m["sigmoid_loss"]) > 0
    with pytest.raises(ValueError, match="sigmoid_weight"):
        navclip.TrainConfig(sigmoid_weight=-1.0)


@pytest.mark.slow  # 27 s of its own in a fresh clone's `make test` (three scorer programs)
def test_frames_once_then_texts_scores_as_the_trainers_scorer(kit):
    # experiments/tiaw_analysis.py embeds the paths' frames once and scores each source's texts
    # against them: the same (lambda, coarse, fine) as the trainer's fused `make_scorer`.
    from phinav_jax.scoring.scorers import (
        encode_landmarks,
        make_path_embedder,
        make_scorer,
        make_text_scorer,
    )

    split, c = kit.split, kit.config
    idx = [0, 1, 2]
    poses = [path_poses(split, i) for i in idx]
    t = max(len(p) for p in poses)
    pose = np.stack([np.concatenate([p, np.repeat(p[-1:], t - len(p), 0)]) for p in poses])
    mask = np.arange(t)[None] < np.array([len(p) for p in poses])[:, None]
    scenes = jax.tree.map(lambda x: x[split.scene_index[idx]], split.scenes)
    tokens = split.instruction_tokens[idx]
    marks, mark_mask = encode_landmarks(split.vocab, [("bed",), (), ("sofa", "table")], 4, 3)
    fused = make_scorer(kit.env, navclip, c, 2)(kit.params, scenes, pose, mask, tokens, marks,
                                                mark_mask)
    frames, frame_mask = make_path_embedder(kit.env, navclip, c, 2)(kit.params, scenes, pose,
                                                                    mask)
    assert frames.shape == (3, t, c.embed_dim)
    np.testing.assert_array_equal(frame_mask, mask)
    split_ = make_text_scorer(navclip, c, 2)(kit.params, frames, frame_mask, tokens, marks,
                                             mark_mask)
    for a, b in zip(fused, split_):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5)
    assert float(split_[2][1]) == 0.0 and float(split_[2][0]) > 0  # path 1 has M = 0: fine = 0
