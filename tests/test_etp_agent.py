"""The panoramic topological (ETPNav-style) agent end to end on the tiny dataset: the decision
rollout with its teacher and low-level control (walking and teleporting), the counted edge cases
(no candidate waypoint, a full map), the teachers, `hindsight_path`, `etp_loss` through the
jitted update, the scheduled-sampling trainer (metrics, evaluation, resuming a killed run over
two seeds, compiling once) and the Phi-Nav Stage 2 on panoramic frames (TIAW with a navclip).

Each compiled program costs 40-60 s on the loaded 2-core CPU, so the module builds four and
shares them: `make_rollout`/`make_update` are memoised by what they compile (agent and policy
configs, env), so the trainers and `run.evaluate_params` get the same jitted functions as the
tests. The programs: A, the greedy unseeded rollout of 4 episodes (the tests' rollouts and the
evaluation: eval's reference is a [4, 1, 3] dummy, so the tests pass one too; the geodesic
teacher ignores it); B, the trainer's seeded sampling rollout (2 seeds x 4 episodes, teleporting,
ETPNav's back_algo); C, the trainer's update (2 seeds x 4 entries); and the navclip scorer.
The shared policy keeps `max_nodes = 8`, so every long episode fills its map (test 4).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import etp_scheduled_sampling, etp_scheduled_sampling_phinav
from phinav_jax.data.dataset import SplitData, load_split
from phinav_jax.evaluation import metrics
from phinav_jax.policy import etp, topo_map
from phinav_jax.sim import geodesic
from phinav_jax.sim.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, EnvConfig, NavEnv
from phinav_jax.training import etp_trainer, loops, run
from phinav_jax.training.etp_rollout import Decisions, ETPAgent, ETPAgentConfig, ETPBatch
from phinav_jax.training.etp_trainer import hindsight_path, load_waypoints
from phinav_jax.training.trainer import seed_slice
from tests.conftest import build_tiny

B = 4  # episodes per rollout (program A) and per seed in the trainer (program B)
SEEDS = 2
UPDATES = 3
PATHS = np.arange(0, 18, 3)  # the six distinct train paths (three instructions each)
FORWARD_STEP = 0.25


class Killed(Exception):
    """Raised from a `progress` callback to kill a run."""


def is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def host(tree):
    """A numpy copy of a pytree (PRNG keys kept as they are)."""
    return jax.tree.map(lambda x: x if is_key(x) else np.array(x, copy=True), tree)


def base_config(root: Path) -> dict:
    """The tiny etp_scheduled_sampling config on the test dataset, sized for the shared programs."""
    c = etp_scheduled_sampling.get_config("tiny")
    c.data_dir = str(root / "data")
    c.num_seeds = SEEDS
    c.policy.max_nodes = 8
    c.etp.waypoints = "oracle"
    c.etp.max_decisions = 6
    c.etp.low_level_steps = 24
    c.etp.teleport = True
    c.trainer.updates = UPDATES
    c.trainer.log_every = 1
    c.trainer.progress_bar = False
    c.eval.splits = ("val_unseen",)
    c.eval.batch_size = B
    return c.to_dict()


def memoised_builders(mp: pytest.MonkeyPatch) -> dict:
    """Patches etp_trainer's `make_rollout`/`make_update` to build each program once (keyed by
    what it compiles; every trainer here has the same lr)."""
    memo: dict = {}
    real_rollout, real_update = etp_trainer.make_rollout, etp_trainer.make_update

    def agent_key(agent):
        env = agent.env
        return (agent.cfg, agent.policy_cfg, env.config, env.budget, env.agent_radius)

    def make_rollout(agent, greedy=False, teleport=None, seeds=False):
        tp = agent.cfg.teleport if teleport is None else teleport
        key = ("rollout", agent_key(agent), greedy, tp, seeds)
        if key not in memo:
            memo[key] = real_rollout(agent, greedy=greedy, teleport=tp, seeds=seeds)
        return memo[key]

    def make_update(agent, optimizer, seeds=False):
        key = ("update", agent_key(agent), seeds)
        if key not in memo:
            memo[key] = real_update(agent, optimizer, seeds=seeds)
        return memo[key]

    mp.setattr(etp_trainer, "make_rollout", make_rollout)
    mp.setattr(etp_trainer, "make_update", make_update)
    return memo


@dataclasses.dataclass
class Kit:
    root: Path
    config: dict
    train: SplitData
    agent: ETPAgent  # the config's agent (the trainer's and the evaluation's)
    rollout: object  # program A: greedy, walking, unseeded, B episodes
    params: dict  # etp.init of seed 0 (the trainer's initial parameters of its first seed)

    @property
    def env(self) -> NavEnv:
        return self.agent.env

    def run(self, idx, ratio: float, params=None, episodes=None, key: int = 1):
        """Program A on train episodes `idx` [B] (numpy Decisions, final State)."""
        eps = self.train.episode_batch(idx) if episodes is None else episodes
        ref = jnp.zeros((len(idx), 1, 3), jnp.float32)  # eval's dummy (geodesic teacher)
        return host(self.rollout(self.params if params is None else params, eps,
                                 self.train.instruction_tokens[idx], ref,
                                 jnp.ones((len(idx),), jnp.int32), ratio, jax.random.key(key)))


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    root = tmp_path_factory.mktemp("etp_agent")
    build_tiny(root / "data")
    config = base_config(root)
    train = load_split(root / "data", "train")
    with pytest.MonkeyPatch.context() as mp:
        memoised_builders(mp)
        pc, env_cfg, _ = run._configs(config, len(train.vocab), train.instruction_tokens.shape[1])
        agent_cfg, _ = run.agent_config(config)
        m = train.manifest
        agent = ETPAgent(NavEnv(m.budget, env_cfg, agent_radius=m.agent_radius), pc, agent_cfg)
        rollout = etp_trainer.make_rollout(agent, greedy=True, teleport=False)
        cam = env_cfg.camera
        params = etp.init(pc, jax.random.key(config["seed"]), (cam.height, cam.width),
                          agent_cfg.max_decisions)
        yield Kit(root, config, train, agent, rollout, params)


@pytest.fixture(scope="module")
def teacher_runs(kit):
    """Program A with the teacher (ratio 1) on the six distinct paths (two batches of B)."""
    idx = np.concatenate([PATHS, PATHS[:2]])  # padded to 2 B with two repeats
    runs = [kit.run(idx[i:i + B], 1.0) for i in (0, B)]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs) if is_key(xs[0]) else np.concatenate(xs),
                        *runs), len(PATHS)


# 1. THE TEACHER'S ROLLOUT


def test_teacher_rollout_stops_near_the_goal_and_records_its_own_choices(kit, teacher_runs):
    (dec, final), n = teacher_runs
    dec, final = jax.tree.map(lambda x: x[:n], (dec, final))
    m = dec.mask
    assert m.sum() >= 2 * n  # a few decisions per episode
    np.testing.assert_array_equal(dec.teacher[m], dec.action[m])
    rows = np.arange(n)
    end = final.geodesic_to_goal[rows, final.path_len - 1]
    start = final.geodesic_to_goal[:, 0]
    assert final.stop_called.all()
    reached = end <= kit.agent.cfg.stop_distance + 0.25
    # measured: all 6 paths end 0.14-0.85 m from the goal (from 2.8-5.1 m); 23 real decisions,
    # one episode (5.1 m) uses all 6 and its STOP is forced, at 0.14 m
    assert reached.sum() >= 5, end
    assert (end < start - 1.0).all(), (start, end)
    # a teacher STOP is a real decision at <= stop_distance (not a forced one)
    chose_stop = (dec.action == 0) & m
    assert (chose_stop.any(-1) == ~dec.forced_stop).all()


# 2. LOW-LEVEL CONTROL: WALKING AND TELEPORTING


def test_walking_moves_by_env_steps_only(teacher_runs):
    (_, final), n = teacher_runs
    steps = np.linalg.norm(np.diff(final.path[:n, :, :2], axis=1), axis=-1)  # [n, T - 1]
    valid = np.arange(steps.shape[1])[None] < (final.path_len[:n] - 1)[:, None]
    assert steps[valid].max() <= FORWARD_STEP + 1e-4
    assert (steps[valid] > FORWARD_STEP - 1e-3).sum() > 20  # it does walk


def trainer_rollout(tr, params, idx: np.ndarray, ratio: float, u: int = 0, episodes=None):
    """The trainer's own rollout call (as `ETPTrainer.decisions`), with the final State."""
    t = tr.train
    keys = jnp.stack([jax.random.fold_in(jax.random.key(s), u) for s in tr.cfg.seeds])
    eps = t.episode_batch(idx) if episodes is None else episodes
    return host(tr.rollout(params, eps, t.instruction_tokens[idx], t.reference[idx],
                           t.reference_len[idx], ratio, keys))


