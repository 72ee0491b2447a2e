"""Dataset builder and loader: R2R-CE schema and VLN-CE's layout, determinism, expert ground truth,
bad inputs, format version 1 datasets (loaded, refused for writing, converted)."""

from __future__ import annotations

import gzip
import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from phinav_jax.data.builder import build_dataset
from phinav_jax.data.dataset import load_split, read_manifest
from phinav_jax.data.presets import get_preset
from phinav_jax.data.r2r_format import (
    SPLITS,
    DatasetError,
    drop_repeats,
    episodes_file,
    gt_file,
    per_action_locations,
    read_gt,
    write_json_gz,
)
from phinav_jax.evaluation import rollouts
from phinav_jax.sim.env import EnvConfig, NavEnv
from tests.conftest import build_tiny, optimised_env

ROOT = Path(__file__).resolve().parents[1]


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


SEED = 0  # the seed of the suite's shared build (conftest.build_tiny), which `tiny` copies


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return build_tiny(tmp_path_factory.mktemp("data") / "tiny", seed=SEED)


def test_schema(tiny):
    preset = get_preset("tiny")
    for split in SPLITS:
        assert not (tiny / f"{split}.json.gz").exists()  # VLN-CE's layout, not the flat one
        blob = json.loads(gzip.decompress((tiny / split / f"{split}.json.gz").read_bytes()))
        assert set(blob) == {"episodes", "instruction_vocab"}
        vocab = blob["instruction_vocab"]
        for key in ("word_list", "word2idx_dict", "itos", "stoi", "num_vocab", "UNK_INDEX",
                    "PAD_INDEX"):
            assert key in vocab
        eps = blob["episodes"]
        assert len(eps) == preset.episodes[split]
        gt = json.loads(gzip.decompress((tiny / split / f"{split}_gt.json.gz").read_bytes()))
        assert vocab["word_list"][:4] == ["<pad>", "<unk>", "<s>", "</s>"]
        for ep in eps:
            assert set(ep) >= {"episode_id", "trajectory_id", "scene_id", "start_position",
                               "start_rotation", "goals", "instruction", "reference_path", "info"}
            assert (tiny / ep["scene_id"]).exists()
            assert ep["goals"][0]["radius"] == 3.0
            q = np.array(ep["start_rotation"])
            assert q[0] == 0 and q[1] == 0 and abs(np.linalg.norm(q) - 1) < 1e-5
            toks = ep["instruction"]["instruction_tokens"]
            assert len(toks) == 200 and max(toks) < vocab["num_vocab"]
            if split == "train":  # the vocabulary is built from train: no unknown words there
                assert 1 not in toks and toks[0] > 1
            assert len(ep["instruction"]["instruction_text"].split()) >= 5
            g = gt[str(ep["episode_id"])]
            assert g["actions"][-1] == 0 and all(a in (0, 1, 2, 3) for a in g["actions"])
            assert set(g) == {"actions", "forward_steps", "locations"}
            assert g["forward_steps"] == g["actions"].count(1)
            # each place once: every expert FORWARD moves, turns and STOP do not
            assert len(g["locations"]) == g["forward_steps"] + 1
            assert all(a != b for a, b in zip(g["locations"], g["locations"][1:]))
            assert drop_repeats(ep["reference_path"]) == ep["reference_path"]
            assert len(per_action_locations(g)) == len(g["actions"]) + 1
            np.testing.assert_allclose(g["locations"][0], ep["start_position"], atol=1e-4)
            assert np.linalg.norm(np.subtract(g["locations"][-1], ep["goals"][0]["position"])) < 0.5
            assert ep["reference_path"][0] == g["locations"][0]
            assert ep["reference_path"][-1] == g["locations"][-1]
        # Three instructions per path share a trajectory_id.
        tids = [ep["trajectory_id"] for ep in eps]
        assert max(np.bincount(tids)) == 3
    train = {e["scene_id"] for e in json.loads(gzip.decompress(
        (tiny / "train" / "train.json.gz").read_bytes()))["episodes"]}
    unseen = {e["scene_id"] for e in json.loads(gzip.decompress(
        (tiny / "val_unseen" / "val_unseen.json.gz").read_bytes()))["episodes"]}
    assert train and unseen and not train & unseen
    for sid in train | unseen:
        mujoco.MjModel.from_xml_path(str(tiny / sid))  # standalone MJCF


