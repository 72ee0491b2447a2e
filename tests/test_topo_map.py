"""The topological map: merging within 0.5 m, running means of ghosts, edges, eviction of the
oldest ghost from a full map (and a full map of visited nodes), Floyd-Warshall against scipy,
path reconstruction, and jit + vmap over a batch of maps.

Every function is jitted once at module level with K = 4 candidates, so the file compiles a
handful of programs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from scipy.sparse.csgraph import shortest_path

from phinav_jax.policy import topo_map as tm

K = 4
localize = jax.jit(tm.localize)
add_ghosts = jax.jit(tm.add_ghosts)
shortest_paths = jax.jit(tm.shortest_paths)
path_to = jax.jit(tm.path_to, static_argnums=3)


def ghosts(m, xys, decision, headings=None):
    """Add up to K candidates (padded with masked ones)."""
    xys = np.asarray(xys, np.float32).reshape(-1, 2)
    cand = np.zeros((K, 2), np.float32)
    cand[: len(xys)] = xys
    mask = np.arange(K) < len(xys)
    heads = np.zeros(K, np.float32)
    if headings is not None:
        heads[: len(xys)] = headings
    return add_ghosts(m, cand, mask, jnp.int32(decision), heads)


def here(m, xy, decision):
    return localize(m, jnp.asarray(xy, jnp.float32), jnp.int32(decision))


def test_empty_and_bad_size():
    m = tm.empty(5)
    assert m.pos.shape == (5, 2) and m.edge.shape == (5, 5) and int(m.current) == -1
    assert not np.any(m.valid) and np.all(np.diag(m.edge) == 0)
    for bad in (0, -1, 2.5):
        try:
            tm.empty(bad)
        except ValueError as e:
            assert "max_nodes" in str(e) and str(bad) in str(e)
        else:
            raise AssertionError(bad)


def test_merge_radius():
    m = here(tm.empty(8), [0.0, 0.0], 0)
    assert int(m.current) == 0 and bool(m.visited[0]) and int(m.born[0]) == 0
    # A candidate 0.45 m from the visited node merges into it (which does not move); 0.6 m
    # away makes a ghost.
    m = ghosts(m, [[0.45, 0.0], [0.0, 0.6]], 0)
    assert int(m.valid.sum()) == 2
    np.testing.assert_allclose(m.pos[0], [0.0, 0.0])
    np.testing.assert_allclose(m.pos[1], [0.0, 0.6])
    assert not bool(m.visited[1]) and int(m.obs_count[1]) == 1
    # The agent 0.45 m from the ghost: it becomes visited and current, snapped to the agent.
    m = here(m, [0.0, 1.05], 1)
    assert int(m.valid.sum()) == 2 and int(m.current) == 1 and bool(m.visited[1])
    np.testing.assert_allclose(m.pos[1], [0.0, 1.05])
    np.testing.assert_allclose(m.edge[0, 1], 1.05, rtol=1e-6)  # the edge follows the snap
    assert int(m.source[1]) == 1 and int(m.born[1]) == 0
    # 0.6 m from every node: a new visited node with an edge from the previous one.
    m = here(m, [0.6, 1.05], 2)
    assert int(m.valid.sum()) == 3 and int(m.current) == 2 and bool(m.visited[2])
    np.testing.assert_allclose(m.edge[1, 2], 0.6, rtol=1e-6)
    assert int(m.dropped) == 0


def test_running_mean_of_a_ghost():
    m = here(tm.empty(8), [0.0, 0.0], 0)
    m = ghosts(m, [[2.0, 0.0]], 0, [0.1])
    m = here(m, [0.0, 1.0], 1)
    m = ghosts(m, [[2.3, 0.0]], 1, [0.2])
    m = here(m, [0.0, 2.0], 2)
    # Two observations in one step: the second merges with the mean of the first three.
    m = ghosts(m, [[2.45, 0.0], [2.25, 0.2]], 2, [0.3, 0.4])
    g = np.flatnonzero(np.asarray(tm.ghost_mask(m)))
    assert g.tolist() == [1]
    np.testing.assert_allclose(m.pos[1], [(2.0 + 2.3 + 2.45 + 2.25) / 4, 0.05], rtol=1e-6)
    assert int(m.obs_count[1]) == 4 and int(m.source[1]) == 2 and int(m.born[1]) == 0
    np.testing.assert_allclose(m.angle[1], 0.4)
    # Edges from each observing node, with lengths to the ghost's current (mean) position.
    for v in (0, 2, 3):
        np.testing.assert_allclose(m.edge[v, 1], np.linalg.norm(m.pos[v] - m.pos[1]), rtol=1e-6)
        np.testing.assert_allclose(m.edge[1, v], m.edge[v, 1])


def test_an_edge_per_add():
    m = here(tm.empty(8), [0.0, 0.0], 0)
    xys = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -2.0]], np.float32)
    m = ghosts(m, xys, 0, np.arange(4) * 1.0)
    edge = np.asarray(m.edge)
    np.testing.assert_array_equal(edge, edge.T)
    np.testing.assert_array_equal(np.diag(edge), 0.0)
    finite = np.isfinite(edge) & ~np.eye(8, dtype=bool)
    assert finite.sum() == 2 * 4 and finite[0, 1:5].all()  # a star from the current node
    np.testing.assert_allclose(edge[0, 1:5], np.linalg.norm(xys, axis=1), rtol=1e-6)
    np.testing.assert_allclose(m.angle[1:5], np.arange(4.0))
    # Seen again from a new node: no new ghost, one new edge to the merged ghost.
    m = here(m, [1.0, 1.0], 1)
    m = ghosts(m, [[0.1, 1.1]], 1)
    assert int(m.valid.sum()) == 6
    assert np.isfinite(m.edge[5, 2]) and np.isfinite(m.edge[0, 5])
    assert np.isfinite(np.asarray(m.edge)).sum() == 8 + 2 * (4 + 1 + 1)


def test_full_map_drops_the_oldest_ghost():
    m = here(tm.empty(4), [0.0, 0.0], 0)
    m = ghosts(m, [[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0]], 0)
    assert bool(m.valid.all()) and int(m.dropped) == 0
    # A new visited node evicts the oldest ghost (the lowest slot among equals).
    m = here(m, [5.0, 5.0], 1)
    assert int(m.dropped) == 1 and int(m.current) == 1 and bool(m.visited[1])
    np.testing.assert_allclose(m.pos[1], [5.0, 5.0])
    np.testing.assert_allclose(m.edge[0, 1], np.hypot(5, 5), rtol=1e-6)
    assert np.isinf(m.edge[1, 2:]).all()  # the evicted ghost's edges are gone
    # New ghosts evict ghosts born at decision 0 first, never the fresh one of decision 1.
    m = ghosts(m, [[5.0, 7.0]], 1)
    assert int(m.dropped) == 2 and int(m.born[2]) == 1 and int(m.born[3]) == 0
    assert np.isinf(m.edge[0, 2]) and np.isfinite(m.edge[1, 2])
    m = ghosts(m, [[7.0, 5.0]], 2)
    assert int(m.dropped) == 3 and m.born.tolist() == [0, 1, 1, 2]
    np.testing.assert_allclose(m.pos[3], [7.0, 5.0])
    assert not np.isfinite(np.asarray(m.edge[0, 2:])).any()


def test_full_map_of_visited_nodes():
    m = tm.empty(3)
    for t, xy in enumerate([[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]):
        m = here(m, xy, t)
    assert bool(m.visited.all()) and int(m.current) == 2
    before = m
    m = here(m, [0.3, 3.0], 3)  # no ghost to evict: the map is kept, current = nearest
    assert int(m.current) == 0 and int(m.dropped) == 1
    for a, b in zip(jax.tree.leaves(before.replace(current=0, dropped=1)), jax.tree.leaves(m)):
        np.testing.assert_array_equal(a, b)
    m = ghosts(m, [[9.0, 9.0], [8.0, 9.0]], 3)
    assert int(m.dropped) == 3 and int(m.valid.sum()) == 3 and bool(m.visited.all())
    m = here(m, [np.nan, 0.0], 4)  # non-finite: nothing but the count
    assert int(m.dropped) == 4 and int(m.current) == 0


def random_map(rng, n, p_valid=0.8, p_edge=0.3):
    valid = rng.random(n) < p_valid
    pos = rng.uniform(-5, 5, (n, 2)).astype(np.float32)
    adj = np.triu(rng.random((n, n)) < p_edge, 1)
    adj = (adj | adj.T) & valid[:, None] & valid[None, :]
    length = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    edge = np.where(adj, length, np.inf).astype(np.float32)
    np.fill_diagonal(edge, 0.0)
    return tm.empty(n).replace(
        pos=jnp.asarray(pos), valid=jnp.asarray(valid), visited=jnp.asarray(valid),
        edge=jnp.asarray(edge),
    )


def test_shortest_paths_match_scipy_and_paths_sum_to_them():
    rng = np.random.default_rng(0)
    n = 10
    for trial in range(4):
        m = random_map(rng, n)
        dist, nh = shortest_paths(m)
        dist, nh = np.asarray(dist), np.asarray(nh)
        valid = np.asarray(m.valid)
        idx = np.flatnonzero(valid)
        sub = np.asarray(m.edge)[np.ix_(idx, idx)]
        ref = shortest_path(np.where(np.isinf(sub), 0.0, sub), method="FW", directed=False)
        np.testing.assert_allclose(dist[np.ix_(idx, idx)], ref, rtol=1e-5)
        assert np.isinf(dist[~valid]).all() and np.isinf(dist[:, ~valid]).all()
        assert ((nh < 0) == np.isinf(dist)).all()
        for s in range(n):
            for t in range(n):
                nodes, length = path_to(nh, s, t, n - 1)
                nodes, length = np.asarray(nodes), int(length)
                if not np.isfinite(dist[s, t]):
                    assert length == -1 and (nodes == s).all()
                    continue
                assert (nodes[max(length, 0):] == t).all()
                hops = np.concatenate([[s], nodes[:length]])
                total = sum(m.edge[a, b] for a, b in zip(hops[:-1], hops[1:]))
                np.testing.assert_allclose(total, dist[s, t], rtol=1e-5, atol=1e-6)
                assert (length == 0) == (s == t)


def episode(m, xys, cands, masks, headings):
    """T decisions of localize + add_ghosts, then the plan from the last node to node 0."""

    def step(m, inp):
        t, xy, c, k, h = inp
        m = tm.add_ghosts(tm.localize(m, xy, t), c, k, t, h)
        return m, None

    t = jnp.arange(xys.shape[0], dtype=jnp.int32)
    m, _ = lax.scan(step, m, (t, xys, cands, masks, headings))
    dist, nh = tm.shortest_paths(m)
    return m, dist, tm.path_to(nh, m.current, jnp.int32(0), m.max_nodes - 1)


def test_jit_vmap_matches_unbatched():
    n, steps, batch = 6, 4, 3
    rng = np.random.default_rng(1)
    xys = rng.uniform(-3, 3, (batch, steps, 2)).astype(np.float32)
    cands = (xys[:, :, None] + rng.uniform(-1.5, 1.5, (batch, steps, K, 2))).astype(np.float32)
    masks = rng.random((batch, steps, K)) < 0.7
    heads = rng.uniform(-np.pi, np.pi, (batch, steps, K)).astype(np.float32)
    maps = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), tm.empty(n))
    batched = jax.jit(jax.vmap(episode))(maps, xys, cands, masks, heads)
    single = jax.jit(episode)
    assert int(batched[0].dropped.sum()) > 0  # the small map fills up
    for b in range(batch):
        one = single(tm.empty(n), xys[b], cands[b], masks[b], heads[b])
        for x, y in zip(jax.tree.leaves(one), jax.tree.leaves(batched)):
            np.testing.assert_allclose(np.asarray(y[b]), np.asarray(x), rtol=1e-6)