def test_teleport_jumps_onto_the_chosen_node(trained):
    tr = trained["trainer"]
    idx = np.stack([PATHS[:B], PATHS[2:2 + B]])
    dec, final = trainer_rollout(tr, tr.initial()[0].params, idx, 1.0)
    jumps, checked = [], 0
    for k in range(SEEDS):
        for b in range(B):
            n = int(final.path_len[k, b])
            step = np.linalg.norm(np.diff(final.path[k, b, :n, :2], axis=0), axis=-1)
            jumps.append(step.max())
            moved = dec.mask[k, b] & (dec.action[k, b] > 0)
            for d in np.flatnonzero(moved[:-1]):
                node = dec.map.pos[k, b, d, dec.action[k, b, d] - 1]
                np.testing.assert_allclose(dec.pose[k, b, d + 1, :2], node, atol=1e-5)
                checked += 1
    assert max(jumps) > FORWARD_STEP + 0.1 and checked >= 4, (jumps, checked)


# 3. NO CANDIDATE WAYPOINT


def blind(episodes, rows):
    """The episodes with no navigable cell in the scenes of `rows`: the oracle waypoint
    predictor (straight-line free distance on the grid) then finds no candidate."""
    nav = np.array(episodes.scene.navigable, copy=True)
    nav[rows] = False
    return episodes.replace(scene=episodes.scene.replace(navigable=nav))


