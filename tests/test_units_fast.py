"""Fast unit tests of modules whose other tests need the tiny dataset or the MJX env:
`buckets.padded_size`, `sim.frames.make_path_renderer` (on tests/fake_env.py's env), the
describer's style and phrase bank (speakers/describer.py) on a hand-made vocabulary, and the
buffer's checkpoint keys (training/buffer.py: a checkpoint of before `weight` became `lam`)."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phinav_jax.buckets import padded_size
from phinav_jax.data.vocab import Vocab
from phinav_jax.sim.frames import make_path_renderer
from phinav_jax.speakers.describer import PHRASES, DescriberConfig, PhraseBank, example_style
from phinav_jax.training.buffer import KIND_EXPERT, KIND_HINDSIGHT, Buffer
from phinav_jax.training.checkpoint import Checkpointer
from tests.fake_env import FakeEnv, FakeEnvConfig, FakeScene


@pytest.mark.parametrize("n, chunk, want", [(0, 8, 1), (1, 8, 1), (3, 8, 4), (5, 8, 8),
                                            (8, 8, 8), (9, 8, 8), (100, 64, 64), (33, 64, 64)])
def test_padded_size_is_the_chunk_or_the_power_of_two_above(n, chunk, want):
    assert padded_size(n, chunk) == want


def test_the_path_renderer_renders_every_pose_of_every_path():
    env = FakeEnv(FakeEnvConfig())
    scenes = FakeScene(colour=jnp.asarray([[1.0, 0.5, 0.25], [0.2, 0.9, 0.6], [0.7, 0.7, 0.7]]))
    pose = jnp.asarray(np.random.default_rng(0).uniform(-2, 2, (3, 5, 3)), jnp.float32)
    rgb = np.asarray(make_path_renderer(env, chunk=2)(scenes, pose))  # [3, 5, H, W, 3]
    cam = env.config.camera
    assert rgb.shape == (3, 5, cam.height, cam.width, 3) and rgb.dtype == np.uint8
    for b in range(3):
        scene = jax.tree.map(lambda x, b=b: x[b], scenes)
        for t in range(5):
            np.testing.assert_array_equal(rgb[b, t], env.render_pose(scene, pose[b, t])["rgb"])
    assert not np.array_equal(rgb[0, 0], rgb[1, 0])  # the scenes tint their frames


def test_in_context_style_reads_the_example_and_zero_shot_ignores_it():
    example = "Walk past the sofa. Turn left and stop at the 3 meters mark by the bed."
    s = example_style(example, "in_context")
    assert s.sentences == 2 and s.distances and {"sofa", "bed"} <= s.prefer
    assert s.target == len(example.rstrip(".").replace(".", " ").split())
    assert example_style(example, "zero_shot") == example_style(None, "in_context")
    assert example_style("go to the bed", "in_context").distances is False


def test_the_phrase_bank_uses_only_the_vocabulary_words():
    bank = PhraseBank(Vocab(["walk", "to", "the", "bed", "kitchen", "two"]))
    assert bank.ok("walk to the bed") and not bank.ok("walk to the sofa") and not bank.ok(None)
    assert bank.number(2) == "two" and bank.number(3) is None
    assert "kitchen" in bank.rooms() and "bed" in bank.objects()
    assert "sofa" not in bank.objects()
    # the restriction bites: a phrase with a word outside the vocabulary is dropped
    kept, every = sum(map(len, bank.tables.values())), sum(map(len, PHRASES.values()))
    assert 0 <= kept < every


@pytest.mark.parametrize("kwargs, match", [
    ({"mode": "template"}, "no template mode"), ({"error_rate": 1.5}, r"in \[0, 1\]"),
    ({"kinds": ("wrong_colour",)}, "unknown or no error kind")])
def test_describer_config_refuses_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DescriberConfig(**kwargs)


def test_a_checkpoint_with_the_buffers_old_key_weight_resumes(tmp_path):
    """A buffer as runs from before the rename `weight` -> `lam` saved it (these keys, by hand)
    restores as the trainers restore it (`restore_latest` of a tree like an empty buffer's
    `state_dict`), its `weight` read into `lam`; a save of it writes the same keys again."""
    rng = np.random.default_rng(0)
    old = {"episode_index": np.array([4, 1, 0], np.int32),
           "tokens": rng.integers(1, 9, (3, 5)).astype(np.int32),
           "pose": rng.uniform(-1, 1, (3, 4, 3)).astype(np.float32),
           "action": rng.integers(0, 4, (3, 4)).astype(np.int32),
           "expert_action": rng.integers(0, 4, (3, 4)).astype(np.int32),
           "mask": np.arange(4) < np.array([[4], [2], [0]]),
           "progress": rng.uniform(0, 1, (3, 4)).astype(np.float32),
           "weight": np.array([1.0, 0.25, 0.0], np.float32),
           "kind": np.array([KIND_EXPERT, KIND_HINDSIGHT, KIND_EXPERT], np.int8),
           "size": np.asarray(2), "cursor": np.asarray(2)}
    ckpt = Checkpointer(tmp_path)
    ckpt.save(3, {"buffers": [old]})
    warnings = []
    step, tree = ckpt.restore_latest({"buffers": [Buffer.empty(3, 4, 5).state_dict()]},
                                     warnings.append)
    ckpt.close()
    assert step == 3 and not warnings  # not set aside as corrupt
    buf = Buffer.from_state_dict(tree["buffers"][0])
    np.testing.assert_array_equal(buf.lam, old["weight"])
    assert buf.size == 2 and buf.cursor == 2
    again = buf.state_dict()
    assert set(again) == set(old)
    for k, v in old.items():
        np.testing.assert_array_equal(again[k], v, err_msg=k)
    assert buf.take(np.array([1]))["lam"].tolist() == [0.25]