@pytest.mark.slow  # two builds: 53-107 s of its own in a fresh clone's `make test`
def test_same_seed_same_bytes(tiny, tmp_path):
    again = tmp_path / "again"
    build_dataset(get_preset("tiny"), again, seed=SEED, log=lambda s: None)
    assert _digest(tiny) == _digest(again)
    other = tmp_path / "other"
    build_dataset(get_preset("tiny"), other, seed=SEED + 1, log=lambda s: None)
    assert _digest(other)["train/train.json.gz"] != _digest(tiny)["train/train.json.gz"]


def test_gt_replays_in_the_env(tiny):
    """The ground-truth actions, replayed in the env, retrace the gt locations to the goal."""
    split = load_split(tiny, "val_unseen")
    m = split.manifest
    env = NavEnv(m.budget, EnvConfig(render=False, grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    import jax
    import jax.numpy as jnp

    reset, step = jax.jit(env.reset), jax.jit(env.step)
    for i in range(len(split)):
        ep = split.episode_batch(np.array([i]))
        st = reset(jax.random.key(0), jax.tree.map(lambda x: x[0], ep))
        g = split.gt[str(split.episodes[i]["episode_id"])]
        for a in g["actions"]:
            st = step(st, jnp.int32(a))
        n = int(st.path_len)
        np.testing.assert_allclose(np.asarray(st.path[:n]), per_action_locations(g), atol=2e-3)
        assert bool(st.stop_called)


def test_expert_success_on_tiny(tiny):
    split = load_split(tiny, "val_unseen")
    m = split.manifest
    env = NavEnv(m.budget, EnvConfig(render=False, grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    agg, per, run = rollouts.evaluate(env, split, rollouts.expert_policy(env), batch_size=8)
    assert agg["sr"] == 1.0
    ratio = per["tl"] / np.maximum(split.geodesic_distance, 1e-6)
    assert ratio.mean() <= 1.15


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_missing_split_and_truncated_files(tiny, tmp_path):
    d = _copy(tiny, tmp_path / "d")
    (d / "val_seen" / "val_seen.json.gz").unlink()
    with pytest.raises(DatasetError, match=r"val_seen/val_seen\.json\.gz.*missing"):
        load_split(d, "val_seen")
    train = d / "train" / "train.json.gz"
    raw = train.read_bytes()
    train.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatasetError, match=r"train\.json\.gz: not a complete gzip file"):
        load_split(d, "train")
    train.write_bytes(gzip.compress(b'{"episodes": [1, 2'))
    with pytest.raises(DatasetError, match=r"train\.json\.gz: malformed JSON"):
        load_split(d, "train")
    with pytest.raises(DatasetError, match="unknown split"):
        load_split(d, "dev")
    with pytest.raises(DatasetError, match="dataset.json"):
        load_split(tmp_path / "nowhere", "train")


def _edit_episode(d: Path, split: str, fn) -> int:
    path = episodes_file(d, split)
    blob = json.loads(gzip.decompress(path.read_bytes()))
    fn(blob["episodes"][1])
    write_json_gz(path, blob)
    return blob["episodes"][1]["episode_id"]


def test_bad_episode_fields(tiny, tmp_path):
    d = _copy(tiny, tmp_path / "d")
    eid = _edit_episode(d, "val_unseen", lambda e: e.update(scene_id="scenes/nope.xml"))
    with pytest.raises(DatasetError, match=rf"episode {eid}: field 'scene_id': unknown scene"):
        load_split(d, "val_unseen")

    d = _copy(tiny, tmp_path / "d2")
    eid = _edit_episode(d, "val_unseen", lambda e: e.pop("goals"))
    with pytest.raises(DatasetError,
                       match=rf"val_unseen\.json\.gz: episode {eid}: missing field 'goals'"):
        load_split(d, "val_unseen")

    d = _copy(tiny, tmp_path / "d3")
    eid = _edit_episode(d, "val_unseen", lambda e: e.update(start_position=[1.0, "x", 0.0]))
    with pytest.raises(DatasetError, match=rf"episode {eid}: field 'start_position' must be 3"):
        load_split(d, "val_unseen")


def test_start_in_wall_and_unreachable_goal(tiny, tmp_path):
    d = _copy(tiny, tmp_path / "d")
    # A wall cell: the outer wall at the house's lower-left corner.
    eid = _edit_episode(d, "val_unseen", lambda e: e.update(start_position=[0.05, 0.05, 0.0]))
    with pytest.raises(DatasetError,
                       match=rf"episode {eid}: field 'start_position'.*inside a wall"):
        load_split(d, "val_unseen")

    d = _copy(tiny, tmp_path / "d2")
    split = load_split(tiny, "val_unseen")
    house = split.houses[0]
    # Make the goal an isolated navigable island: carve it out of the stored grid.
    from phinav_jax.scenes.occupancy import largest_component

    nav = house.grid.navigable
    main = largest_component(nav)
    island = np.argwhere(nav & ~main)
    sid = house.scene_id[: -len(".xml")]
    with np.load(d / f"{sid}.npz") as z:
        arrays = dict(z)
    if len(island) == 0:  # no natural island: make one far from everything
        arrays["navigable"] = nav.copy()
        r, c = np.argwhere(main)[0]
        ring = np.zeros_like(nav)
        ring[max(r - 3, 0): r + 4, max(c - 3, 0): c + 4] = True
        arrays["navigable"][ring] = False
        arrays["navigable"][r, c] = True
        island = np.array([[r, c]])
    np.savez_compressed(d / f"{sid}.npz", **arrays)
    goal = house.grid.cell_to_world(island[0])
    eid = _edit_episode(
        d, "val_unseen",
        lambda e: e["goals"][0].update(position=[float(goal[0]), float(goal[1]), 0.0]))
    with pytest.raises(DatasetError,
                       match=rf"episode {eid}: field 'goals\[0\].position'.*unreachable"):
        load_split(d, "val_unseen")


def test_bad_gt_action(tiny, tmp_path):
    d = _copy(tiny, tmp_path / "d")
    gt = read_gt(d, "train")
    eid = next(iter(gt))
    gt[eid]["actions"][0] = 7
    write_json_gz(gt_file(d, "train"), gt)
    with pytest.raises(DatasetError, match=rf"episode {eid}: field 'actions' holds 7"):
        load_split(d, "train")


@pytest.mark.slow
def test_builder_leaves_nothing_half_written(tmp_path, monkeypatch):
    from phinav_jax.data import builder

    def boom(*a, **k):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(builder.Vocab, "build", boom)
    out = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="interrupted"):
        build_dataset(get_preset("tiny"), out, log=lambda s: None)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "exists").mkdir()  # a folder that holds no dataset: refused, even --overwrite
    (tmp_path / "exists" / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(FileExistsError, match="not a dataset"):
            build_dataset(get_preset("tiny"), tmp_path / "exists", overwrite=overwrite,
                          log=lambda s: None)
    assert (tmp_path / "exists" / "notes.txt").read_text() == "mine"


def test_manifest(tiny):
    m = read_manifest(tiny)
    assert m.preset == "tiny" and m.seed == SEED and m.camera.hfov_deg == 90.0
    assert m.camera.camera_height == 1.25
    assert m.stats["intrinsics"]["fx"] == pytest.approx(32.0)  # 64 px over a 90 degree HFOV
    assert m.stats["splits"]["train"]["episodes"] == get_preset("tiny").episodes["train"]


SMALL_EXPERT = """
import json, sys
import numpy as np
from phinav_jax.data.builder import build_dataset
from phinav_jax.data.dataset import load_split
from phinav_jax.data.presets import get_preset
from phinav_jax.evaluation import rollouts
from phinav_jax.sim.env import EnvConfig, NavEnv

stats = build_dataset(get_preset("small"), sys.argv[1], seed=0, log=lambda s: None)
split = load_split(sys.argv[1], "val_unseen")
m = split.manifest
env = NavEnv(m.budget, EnvConfig(render=False, grid_resolution=m.grid_resolution),
             agent_radius=m.agent_radius)
agg, per, _ = rollouts.evaluate(env, split, rollouts.expert_policy(env), batch_size=64)
print(json.dumps({"stats": stats["splits"], "sr": float(agg["sr"]),
                  "tl_ratio": float(np.mean(per["tl"] / split.geodesic_distance))}))
"""


@pytest.mark.slow
@pytest.mark.slow
def test_expert_on_small_val_unseen(tmp_path_factory):
    """The issue's bar: the expert from every val_unseen start of `small` reaches SR >= 99% with
    mean TL / geodesic distance <= 1.15. In a subprocess with XLA's default optimisation (see
    tests/__init__.py): building `small` is minutes of expert rollouts, not of compiling."""
    out = tmp_path_factory.mktemp("small") / "small"
    proc = subprocess.run([sys.executable, "-c", SMALL_EXPERT, str(out)], cwd=ROOT,
                          env=optimised_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    stats = result["stats"]
    assert stats["val_unseen"]["episodes"] == get_preset("small").episodes["val_unseen"]
    lo, hi = get_preset("small").path_length
    for s in stats.values():
        assert lo <= s["path_length_min"] and s["path_length_max"] <= hi
    assert result["sr"] >= 0.99
    assert result["tl_ratio"] <= 1.15


@pytest.mark.slow
def test_rxr_style_is_fine_grained(tmp_path):
    stats = build_dataset(get_preset("tiny"), tmp_path / "rxr", style="rxr", seed=3,
                          log=lambda s: None)
    assert stats["style"] == "rxr"
    assert stats["splits"]["train"]["instruction_words_mean"] > 70  # tiny paths are short


def test_a_share_of_the_expert_episodes_is_a_seeded_subset(tiny):
    import jax

    from phinav_jax.data.dataset import subset_split
    from phinav_jax.training.run import expert_subset

    train = load_split(tiny, "train")
    assert expert_subset(train, 1.0, 0) is train
    half = expert_subset(train, 0.5, 0)
    assert len(half) == round(len(train) / 2) and half.split.startswith("train[")
    again, other = expert_subset(train, 0.5, 0), expert_subset(train, 0.5, 1)
    ids = [e["episode_id"] for e in half.episodes]
    assert ids == [e["episode_id"] for e in again.episodes]  # the same for every training seed
    assert ids != [e["episode_id"] for e in other.episodes]
    idx = np.array([e["episode_id"] for e in train.episodes]).tolist()
    rows = np.array([idx.index(i) for i in ids])
    for x, y in zip(jax.tree.leaves(half.episode_batch(np.arange(len(half)))),
                    jax.tree.leaves(train.episode_batch(rows))):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(half.instruction_tokens, train.instruction_tokens[rows])
    np.testing.assert_array_equal(half.reference_len, train.reference_len[rows])
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match=f"expert.fraction must be in \\(0, 1\\], got {bad}"):
            expert_subset(train, bad, 0)
    with pytest.raises(ValueError, match="indices must be in"):
        subset_split(train, np.array([len(train)]), "x")


def test_split_test_adds_houses_and_leaves_the_other_splits_byte_identical(tiny, tmp_path,
                                                                           monkeypatch):
    """The test split (issue 42): its own houses and episodes; a build without it (the three
    splits of before) gives the same bytes for every other split and scene file."""
    from phinav_jax.data import builder

    preset = get_preset("tiny")
    test = load_split(tiny, "test")
    assert len(test) == preset.episodes["test"]
    test_scenes = {ep["scene_id"] for ep in test.episodes}
    assert test_scenes == {f"scenes/test_{i:03d}.xml" for i in range(preset.test_scenes)}
    seen = {ep["scene_id"] for s in ("train", "val_seen", "val_unseen")
            for ep in load_split(tiny, s).episodes}
    assert not test_scenes & seen
    assert read_manifest(tiny).preset == "tiny"
    stats = json.loads((tiny / "dataset.json").read_text())
    assert stats["splits"]["test"]["scenes"] == preset.test_scenes
    monkeypatch.setattr(builder, "SPLITS", ("train", "val_seen", "val_unseen"))
    before = tmp_path / "three"
    build_dataset(preset, before, seed=SEED, log=lambda s: None)
    old, new = _digest(before), _digest(tiny)
    assert not any("test" in k for k in old)
    kept = {k: v for k, v in new.items() if "test" not in k and k != "dataset.json"}
    assert kept == {k: v for k, v in old.items() if k != "dataset.json"}
    assert {k for k in new if "test" in k} >= {"test/test.json.gz", "test/test_gt.json.gz",
                                                 "scenes/test_000.xml"}
    old_stats = json.loads((before / "dataset.json").read_text())
    assert stats["splits"] == old_stats["splits"] | {"test": stats["splits"]["test"]}
    assert {k: v for k, v in stats.items() if k != "splits"} == \
        {k: v for k, v in old_stats.items() if k != "splits"}


# FORMAT VERSION 1: the flat layout, upper-case special tokens, a gt position per action


def to_version_1(src: Path, dst: Path) -> Path:
    """A copy of the version 2 dataset `src` as version 1's writer left it: flat files, the
    vocabulary's old spellings, dense gt locations and the reference corners as sampled."""
    from phinav_jax.data.builder import _corners
    from phinav_jax.data.r2r_format import AUG_SPLIT, dumps_json, read_json_gz
    from phinav_jax.data.vocab import Vocab

    shutil.copytree(src, dst)
    legacy = dict(zip(Vocab.SPECIALS, Vocab.LEGACY_SPECIALS))
    for split in SPLITS + (AUG_SPLIT,):
        if not (dst / split).is_dir():
            continue
        blob = read_json_gz(dst / split / f"{split}.json.gz")
        gt = read_json_gz(dst / split / f"{split}_gt.json.gz")
        v = blob["instruction_vocab"]
        v["word_list"] = v["itos"] = [legacy.get(w, w) for w in v["word_list"]]
        v["word2idx_dict"] = v["stoi"] = {w: i for i, w in enumerate(v["word_list"])}
        for ep in blob["episodes"]:
            g = gt[str(ep["episode_id"])]
            g["locations"] = per_action_locations(g)
            ep["reference_path"] = _corners(np.asarray(g["locations"]),
                                            np.asarray(g["actions"])).tolist()
        shutil.rmtree(dst / split)
        write_json_gz(dst / f"{split}.json.gz", blob)
        write_json_gz(dst / f"{split}_gt.json.gz", gt)
    m = json.loads((dst / "dataset.json").read_text())
    (dst / "dataset.json").write_bytes(dumps_json({**m, "format_version": 1}))
    return dst


@pytest.fixture(scope="module")
def tiny_v1(tiny, tmp_path_factory) -> Path:
    return to_version_1(tiny, tmp_path_factory.mktemp("v1") / "tiny_v1")


def test_version_1_files_are_what_the_old_writer_wrote(tiny_v1):
    blob = json.loads(gzip.decompress((tiny_v1 / "train.json.gz").read_bytes()))
    assert blob["instruction_vocab"]["word_list"][:4] == ["<PAD>", "<UNK>", "<BOS>", "<EOS>"]
    gt = read_gt(tiny_v1, "train")
    repeats = [a == b for g in gt.values() for a, b in zip(g["locations"], g["locations"][1:])]
    assert 0.2 < np.mean(repeats) < 0.7  # the "about 41%" of repeated entries
    assert not (tiny_v1 / "train").exists()


def test_version_1_dataset_loads_as_version_2(tiny, tiny_v1):
    for split in SPLITS:
        old, new = load_split(tiny_v1, split), load_split(tiny, split)
        assert old.manifest.format_version == 1 and new.manifest.format_version == 2
        assert old.vocab == new.vocab and old.vocab.itos[:2] == ["<pad>", "<unk>"]
        for f in ("instruction_tokens", "reference", "reference_len", "start_position",
                  "start_yaw", "goal_position", "geodesic_distance", "scene_index"):
            np.testing.assert_array_equal(getattr(old, f), getattr(new, f), err_msg=f)
        for eid, g in new.gt.items():
            assert old.gt[eid]["actions"] == g["actions"]
            assert per_action_locations(old.gt[eid]) == per_action_locations(g)


def test_version_1_is_refused_for_writing_with_the_convert_command(tiny_v1, tmp_path):
    from phinav_jax.data.builder import build_augmentation

    d = _copy(tiny_v1, tmp_path / "d")
    with pytest.raises(DatasetError) as e:
        build_augmentation(d, 0.5, log=lambda s: None)
    msg = str(e.value)
    assert "\n" not in msg and "format_version" in msg
    assert f"python -m experiments.convert_dataset --data_dir={d} --out_dir=" in msg
    assert sorted(p.name for p in d.iterdir()) == sorted(p.name for p in tiny_v1.iterdir())


@pytest.mark.parametrize("version, match", [(3, "newer than this code reads"),
                                            ("2", "not a version number"),
                                            (0, "not a version number")])
def test_unknown_format_versions(tiny, tmp_path, version, match):
    d = _copy(tiny, tmp_path / "d")
    m = json.loads((d / "dataset.json").read_text())
    (d / "dataset.json").write_text(json.dumps({**m, "format_version": version}))
    with pytest.raises(DatasetError, match=rf"dataset\.json: field 'format_version'.*{match}"):
        load_split(d, "train")
    del m["format_version"]
    (d / "dataset.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="malformed manifest.*format_version"):
        read_manifest(d)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments.convert_dataset", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_convert_dataset(tiny, tmp_path):
    """Version 2 -> version 1 (with a train_aug) -> convert_dataset gives back the same bytes;
    the input is left as it was, an existing out_dir and a version 2 input are refused."""
    from phinav_jax.data.builder import build_augmentation

    v2 = _copy(tiny, tmp_path / "v2")
    build_augmentation(v2, 0.3, log=lambda s: None)
    v1 = to_version_1(v2, tmp_path / "v1")
    (v1 / "notes.txt").write_text("a user's file\n")
    before = _digest(v1)
    proc = _cli(f"--data_dir={v1}", f"--out_dir={tmp_path / 'out'}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "format_version 2" in proc.stdout
    assert _digest(v1) == before  # the input is never modified
    after = _digest(tmp_path / "out")
    assert after.pop("notes.txt") == before["notes.txt"]
    assert after == _digest(v2)  # byte for byte what the version 2 builder writes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "v1", "v2"]  # no partial left
    assert len(load_split(tmp_path / "out", "train_aug")) == len(load_split(v2, "train_aug"))

    proc = _cli(f"--data_dir={v1}", f"--out_dir={tmp_path / 'out'}")  # exists
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().startswith("error: ") and "already exists" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert _digest(tmp_path / "out") == _digest(v2) | {"notes.txt": before["notes.txt"]}

    from experiments.convert_dataset import convert_dataset

    with pytest.raises(DatasetError, match="already 2, nothing to convert"):
        convert_dataset(v2, tmp_path / "out2", log=lambda s: None)
    with pytest.raises(DatasetError, match="is inside --data_dir"):
        convert_dataset(v1, v1 / "sub", log=lambda s: None)
    with pytest.raises(DatasetError, match="dataset.json: not found"):
        convert_dataset(tmp_path / "nowhere", tmp_path / "out3", log=lambda s: None)
    assert not (tmp_path / "out2").exists() and not (v1 / "sub").exists()


def test_per_action_locations_and_drop_repeats():
    a, b, c = [0.0, 0.0, 0.0], [0.25, 0.0, 0.0], [0.25, 0.25, 0.0]
    dense = [a, a, b, b, c, c]  # LEFT, FORWARD, RIGHT, FORWARD, STOP from a
    g = {"actions": [2, 1, 3, 1, 0], "forward_steps": 2, "locations": drop_repeats(dense)}
    assert g["locations"] == [a, b, c]
    assert per_action_locations(g) == dense
    assert per_action_locations({**g, "locations": dense}) == dense  # version 1: as stored
    assert drop_repeats([a, b, a]) == [a, b, a]  # only consecutive repeats go
    with pytest.raises(DatasetError, match=r"ep 7: field 'locations' has 2 entries; expected "
                                           r"one per action plus one \(6\) or one per FORWARD "
                                           r"plus the start \(3\)"):
        per_action_locations({**g, "locations": [a, c]}, "ep 7: ")