def assert_turned_in_place(dec, final, start_xy, start_yaw):
    d = dec.pose.shape[0]
    assert dec.no_candidates.all() and not dec.mask.any() and dec.forced_stop
    np.testing.assert_allclose(dec.pose[:, :2], np.broadcast_to(start_xy, (d, 2)), atol=1e-5)
    np.testing.assert_allclose(dec.end_pose[:2], start_xy, atol=1e-5)
    turns = np.angle(np.exp(1j * np.diff(np.r_[dec.pose[:, 2], dec.end_pose[2]])))
    np.testing.assert_allclose(turns, math.pi / 2, atol=1e-4)
    np.testing.assert_allclose(dec.pose[0, 2], start_yaw, atol=1e-5)
    assert final.stop_called and dec.dropped == 0


def test_no_candidates_turns_in_place_and_is_counted(kit, trained):
    """(Instead of a second agent config with `waypoint_threshold = 2`, which would compile a
    fifth program, the candidates vanish through the data: same `candidates` mask, all False.)"""
    idx = PATHS[:B]
    eps = kit.train.episode_batch(idx)
    dec, final = kit.run(idx, 1.0, episodes=blind(eps, [0, 1]))
    for b in (0, 1):
        one, fin = jax.tree.map(lambda x: x[b], (dec, final))
        assert_turned_in_place(one, fin, eps.start_position[b, :2], eps.start_yaw[b])
    assert dec.mask[2:].any(-1).all()  # the others still walk
    # the same through the trainer's teleporting program (its turn-in-place branch)
    tr = trained["trainer"]
    idx2 = np.stack([idx, idx])
    eps2 = tr.train.episode_batch(idx2)
    nav = np.array(eps2.scene.navigable, copy=True)
    nav[:, :2] = False
    eps2 = eps2.replace(scene=eps2.scene.replace(navigable=nav))
    dec2, final2 = trainer_rollout(tr, tr.initial()[0].params, idx2, 1.0, episodes=eps2)
    for k in range(SEEDS):
        for b in (0, 1):
            one, fin = jax.tree.map(lambda x: x[k, b], (dec2, final2))
            assert_turned_in_place(one, fin, eps2.start_position[k, b, :2],
                                   eps2.start_yaw[k, b])


# 4. A FULL MAP


def test_a_full_map_drops_nodes_counted_without_crashing(kit, teacher_runs, trained, losses):
    (dec, final), n = teacher_runs
    cap = kit.agent.policy_cfg.max_nodes
    assert cap == 8
    assert (dec.dropped[:n] > 0).sum() >= n - 2, dec.dropped  # measured: 2-5 in 5 of the 6
    valid = dec.map.valid[:n]  # [n, D, N]
    assert valid.shape[-1] == cap and valid[dec.mask[:n]].sum(-1).max() == cap
    assert final.stop_called.all()
    recs = trained["metrics"]
    assert sum(r["dropped_nodes"] for r in recs) > 0
    # the policy's logits on those full maps: finite loss (CE of every executed choice)
    assert np.isfinite(losses["replay"][0]["loss"]).all()


# 5. THE TEACHERS ON A HAND-MADE MAP


def hand_map(here, on, off, cap=6):
    m = topo_map.localize(topo_map.empty(cap), jnp.asarray(here, jnp.float32), jnp.int32(0))
    cand = jnp.asarray(np.stack([off, on]), jnp.float32)
    return topo_map.add_ghosts(m, cand, jnp.ones(2, bool), jnp.int32(0), jnp.zeros(2))


def slot_of(m, xy):
    d = np.linalg.norm(np.asarray(m.pos) - np.asarray(xy), axis=-1)
    d[~np.asarray(topo_map.ghost_mask(m))] = np.inf
    return int(d.argmin())


