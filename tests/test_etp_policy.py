"""The ETP graph policy, tiny config, 16x16 panoramas: shapes and column headings, masking of
non-ghost nodes, node-slot permutation and instruction-padding invariance, gradients, a tiny
overfit, and jit + vmap over a batch of episodes.

The parameters, the compiled functions and the random episodes are module-scoped: each jit
compile costs seconds on a loaded CPU.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax import lax

from phinav_jax.policy import etp
from phinav_jax.policy import topo_map as tm

CONFIG = etp.ETPConfig.tiny(vocab_size=50)
SIZE = 16  # frames; 16 / total stride 4 = 4 columns per view, A = 16
D = 3  # decisions
K = 4  # candidates per decision
L = 10  # instruction length


@jax.jit
def build_map(xys, cands, masks):
    """D decisions of localize + add_ghosts at xys [D, 2] with candidates [D, K, 2]."""

    def step(m, inp):
        t, xy, c, k = inp
        heading = jnp.arctan2(c[:, 1] - xy[1], c[:, 0] - xy[0])
        return tm.add_ghosts(tm.localize(m, xy, t), c, k, t, heading), None

    t = jnp.arange(D, dtype=jnp.int32)
    m, _ = lax.scan(step, tm.empty(CONFIG.max_nodes), (t, xys, cands, masks))
    return m


def make_episode(seed: int, real_tokens: int = 6) -> dict:
    rng = np.random.default_rng(seed)
    xys = np.cumsum(rng.uniform(-1.5, 1.5, (D, 2)), axis=0).astype(np.float32)
    angles = rng.uniform(-np.pi, np.pi, (D, K))
    radius = rng.uniform(1.0, 2.5, (D, K))
    cands = xys[:, None] + radius[..., None] * np.stack([np.cos(angles), np.sin(angles)], -1)
    masks = rng.random((D, K)) < 0.8
    masks[:, 0] = True
    m = build_map(jnp.asarray(xys), jnp.asarray(cands, jnp.float32), jnp.asarray(masks))
    tokens = np.zeros(L, np.int32)
    tokens[:real_tokens] = rng.integers(1, CONFIG.vocab_size, real_tokens)
    yaw = rng.uniform(-np.pi, np.pi, D).astype(np.float32)
    return dict(
        tokens=jnp.asarray(tokens),
        rgb=jnp.asarray(rng.integers(0, 256, (D, 4, SIZE, SIZE, 3)), jnp.uint8),
        depth=jnp.asarray(rng.uniform(0, 10, (D, 4, SIZE, SIZE)), jnp.float32),
        decision_yaw=jnp.asarray(yaw),
        m=m,
        agent_pose=jnp.asarray([*xys[-1], yaw[-1]], jnp.float32),
    )


def args(ep: dict) -> tuple:
    return (ep["tokens"], ep["rgb"], ep["depth"], ep["decision_yaw"], ep["m"], ep["agent_pose"])


@pytest.fixture(scope="module")
def params():
    return etp.init(CONFIG, jax.random.key(0), obs_shape=(SIZE, SIZE), max_decisions=D)


@pytest.fixture(scope="module")
def episodes():
    return [make_episode(s) for s in range(3)]


apply_fn = jax.jit(etp.apply, static_argnums=1)
encode_fn = jax.jit(etp.encode_instruction, static_argnums=1)
pano_fn = jax.jit(etp.encode_panorama, static_argnums=1)
logits_fn = jax.jit(etp.logits, static_argnums=1)
graph_dist_fn = jax.jit(etp.current_graph_dist)


def loss_fn(params, ep, target):
    lg = etp.apply(params, CONFIG, *args(ep))
    return -jax.nn.log_softmax(lg)[target]


OPTIMIZER = optax.adam(3e-3)


@jax.jit
def train_step(params, opt_state, ep, target):
    loss, grads = jax.value_and_grad(loss_fn)(params, ep, target)
    updates, opt_state = OPTIMIZER.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss, grads


def test_shapes_and_column_headings(params, episodes):
    ep = episodes[0]
    d = CONFIG.hidden
    instruction = encode_fn(params, CONFIG, ep["tokens"])
    assert instruction.feats.shape == (L, d)
    np.testing.assert_array_equal(instruction.mask, np.arange(L) < 6)
    assert np.all(np.asarray(instruction.feats)[6:] == 0)
    pano, angular = pano_fn(params, CONFIG, ep["rgb"][0], ep["depth"][0])
    assert pano.shape == (d,) and angular.shape == (16, d)
    np.testing.assert_allclose(pano, angular.mean(0), rtol=1e-5, atol=1e-6)
    pano_all, angular_all = pano_fn(params, CONFIG, ep["rgb"], ep["depth"])  # leading D axis
    assert pano_all.shape == (D, d) and angular_all.shape == (D, 16, d)
    np.testing.assert_allclose(angular_all[0], angular, rtol=1e-5, atol=1e-6)
    lg = apply_fn(params, CONFIG, *args(ep))
    assert lg.shape == (CONFIG.max_nodes + 1,) and np.all(np.isfinite(lg))
    # The episode's memory: one row per decision, written as the decisions come.
    memory = etp.Memory.empty(CONFIG, D, 16).write(1, pano, angular, 0.5)
    assert memory.pano.shape == (D, d) and memory.angular.shape == (D, 16, d)
    np.testing.assert_array_equal(memory.pano[1], pano)
    np.testing.assert_array_equal(memory.angular[1], angular)
    np.testing.assert_array_equal(memory.yaw, [0.0, 0.5, 0.0])
    rest = np.array([0, 2])
    assert not np.any(memory.pano[rest]) and not np.any(memory.angular[rest])
    # Headings: the brief's pinhole formula at each 4-pixel strip's centre, views CCW.
    f = (SIZE / 2) / math.tan(math.radians(45))
    expect = []
    for v in range(4):
        for c in reversed(range(4)):  # right image edge first
            u = c * 4 + 1.5  # strip centre, pixels
            expect.append(v * math.pi / 2 + math.atan((SIZE / 2 - u - 0.5) / f))
    np.testing.assert_allclose(etp.column_headings(4), expect, rtol=1e-6)
    assert np.all(np.diff(etp.column_headings(4)) > 0)
    # The default config's sizes, by shapes only.
    p = jax.eval_shape(lambda k: etp.init(etp.ETPConfig(), k, (64, 64)), jax.random.key(0))
    assert 1_000_000 < etp.num_params(p) < 10_000_000


def test_bad_input_errors(params, episodes):
    with pytest.raises(ValueError, match="hidden=30.*heads=4"):
        etp.ETPConfig(hidden=30, heads=4)
    with pytest.raises(ValueError, match="kernel_sizes"):
        etp.ETPConfig(kernel_sizes=(3, 3))
    with pytest.raises(ValueError, match="W=18"):
        etp.init(CONFIG, jax.random.key(0), obs_shape=(16, 18))
    # Raised while tracing: `jax.eval_shape` runs nothing.
    with pytest.raises(ValueError, match="max_instruction_len=32.*40"):
        jax.eval_shape(lambda t: etp.encode_instruction(params, CONFIG, t), jnp.ones(40, int))
    with pytest.raises(ValueError, match="max_nodes=12"):
        jax.eval_shape(lambda *a: etp.apply(params, CONFIG, *a),
                       *args({**episodes[0], "m": tm.empty(5)}))
    with pytest.raises(ValueError, match="W=18"):
        jax.eval_shape(lambda r, d: etp.encode_panorama(params, CONFIG, r, d),
                       jnp.zeros((4, 16, 18, 3), jnp.uint8), jnp.zeros((4, 16, 18)))


def test_only_ghosts_and_stop_are_choosable(params, episodes):
    for ep in episodes:
        lg = np.asarray(apply_fn(params, CONFIG, *args(ep)))
        ok = np.asarray(etp.choosable(ep["m"]))
        ghosts = np.asarray(tm.ghost_mask(ep["m"]))
        assert ok[0] and (ok[1:] == ghosts).all() and ghosts.any() and (~ghosts).any()
        assert np.all(lg[~ok] == etp.MASKED) and np.all(lg[ok] > -1e6)
        p = np.asarray(jax.nn.softmax(lg))
        assert np.all(p[~ok] == 0) and np.isfinite(p).all()


def test_ghosts_read_the_column_towards_them(params, episodes):
    ep = episodes[0]
    m = ep["m"]
    pano, angular = pano_fn(params, CONFIG, ep["rgb"], ep["depth"])
    gd = graph_dist_fn(m)
    feats = jax.jit(etp.node_features, static_argnums=1)
    rest = (m, ep["agent_pose"], gd)
    memory = lambda p, a: etp.Memory(pano=p, angular=a, yaw=ep["decision_yaw"])  # noqa: E731
    base = np.asarray(feats(params, CONFIG, memory(pano, angular), *rest))
    headings = etp.column_headings(4)
    g = int(np.flatnonzero(np.asarray(tm.ghost_mask(m)))[0])
    s = int(m.source[g])
    rel = float(m.angle[g] - ep["decision_yaw"][s])
    j = int(np.argmin(np.abs(np.angle(np.exp(1j * (rel - headings))))))
    # A random direction (a constant shift would vanish in the LayerNorm).
    delta = 3.0 * jax.random.normal(jax.random.key(5), (CONFIG.hidden,))
    bump = lambda a, jj: a.at[s, jj].add(delta)  # noqa: E731
    moved = np.asarray(feats(params, CONFIG, memory(pano, bump(angular, j)), *rest))
    assert not np.allclose(moved[g], base[g])
    still = np.asarray(feats(params, CONFIG, memory(pano, bump(angular, (j + 1) % 16)), *rest))
    np.testing.assert_allclose(still[g], base[g], rtol=1e-6)
    # Visited nodes read the pano feature of their source; free slots are zero.
    v = int(np.flatnonzero(np.asarray(m.visited))[0])
    moved = np.asarray(feats(params, CONFIG, memory(pano.at[int(m.source[v])].add(delta), angular),
                             *rest))
    assert not np.allclose(moved[v], base[v]) and np.allclose(moved[g], base[g])
    assert np.all(base[~np.asarray(m.valid)] == 0)


def permute(m: tm.TopoMap, perm: np.ndarray) -> tm.TopoMap:
    """Slot i of the result holds slot perm[i] of `m`."""
    inv = np.argsort(perm)
    nodes = {f.name: getattr(m, f.name)[perm] for f in dataclasses.fields(m)
             if f.name not in ("edge", "current", "dropped")}
    return m.replace(**nodes, edge=m.edge[perm][:, perm], current=jnp.int32(inv[int(m.current)]))


def test_node_slot_permutation(params, episodes):
    ep = episodes[1]
    instruction = encode_fn(params, CONFIG, ep["tokens"])
    pano, angular = pano_fn(params, CONFIG, ep["rgb"], ep["depth"])
    memory = etp.Memory(pano=pano, angular=angular, yaw=ep["decision_yaw"])
    m = ep["m"]
    gd = graph_dist_fn(m)
    base = np.asarray(logits_fn(params, CONFIG, instruction, memory, m, ep["agent_pose"], gd))
    for seed in range(2):
        perm = np.random.default_rng(seed).permutation(CONFIG.max_nodes)
        pm = permute(m, perm)
        pgd = graph_dist_fn(pm)
        np.testing.assert_allclose(pgd, np.asarray(gd)[perm], rtol=1e-6)
        out = np.asarray(logits_fn(params, CONFIG, instruction, memory, pm, ep["agent_pose"], pgd))
        np.testing.assert_allclose(out[0], base[0], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out[1:], base[1:][perm], rtol=1e-4, atol=1e-5)


def test_instruction_padding_invariance(params, episodes):
    ep = episodes[2]
    longer = jnp.concatenate([ep["tokens"], jnp.zeros(6, jnp.int32)])
    a = apply_fn(params, CONFIG, *args(ep))
    b = apply_fn(params, CONFIG, *args({**ep, "tokens": longer}))
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # A real token does change them.
    other = ep["tokens"].at[0].set(ep["tokens"][0] % (CONFIG.vocab_size - 1) + 1)
    c = apply_fn(params, CONFIG, *args({**ep, "tokens": other}))
    assert not np.allclose(a, c, atol=1e-5)


def target_of(params, ep) -> int:
    """The ghost the untrained policy likes least, as an index into the logits."""
    lg = np.asarray(apply_fn(params, CONFIG, *args(ep)))
    ghosts = np.flatnonzero(np.asarray(tm.ghost_mask(ep["m"]))) + 1
    return int(ghosts[np.argmin(lg[ghosts])])


def test_gradients_finite_and_nonzero(params, episodes):
    ep = episodes[0]
    _, _, loss, grads = train_step(params, OPTIMIZER.init(params), ep, target_of(params, ep))
    assert np.isfinite(loss)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    assert len(flat) == len(jax.tree.leaves(params))
    for path, g in flat:
        g = np.asarray(g)
        name = jax.tree_util.keystr(path)
        assert np.isfinite(g).all(), name
        if name == "['head']['bias']":
            # One bias added to every logit: the softmax cross-entropy does not change with it,
            # so its gradient is sum(p) - 1 = 0 up to float noise (exactly 0 on some runs).
            assert np.abs(g).max() < 1e-5, name
        else:
            assert np.abs(g).max() > 0, name


def test_tiny_overfit(params, episodes):
    ep = episodes[0]
    target = target_of(params, ep)
    p, opt_state = params, OPTIMIZER.init(params)
    losses = []
    for _ in range(100):
        p, opt_state, loss, _ = train_step(p, opt_state, ep, target)
        losses.append(float(loss))
    lg = np.asarray(apply_fn(p, CONFIG, *args(ep)))
    assert int(np.argmax(lg)) == target, (target, lg)
    assert losses[-1] < 0.1 * losses[0], losses[::10]


def test_jit_vmap_matches_per_episode(params, episodes):
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *[args(ep) for ep in episodes])
    batched = jax.jit(jax.vmap(etp.apply, in_axes=(None, None, 0, 0, 0, 0, 0, 0)),
                      static_argnums=1)(params, CONFIG, *stacked)
    assert batched.shape == (3, CONFIG.max_nodes + 1)
    for b, ep in enumerate(episodes):
        np.testing.assert_allclose(batched[b], apply_fn(params, CONFIG, *args(ep)),
                                   rtol=1e-4, atol=1e-5)