def test_ndtw_teacher_picks_the_ghost_on_the_reference_path(kit):
    agent = ETPAgent(kit.env, kit.agent.policy_cfg,
                     ETPAgentConfig(waypoints="oracle", teacher="ndtw"))
    ep = jax.tree.map(lambda x: jnp.asarray(x[0]), kit.train.episode_batch(PATHS[:1]))
    here = np.asarray(ep.start_position[:2], np.float32)
    assert float(geodesic.lookup(ep.geodesic, ep.scene.origin, 0.1, jnp.asarray(here))) > 1.5
    for direction in (np.array([1.0, 0.0]), np.array([0.0, -1.0])):
        on, off = here + 1.5 * direction, here + 1.5 * direction[::-1] * [-1, 1]
        m = hand_map(here, on, off)
        ref = np.concatenate([here + np.linspace(0, 3, 7)[:, None] * direction,
                              np.zeros((7, 1))], -1).astype(np.float32)
        ref = np.concatenate([ref, np.repeat(ref[-1:], 3, 0)])  # padded: [10, 3], 7 real
        visited = np.zeros((7, 2), np.float32)
        visited[0] = here
        got = agent.teacher(ep, m, jnp.asarray(here), jnp.asarray(visited), jnp.int32(1),
                            jnp.asarray(ref), jnp.int32(7))
        assert int(got) == slot_of(m, on) + 1 != slot_of(m, off) + 1
    # within stop_distance of the goal both teachers STOP
    goal = np.asarray(ep.goal_position[:2], np.float32)
    m = hand_map(goal, goal + [0.8, 0.0], goal + [0.0, 0.8])
    for a in (agent, kit.agent):
        got = a.teacher(ep, m, jnp.asarray(goal), jnp.zeros((7, 2)).at[0].set(goal),
                        jnp.int32(1), jnp.asarray(ref), jnp.int32(7))
        assert int(got) == STOP


def test_geodesic_teacher_picks_the_ghost_nearest_the_goal(kit):
    ep = jax.tree.map(lambda x: jnp.asarray(x[0]), kit.train.episode_batch(PATHS[:1]))
    here = np.asarray(ep.start_position[:2], np.float32)
    res = kit.env.config.grid_resolution
    ring = [here + 1.2 * np.array([math.cos(a), math.sin(a)]) for a in np.arange(8) * math.pi / 4]
    free = [p for p in ring if bool(kit.env._free(ep.scene, jnp.asarray(p, jnp.float32)))]
    dist = [float(geodesic.lookup(ep.geodesic, ep.scene.origin, res, jnp.asarray(p)))
            for p in free]
    near, far = free[int(np.argmin(dist))], free[int(np.argmax(dist))]
    assert max(dist) - min(dist) > 0.5
    m = hand_map(here, near, far)
    got = kit.agent.teacher(ep, m, jnp.asarray(here), jnp.zeros((7, 2)), jnp.int32(1),
                            jnp.zeros((1, 3)), jnp.int32(1))
    assert int(got) == slot_of(m, near) + 1


# 6. HINDSIGHT_PATH


def test_hindsight_path_on_hand_decisions():
    d = 4
    pose = np.zeros((2, d, 3), np.float32)
    pose[0, :, 2] = [0.0, 1.0, 1.1, 9.0]  # +57 deg: TURN_LEFT; +6 deg: FORWARD
    pose[1, :, 2] = [3.0, -3.0, -3.7, 9.0]  # +16 deg across the wrap: FORWARD; -40 deg: TURN_R
    pose[..., 0] = np.arange(d)
    end = np.array([[5.0, 5.0, 1.1 - 0.6], [6.0, 6.0, -3.7]], np.float32)  # -34 deg; 0 deg
    mask = np.array([[1, 1, 1, 0], [1, 0, 0, 0]], bool)
    no_cand = np.array([[0, 0, 0, 0], [0, 1, 1, 0]], bool)  # row 1: 1 real + 2 turning in place
    dec = Decisions(pose=pose, map=None, teacher=np.zeros((2, d), np.int32),
                    action=np.zeros((2, d), np.int32), mask=mask, no_candidates=no_cand,
                    end_pose=end, forced_stop=np.zeros(2, bool), dropped=np.zeros(2, np.int32))
    path = hindsight_path(dec)
    n = np.array([3, 3])
    np.testing.assert_array_equal(path.mask, np.arange(d + 1)[None] <= n[:, None])
    for b in range(2):
        np.testing.assert_allclose(path.pose[b, : n[b]], pose[b, : n[b]])
        np.testing.assert_allclose(path.pose[b, n[b]], end[b])
    np.testing.assert_array_equal(path.action[0, :4], [TURN_LEFT, FORWARD, TURN_RIGHT, STOP])
    np.testing.assert_array_equal(path.action[1, :4], [FORWARD, TURN_RIGHT, FORWARD, STOP])
    assert path.pose.dtype == np.float32 and path.action.dtype == np.int32
    # a shorter episode: its end right after its last decision, STOP there
    short = dec.replace(mask=np.array([[1, 0, 0, 0], [1, 1, 1, 1]], bool),
                        no_candidates=np.zeros((2, d), bool))
    p2 = hindsight_path(short)
    np.testing.assert_array_equal(p2.mask.sum(-1), [2, 5])
    np.testing.assert_allclose(p2.pose[0, 1], end[0])
    np.testing.assert_array_equal(p2.action[0, :2], [FORWARD, STOP])  # +29 deg
    assert p2.action[1, 4] == STOP


# 7. ETP_LOSS (THROUGH THE TRAINER'S JITTED UPDATE)


def make_batch(kit, decs, idx, tokens, target, lam, hindsight) -> ETPBatch:
    """An update batch [SEEDS, B, ...] of numpy Decisions [SEEDS, B, ...] of episodes idx."""
    return jax.device_put(ETPBatch(
        episodes=kit.train.episode_batch(idx), tokens=np.asarray(tokens, np.int32),
        decisions=decs, target=np.asarray(target, np.int32),
        lam=np.asarray(lam, np.float32), hindsight=np.asarray(hindsight, bool)))


@pytest.fixture(scope="module")
def losses(kit, trained):
    """Update C of the initial state on hand-made batches built from program A's greedy
    rollouts at ratio 0 (each seed's own parameters): each call's (metrics, new params)."""
    tr = trained["trainer"]
    state0 = tr.initial()[0]
    idx1 = PATHS[:B]
    decs = [kit.run(idx1, 0.0, params=seed_slice(state0.params, k))[0] for k in range(SEEDS)]
    decs = jax.tree.map(lambda *xs: np.stack(xs), *decs)  # [SEEDS, B, D, ...] (no key leaf)
    idx = np.stack([idx1] * SEEDS)
    tokens = kit.train.instruction_tokens[idx]

    def update(**changes):
        fields = dict(tokens=tokens, target=decs.action, lam=np.ones((SEEDS, B)),
                      hindsight=np.zeros((SEEDS, B), bool)) | changes
        batch = make_batch(kit, decs, idx, **fields)
        state, m = tr.update(tr.initial()[0], batch)
        return host(m), host(state.params)

    # the same decisions supervised: entries 0, 1 by the teacher (expert), 2 by the executed
    # choice (hindsight, lambda 0.5, another instruction), 3 padding (lam 0)
    other = np.roll(tokens, 1, axis=1)
    mixed_target = np.stack([decs.teacher[:, 0], decs.teacher[:, 1], decs.action[:, 2],
                             decs.teacher[:, 3]], 1)
    mixed = dict(tokens=np.concatenate([tokens[:, :2], other[:, 2:3], tokens[:, 3:]], 1),
                 target=mixed_target, lam=np.tile([1.0, 1.0, 0.5, 0.0], (SEEDS, 1)),
                 hindsight=np.tile([False, False, True, False], (SEEDS, 1)))
    rng = np.random.default_rng(0)
    junk = np.array(mixed["tokens"], copy=True)
    junk[:, 3] = rng.integers(1, len(kit.train.vocab), size=junk[:, 3].shape)
    junk_target = np.array(mixed_target, copy=True)
    junk_target[:, 3] = decs.action[:, 3]  # another valid choice
    mixed_junk = mixed | dict(tokens=junk, target=junk_target)
    other_hind = np.array(mixed["tokens"], copy=True)
    other_hind[:, 2] = tokens[:, 3]
    return {"decisions": decs, "initial": host(state0.params), "replay": update(),
            "mixed": update(**mixed), "mixed_junk": update(**mixed_junk),
            "mixed_other_hindsight": update(**mixed | dict(tokens=other_hind))}


def test_replay_reproduces_the_greedy_rollouts_choices(losses):
    """Stage 3 re-renders the recorded poses and replays the recorded maps: its argmax is the
    executed choice at every real decision of a greedy ratio-0 rollout."""
    m, _ = losses["replay"]
    assert losses["decisions"].mask.sum() >= SEEDS * B
    np.testing.assert_array_equal(m["accuracy"], 1.0)


def test_etp_loss_and_gradients_are_finite_and_reach_every_parameter(losses):
    m, params = losses["mixed"]
    assert np.isfinite(m["loss"]).all() and (m["loss"] > 0).all()
    assert np.isfinite(m["grad_norm"]).all() and (m["grad_norm"] > 0).all()
    before = jax.tree_util.tree_leaves_with_path(losses["initial"])
    after = jax.tree.leaves(params)
    assert len(before) == len(after) > 10
    for (path, a), b in zip(before, after):  # Adam's first step moves every nonzero gradient
        assert np.isfinite(b).all(), jax.tree_util.keystr(path)
        for k in range(SEEDS):
            assert np.any(a[k] != b[k]), f"no gradient reaches {jax.tree_util.keystr(path)}"


def test_etp_loss_is_eq7_weighted_and_ignores_weight_zero_entries(losses):
    m, _ = losses["mixed"]
    # L = (1 * l_0 + 1 * l_1 + 0.5 * l_2 + 0 * l_3) / 4, expert_loss = (l_0 + l_1) / 2,
    # hindsight_loss = l_2
    np.testing.assert_allclose(m["loss"], (2 * m["expert_loss"] + 0.5 * m["hindsight_loss"]) / B,
                               rtol=1e-5)
    junk, _ = losses["mixed_junk"]  # entry 3 (lam 0): other tokens and targets
    for key in ("loss", "expert_loss", "hindsight_loss", "grad_norm"):
        np.testing.assert_allclose(junk[key], m[key], rtol=1e-6, err_msg=key)
    moved, _ = losses["mixed_other_hindsight"]  # entry 2 (lam 0.5) under other tokens
    assert (np.abs(moved["hindsight_loss"] - m["hindsight_loss"]) > 1e-6).all()
    np.testing.assert_allclose(moved["expert_loss"], m["expert_loss"], rtol=1e-6)


# 8. THE TRAINER: METRICS, EVALUATION, RESUMING A KILLED RUN (TWO SEEDS); 11. COMPILES ONCE


@pytest.fixture(scope="module")
def trained(kit):
    """The tiny config over two seeds: uninterrupted (`make_trainer(...).run()`), and killed
    after update 1 then restarted by `run.train_and_evaluate` on the same workdir."""
    config, root = kit.config, kit.root
    tr = run.make_trainer(config, kit.train, root / "full", log=lambda s: None)
    full = host(tr.run())
    sizes = (tr.rollout._cache_size(), tr.update._cache_size())
    budget = {**config, "trainer": {**config["trainer"], "time_budget_s": 1e-9}}
    budget_log: list[str] = []
    killed = run.make_trainer(budget, kit.train, root / "resumed", log=budget_log.append)
    killed.run()  # the time budget stops it after update 1, checkpointed
    budget_stop = (killed.files.stopped_by_time_budget, killed.files.ckpt.latest_step(),
                   budget_log)
    killed.cfg = dataclasses.replace(killed.cfg, time_budget_s=0.0)
    killed.files = loops.RunFiles(killed.cfg, root / "resumed", budget_log.append)

    def kill(it, epoch, u):
        if u == 1:
            raise Killed

    with pytest.raises(Killed):  # resumes at update 2 and is killed before its checkpoint
        killed.run(progress=kill)
    killed_at = killed.files.ckpt.latest_step()
    killed.files.close()
    log: list[str] = []
    results = run.train_and_evaluate(config, root / "resumed", log=log.append)
    again = run.make_trainer(config, kit.train, root / "resumed", log=lambda s: None)
    resumed, buffers, phase = again.restore()
    again.files.close()
    assert buffers == []  # the ETP agent trains on each batch at once: no buffer
    return {"trainer": tr, "full": full, "resumed": host(resumed), "phase": phase,
            "killed_at": killed_at, "budget_stop": budget_stop, "log": log, "results": results,
            "sizes": sizes,
            "sizes_after": (tr.rollout._cache_size(), tr.update._cache_size()),
            "metrics": read_jsonl(root / "full" / "metrics.jsonl"),
            "resumed_metrics": read_jsonl(root / "resumed" / "metrics.jsonl")}


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def test_trainer_writes_its_counters_each_update(trained):
    recs = trained["metrics"]
    assert [r["update"] for r in recs] == list(range(UPDATES))
    np.testing.assert_allclose([r["teacher_ratio"] for r in recs], [0.75, 0.75, 0.75 ** 2])
    for r in recs:
        for key in ("decisions", "no_candidate_decisions", "forced_stops", "dropped_nodes",
                    "env_steps", "loss", "accuracy", "grad_norm"):
            assert key in r, key
        assert 0 < r["decisions"] <= SEEDS * B * 6 and r["no_candidate_decisions"] == 0
        assert np.isfinite(r["loss"]) and r["env_steps"] > 0
    assert [r["update"] for r in trained["resumed_metrics"]] == list(range(UPDATES))


def test_trainer_evaluates_and_records_the_run(kit, trained):
    root = kit.root / "resumed"
    ev = json.loads((root / "eval_val_unseen.json").read_text())
    assert ev["aggregate"] == pytest.approx(trained["results"]["val_unseen"]["aggregate"])
    val = load_split(kit.root / "data", "val_unseen")
    assert set(metrics.METRIC_KEYS) <= set(ev["aggregate"]) and ev["seeds"] == [0, 1]
    assert len(ev["seed_aggregates"]) == SEEDS and len(ev["seed_episodes"]) == SEEDS
    assert len(ev["episodes"]) == len(val)
    for e in ev["episodes"]:
        assert {"episode_id", "positions", "stop_called", "final_geodesic_distance"} <= set(e)
        steps = np.linalg.norm(np.diff(np.asarray(e["positions"])[:, :2], axis=0), axis=-1)
        assert steps.max(initial=0) <= FORWARD_STEP + 1e-3  # evaluation walks (no teleport)
    assert 0 <= ev["aggregate"]["sr"] <= 1
    # which STOPs the decision limit forced: per episode, and the share per seed
    forced = [[e["forced_stop"] for e in eps] for eps in ev["seed_episodes"]]
    assert ev["forced_stop_rate"] == pytest.approx([np.mean(f) for f in forced])
    assert all(isinstance(f, bool) for eps in forced for f in eps)
    info = json.loads((root / "run.json").read_text())
    assert info["updates"] == UPDATES and info["seeds"] == [0, 1] and "train_wall_s" in info
    assert (root / "config.json").exists()


def test_a_killed_run_resumes_to_the_uninterrupted_parameters(trained):
    stopped, step, budget_log = trained["budget_stop"]  # first stopped by trainer.time_budget_s
    assert stopped and step == 1
    assert any(f"spent after update 1 of {UPDATES}" in line for line in budget_log)
    assert trained["killed_at"] == 1 and trained["phase"] == UPDATES
    assert any("resumed from" in line for line in trained["log"])
    full, resumed = trained["full"], trained["resumed"]
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(resumed.step, [UPDATES] * SEEDS)
    leaf = jax.tree.leaves(full.params)[0]
    assert np.any(leaf[0] != leaf[1])  # two seeds, two different runs


def test_the_trainers_rollout_and_update_compile_once(trained):
    assert trained["sizes"] == (1, 1)  # a 3-update run: one trace each
    assert trained["sizes_after"] == (1, 1)  # and none more after a restore and resume


# 9. PHI-NAV STAGE 2 ON PANORAMIC FRAMES (NARRATOR, NAVCLIP TIAW)


# The two Phi-Nav tests are `slow` (make test-slow): 76 s and 36 s of their own in a fresh
# clone's `make test` (the navclip scorer and the speakers compile on the panoramas).
@pytest.mark.slow
def test_phinav_batch_scores_tiaw_on_the_panoramas(kit, trained, tmp_path):
    from phinav_jax.scoring import navclip
    from phinav_jax.scoring.landmarks import LandmarkExtractor
    from phinav_jax.scoring.tiaw import tiaw

    vocab = kit.train.vocab
    clip_cfg = navclip.NavCLIPConfig.tiny(len(vocab))
    navclip.save(tmp_path / "clip", navclip.init(clip_cfg, jax.random.key(0), (16, 16)),
                 clip_cfg)
    c = etp_scheduled_sampling_phinav.get_config("tiny")
    config = dict(kit.config, name=c.name, phinav=dict(c.phinav.to_dict(),
                                                        navclip_dir=str(tmp_path / "clip")))
    assert config["phinav"]["enabled"] and config["phinav"]["speaker"] == "narrator"
    assert config["phinav"]["scorer"] == "navclip"
    (tmp_path / "phinav").mkdir()
    tr = run.make_trainer(config, kit.train, tmp_path / "phinav", log=lambda s: None)
    tr.files.close()
    assert tr.rollout is trained["trainer"].rollout  # program B, shared
    idx = np.stack([PATHS[:B], PATHS[2:2 + B]])
    dec, _ = tr.decisions(tr.initial()[0].params, idx, 0.5, 0)
    totals: dict = {}
    batch = host(tr.update_batch(dec, idx, 0, totals))
    written = read_jsonl(tmp_path / "phinav" / "hindsight.jsonl")
    assert len(written) == SEEDS * B  # one line per episode of each seed
    assert [w["episode_index"] for w in written] == idx.ravel().tolist()
    assert [w["seed"] for w in written] == [0] * B + [1] * B
    for w in written:
        assert isinstance(w["text"], str) and w["text"]
        assert 0.0 <= w["lambda"] <= 1.0 and np.isfinite(w["tiaw"])
        assert w["lambda"] == pytest.approx(max(w["tiaw"], 0.0), abs=1e-6)
    assert totals["hindsight_pairs"] == SEEDS * B
    # the batch: B expert entries on the teacher, B hindsight ones on the executed choices
    assert batch.target.shape == (SEEDS, 2 * B, kit.agent.cfg.max_decisions)
    np.testing.assert_array_equal(batch.hindsight, np.repeat([[False, True]], B, 1)
                                  .reshape(1, -1).repeat(SEEDS, 0))
    np.testing.assert_array_equal(batch.target[:, :B], dec.teacher)
    np.testing.assert_array_equal(batch.target[:, B:], dec.action)
    assert (dec.teacher != dec.action)[dec.mask].any()
    np.testing.assert_allclose(batch.lam[:, :B], 1.0)
    np.testing.assert_allclose(batch.lam[:, B:].ravel(), [w["lambda"] for w in written],
                               rtol=1e-6)
    width = batch.tokens.shape[-1]
    np.testing.assert_array_equal(batch.tokens[:, B:].reshape(-1, width),
                                  [vocab.encode(w["text"], width) for w in written])
    # lambda is TIAW of the 4 views of every decision pose and the end pose (the video); one
    # episode re-checked (each path length compiles its own eager render)
    cp, ccfg = navclip.load(tmp_path / "clip")
    extractor = LandmarkExtractor()
    path = hindsight_path(seed_slice(dec, 0))
    for b in range(1):
        n = int(path.mask[b].sum())
        scene = jax.tree.map(lambda x: jnp.asarray(x[kit.train.scene_index[idx[0, b]]]),
                             kit.train.scenes)
        rgb = jax.vmap(lambda p: kit.env.render_pose(scene, p)["rgb"])(
            jnp.asarray(path.pose[b, :n]))  # [n, 4, H, W, 3]
        frames = navclip.embed_frames(cp, ccfg, rgb.reshape((-1,) + rgb.shape[2:]))
        text = written[b]["text"]
        marks = extractor.landmarks(text)[:config["phinav"]["max_landmarks"]]
        assert list(marks) == written[b]["landmarks"]
        lt = config["phinav"]["landmark_tokens"]
        mark_tokens = np.array([vocab.encode(x, lt) for x in marks] or np.zeros((0, lt)),
                               np.int32)
        lam, _, _ = tiaw(frames, jnp.ones(4 * n, bool),
                         navclip.embed_text(cp, ccfg, jnp.asarray(vocab.encode(text, width))),
                         navclip.embed_text(cp, ccfg, jnp.asarray(mark_tokens)).reshape(
                             len(marks), -1), jnp.ones(len(marks), bool))
        np.testing.assert_allclose(written[b]["tiaw"], float(lam), atol=1e-4)


@pytest.mark.slow
def test_phinav_batch_with_the_learned_4_view_speaker(kit, trained, tmp_path):
    """Table 6's learned row: the learned speaker trained on the 4-view frames describes the
    executed decisions' panoramas (untrained here: its text may be empty, costing that episode its
    hindsight pass); one trained on monocular frames is refused, naming the field."""
    from phinav_jax.scoring import navclip
    from phinav_jax.speakers import learned

    vocab = kit.train.vocab
    cam = kit.env.config.camera
    clip_cfg = navclip.NavCLIPConfig.tiny(len(vocab))
    navclip.save(tmp_path / "clip", navclip.init(clip_cfg, jax.random.key(0), (16, 16)),
                 clip_cfg)
    for views in ("pano", "mono"):
        sc = learned.SpeakerConfig.preset("tiny", len(vocab), image_shape=(cam.height, cam.width),
                                          max_len=8, max_frames=4, views=views)
        learned.save(tmp_path / views, learned.init(sc, jax.random.key(1)), sc, vocab)
    c = etp_scheduled_sampling_phinav.get_config("tiny")
    phinav = dict(c.phinav.to_dict(), navclip_dir=str(tmp_path / "clip"), speaker="learned")
    with pytest.raises(learned.SpeakerFileError, match=r"field 'views' is 'mono'.*'pano'"):
        run.make_trainer(dict(kit.config, name=c.name, phinav=dict(
            phinav, speaker_dir=str(tmp_path / "mono"))), kit.train, tmp_path / "m",
            log=lambda s: None)
    config = dict(kit.config, name=c.name, phinav=dict(phinav, speaker_dir=str(tmp_path / "pano")))
    (tmp_path / "run").mkdir()
    tr = run.make_trainer(config, kit.train, tmp_path / "run", log=lambda s: None)
    tr.files.close()
    idx = np.stack([PATHS[:B], PATHS[2:2 + B]])
    dec, _ = tr.decisions(tr.initial()[0].params, idx, 0.5, 0)
    totals: dict = {}
    batch = host(tr.update_batch(dec, idx, 0, totals))
    written = read_jsonl(tmp_path / "run" / "hindsight.jsonl")
    assert len(written) == SEEDS * B
    assert totals["hindsight_pairs"] + totals["speaker_failures"] == SEEDS * B
    for w, lam in zip(written, batch.lam[:, B:].ravel()):
        assert isinstance(w["text"], str)
        if w["text"].strip():
            assert lam == pytest.approx(w["lambda"], rel=1e-6) and 0.0 <= lam <= 1.0
        else:  # an empty text: no hindsight pass for this episode
            assert lam == 0.0
    assert batch.target.shape == (SEEDS, 2 * B, kit.agent.cfg.max_decisions)
    np.testing.assert_array_equal(batch.target[:, B:], dec.action)


# 10. BAD INPUT


def test_bad_input_is_refused_naming_the_field(kit):
    with pytest.raises(ValueError, match=r"etp\.waypoints.*'bogus'"):
        ETPAgentConfig(waypoints="bogus")
    with pytest.raises(ValueError, match=r"etp\.teacher.*'bogus'"):
        ETPAgentConfig(teacher="bogus")
    with pytest.raises(ValueError, match=r"etp\.max_decisions"):
        ETPAgentConfig(max_decisions=0)
    mono = NavEnv(kit.env.budget, EnvConfig(camera=kit.env.config.camera, views="mono",
                                            semantic=False), agent_radius=kit.env.agent_radius)
    with pytest.raises(ValueError, match=r"panoramic.*views='mono'"):
        ETPAgent(mono, kit.agent.policy_cfg, ETPAgentConfig(waypoints="oracle"))
    learned = ETPAgentConfig(waypoints="learned")
    with pytest.raises(ValueError, match=r"etp\.waypoint_dir"):
        load_waypoints(learned, "")
    with pytest.raises(ValueError, match=r"etp\.waypoints='learned'"):
        ETPAgent(kit.env, kit.agent.policy_cfg, learned)
    assert load_waypoints(ETPAgentConfig(waypoints="oracle"), "") == (None, None)
    with pytest.raises(ValueError, match=r"agent.*'bogus'"):
        run.is_etp({"agent": "bogus"})
    assert run.is_etp({"agent": "etp"}) and not run.is_etp({})
