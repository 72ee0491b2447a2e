"""A fixed-size topological map of one episode, the evolving graph of ETPNav (An et al. 2024,
"ETPNav: Evolving Topological Planning for Vision-Language Navigation in Continuous
Environments", TPAMI, Sec. 3.1 "topological mapping"), in pure `jax.numpy`.

The map has `N` node slots (static). A node is *visited* (the agent stood there) or a *ghost*
(a predicted waypoint seen from a visited node but not yet reached). At each decision step the
agent `localize`s itself (its position becomes, or is merged into, a visited node, joined by an
edge to the previous one) and `add_ghosts` the candidate waypoints of its panorama (each merged
into a node within `MERGE_RADIUS`, as ETPNav does, or added as a new ghost, joined by an edge to
the current node). `shortest_paths` runs Floyd-Warshall over the edges for planning, and
`path_to` reads a node sequence off its next-hop table.

Every function is for one map (no batch axis) with fixed shapes and no Python control flow on
traced values, so it jits and vmaps over a batch of episodes. Edge lengths are always the
straight-line distance between the two nodes' current positions (they are recomputed when a
ghost's position is averaged or a node snaps to the agent).

Bad input cannot raise under jit, so it is absorbed and documented instead:
  * a full map evicts its oldest ghost; with no ghost to evict the new node is not added, and
    both cases count in `dropped`;
  * a non-finite position (xy or a candidate) adds nothing and counts in `dropped`;
  * node indices (`path_to`'s src and dst, a map's `source` used by callers) are clipped into
    range, as `jax.numpy` indexing does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

MERGE_RADIUS = 0.5  # metres; ETPNav's `merge_ghost` distance for ghosts and visited nodes
_NEVER = jnp.iinfo(jnp.int32).max  # a `born` larger than any decision step


@struct.dataclass
class TopoMap:
    """The graph of one episode (leading batch axes allowed on every field)."""

    pos: jax.Array  # [N, 2] f32 world (x, y)
    valid: jax.Array  # [N] bool, slot in use
    visited: jax.Array  # [N] bool, False: a ghost node (seen but not visited)
    born: jax.Array  # [N] i32 decision step at which the node was created, -1 for a free slot
    source: jax.Array  # [N] i32 decision step whose panorama gives the node its feature
    #   (visited: where it was (last) visited; ghost: its latest observation); -1 free slot
    angle: jax.Array  # [N] f32 world heading (rad) from the source node to the ghost; 0 visited
    obs_count: jax.Array  # [N] i32 times a ghost was observed (merged); 0 for a fresh visit
    edge: jax.Array  # [N, N] f32 edge length, +inf where no edge (symmetric, 0 diagonal)
    current: jax.Array  # [] i32 the node the agent is at (-1 before the first `localize`)
    dropped: jax.Array  # [] i32 nodes evicted or not added (map full, non-finite position)

    @property
    def max_nodes(self) -> int:
        return self.pos.shape[-2]


def empty(max_nodes: int) -> TopoMap:
    """A map with `max_nodes` free slots and no current node."""
    if not isinstance(max_nodes, int) or max_nodes < 1:
        raise ValueError(f"max_nodes must be a positive int, got {max_nodes!r}")
    n = max_nodes
    edge = jnp.where(jnp.eye(n, dtype=bool), 0.0, jnp.inf).astype(jnp.float32)
    return TopoMap(
        pos=jnp.zeros((n, 2), jnp.float32),
        valid=jnp.zeros((n,), bool),
        visited=jnp.zeros((n,), bool),
        born=jnp.full((n,), -1, jnp.int32),
        source=jnp.full((n,), -1, jnp.int32),
        angle=jnp.zeros((n,), jnp.float32),
        obs_count=jnp.zeros((n,), jnp.int32),
        edge=edge,
        current=jnp.asarray(-1, jnp.int32),
        dropped=jnp.asarray(0, jnp.int32),
    )


def ghost_mask(m: TopoMap) -> jax.Array:
    """[N] bool, the ghost nodes: valid and not visited."""
    return m.valid & ~m.visited


# HELPERS (one map, traced indices)


def _select(pred: jax.Array, a: TopoMap, b: TopoMap) -> TopoMap:
    """`a` where the scalar `pred`, else `b`, field by field."""
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _nearest(m: TopoMap, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The nearest valid node to `xy` [2] and its distance (+inf for an empty map)."""
    d = jnp.linalg.norm(m.pos - xy, axis=-1)  # [N]
    d = jnp.where(m.valid, d, jnp.inf)
    i = jnp.argmin(d).astype(jnp.int32)
    return i, d[i]


def _set_pos(m: TopoMap, i: jax.Array, xy: jax.Array) -> TopoMap:
    """Move node `i` to `xy` and recompute the lengths of its existing edges."""
    pos = m.pos.at[i].set(xy)
    length = jnp.linalg.norm(pos - xy, axis=-1)  # [N]
    row = jnp.where(jnp.isfinite(m.edge[i]), length, jnp.inf)
    row = row.at[i].set(0.0)
    edge = m.edge.at[i, :].set(row).at[:, i].set(row)
    return m.replace(pos=pos, edge=edge)


def _connect(m: TopoMap, a: jax.Array, b: jax.Array) -> TopoMap:
    """Add the edge a-b (straight-line length); nothing when a < 0 or a == b."""
    ok = (a >= 0) & (a != b)
    a_ = jnp.maximum(a, 0)
    length = jnp.linalg.norm(m.pos[a_] - m.pos[b])
    new = jnp.where(ok, length, m.edge[a_, b])
    edge = m.edge.at[a_, b].set(new).at[b, a_].set(new)
    return m.replace(edge=edge)


def _claim_slot(m: TopoMap) -> tuple[TopoMap, jax.Array, jax.Array]:
    """A slot for a new node: the first free one, else the oldest ghost's (cleared).

    Returns:
      The map (the evicted ghost's slot cleared, `dropped` counted), the slot [] i32, and
      ok [] bool: False when the map is full of visited nodes (the map is then unchanged but
      for `dropped`, and the slot is meaningless).
    """
    n = m.max_nodes
    idx = jnp.arange(n)
    free = ~m.valid
    has_free = jnp.any(free)
    evictable = ghost_mask(m) & (idx != m.current)
    has_ghost = jnp.any(evictable)
    oldest = jnp.argmin(jnp.where(evictable, m.born, _NEVER))
    slot = jnp.where(has_free, jnp.argmax(free), oldest).astype(jnp.int32)
    cleared = jnp.where(idx == slot, 0.0, jnp.inf).astype(jnp.float32)  # [N] no edges
    m = m.replace(
        valid=m.valid.at[slot].set(False),
        visited=m.visited.at[slot].set(False),
        edge=m.edge.at[slot, :].set(cleared).at[:, slot].set(cleared),
        dropped=m.dropped + (~has_free).astype(jnp.int32),
    )
    return m, slot, has_free | has_ghost


def _write_node(
    m: TopoMap,
    slot: jax.Array,
    xy: jax.Array,
    visited: bool,
    decision: jax.Array,
    angle: jax.Array,
    obs_count: int,
) -> TopoMap:
    """Fill a cleared slot with a new node (no edges)."""
    return m.replace(
        pos=m.pos.at[slot].set(xy),
        valid=m.valid.at[slot].set(True),
        visited=m.visited.at[slot].set(visited),
        born=m.born.at[slot].set(decision),
        source=m.source.at[slot].set(decision),
        angle=m.angle.at[slot].set(angle),
        obs_count=m.obs_count.at[slot].set(obs_count),
    )


# UPDATES


def localize(
    m: TopoMap, xy: jax.Array, decision: jax.Array, merge_radius: float = MERGE_RADIUS
) -> TopoMap:
    """The agent is at `xy`: make it (or the node it stands on) the current, visited node.

    If a valid node lies within `merge_radius` the nearest one becomes visited and current, its
    position snaps to `xy` and its `source` becomes `decision`; otherwise a new visited node is
    created at `xy` (a full map evicts its oldest ghost that is not current). An edge joins the
    previous current node to the new one. If the map is full of visited nodes, nothing is
    overwritten: the map is kept, `current` moves to the nearest node (without a new edge) and
    `dropped` counts it. A non-finite `xy` changes nothing but `dropped`.

    Args:
      m: the map.
      xy: [2] f32 the agent's world position.
      decision: [] i32 the decision step (indexes the per-decision panorama features).
      merge_radius: metres (static).

    Returns:
      The updated map.
    """
    xy = jnp.asarray(xy, jnp.float32)
    decision = jnp.asarray(decision, jnp.int32)
    finite = jnp.all(jnp.isfinite(xy))
    xy = jnp.where(finite, xy, 0.0)
    prev = m.current
    near, dist = _nearest(m, xy)
    merge = dist <= merge_radius

    # Merge into the nearest node.
    merged = _set_pos(m, near, xy)
    merged = merged.replace(
        visited=merged.visited.at[near].set(True),
        source=merged.source.at[near].set(decision),
        angle=merged.angle.at[near].set(0.0),
        current=near,
    )
    merged = _connect(merged, prev, near)

    # Or a new visited node.
    claimed, slot, ok = _claim_slot(m)
    created = _write_node(claimed, slot, xy, True, decision, jnp.float32(0.0), 0)
    created = _connect(created.replace(current=slot), prev, slot)
    stuck = m.replace(current=near, dropped=m.dropped + 1)  # full of visited nodes
    created = _select(ok, created, stuck)

    out = _select(merge, merged, created)
    return _select(finite, out, m.replace(dropped=m.dropped + 1))


def _add_ghost(
    m: TopoMap,
    xy: jax.Array,
    decision: jax.Array,
    heading: jax.Array,
    merge_radius: float,
) -> TopoMap:
    """One real candidate: merge it into the nearest node within reach or add a ghost."""
    finite = jnp.all(jnp.isfinite(xy)) & jnp.isfinite(heading)
    xy = jnp.where(finite, xy, 0.0)
    heading = jnp.where(finite, heading, 0.0)
    near, dist = _nearest(m, xy)
    merge = dist <= merge_radius

    # Merge: a ghost's position is the running mean of its observations, its source and angle
    # the newest observation's; a visited node stays where it is.
    is_ghost = m.valid[near] & ~m.visited[near]
    count = m.obs_count[near]
    mean = (m.pos[near] * count + xy) / (count + 1).astype(jnp.float32)
    merged = _set_pos(m, near, jnp.where(is_ghost, mean, m.pos[near]))
    merged = merged.replace(
        obs_count=merged.obs_count.at[near].add(is_ghost.astype(jnp.int32)),
        source=merged.source.at[near].set(jnp.where(is_ghost, decision, m.source[near])),
        angle=merged.angle.at[near].set(jnp.where(is_ghost, heading, m.angle[near])),
    )
    merged = _connect(merged, m.current, near)

    # New ghost.
    claimed, slot, ok = _claim_slot(m)
    created = _write_node(claimed, slot, xy, False, decision, heading, 1)
    created = _connect(created, m.current, slot)
    created = _select(ok, created, m.replace(dropped=m.dropped + 1))

    out = _select(merge, merged, created)
    return _select(finite, out, m.replace(dropped=m.dropped + 1))


def add_ghosts(
    m: TopoMap,
    cand_xy: jax.Array,
    cand_mask: jax.Array,
    decision: jax.Array,
    heading_of_each: jax.Array,
    merge_radius: float = MERGE_RADIUS,
) -> TopoMap:
    """Add the candidate waypoints seen from the current node, one after the other.

    Each real candidate within `merge_radius` of a valid node is merged into the nearest one
    (a ghost's position becomes the running mean of its observations and its `source`/`angle`
    those of this observation; a visited node is not moved) and an edge current-node is added;
    otherwise a new ghost is created (a full map evicts its oldest ghost; with none to evict
    the candidate is dropped), with an edge from the current node. Candidates are processed in
    order with `lax.fori_loop`, so two candidates of one step may merge with each other.
    Call `localize` first: with no current node (-1) no edges are added.

    Args:
      m: the map.
      cand_xy: [K, 2] f32 candidate world positions.
      cand_mask: [K] bool, True at real candidates.
      decision: [] i32 the decision step that observed them.
      heading_of_each: [K] f32 world heading (rad) from the current node to each candidate.
      merge_radius: metres (static).

    Returns:
      The updated map. Non-finite real candidates are skipped and counted in `dropped`.
    """
    cand_xy = jnp.asarray(cand_xy, jnp.float32)
    cand_mask = jnp.asarray(cand_mask, bool)
    heading_of_each = jnp.asarray(heading_of_each, jnp.float32)
    decision = jnp.asarray(decision, jnp.int32)

    def body(k: jax.Array, m: TopoMap) -> TopoMap:
        new = _add_ghost(m, cand_xy[k], decision, heading_of_each[k], merge_radius)
        return _select(cand_mask[k], new, m)

    return lax.fori_loop(0, cand_xy.shape[0], body, m)


# PLANNING


def shortest_paths(m: TopoMap) -> tuple[jax.Array, jax.Array]:
    """All-pairs shortest paths over the valid nodes' edges (Floyd-Warshall).

    Returns:
      dist: [N, N] f32 path lengths; +inf where unreachable or either node is not valid
        (the diagonal is 0 at valid nodes).
      next_hop: [N, N] i32, the node after i on a shortest path i -> j (j itself for an edge,
        i for i == j valid); -1 where unreachable.
    """
    n = m.max_nodes
    both = m.valid[:, None] & m.valid[None, :]  # [N, N]
    eye = jnp.eye(n, dtype=bool)
    dist = jnp.where(both, m.edge, jnp.inf)
    dist = jnp.where(eye & both, 0.0, dist).astype(jnp.float32)
    cols = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32), (n, n))
    next_hop = jnp.where(jnp.isfinite(dist), cols, -1)

    def relax(k: jax.Array, carry: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        dist, next_hop = carry
        via = dist[:, k, None] + dist[None, k, :]  # [N, N]
        better = via < dist
        return (
            jnp.where(better, via, dist),
            jnp.where(better, next_hop[:, k, None], next_hop),
        )

    return lax.fori_loop(0, n, relax, (dist, next_hop))


def path_to(
    next_hop: jax.Array, src: jax.Array, dst: jax.Array, max_len: int
) -> tuple[jax.Array, jax.Array]:
    """The node sequence of a shortest path src -> dst from `shortest_paths`' next-hop table.

    Args:
      next_hop: [N, N] i32 from `shortest_paths`.
      src: [] i32 start node (clipped into [0, N)).
      dst: [] i32 goal node (clipped into [0, N)).
      max_len: static length of the output; N - 1 never truncates a path.

    Returns:
      nodes: [max_len] i32, the nodes after src up to and including dst, then dst repeated.
        Unreachable dst: src repeated (the agent stays).
      length: [] i32 the number of hops in `nodes` (0 for src == dst; -1 when unreachable; a
        path longer than max_len is truncated to max_len hops, its last node then not dst).
    """
    n = next_hop.shape[-1]
    src = jnp.clip(jnp.asarray(src, jnp.int32), 0, n - 1)
    dst = jnp.clip(jnp.asarray(dst, jnp.int32), 0, n - 1)
    reachable = next_hop[src, dst] >= 0

    def hop(cur: jax.Array, _: None) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        nxt = jnp.where(cur == dst, dst, jnp.maximum(next_hop[cur, dst], 0))
        return nxt, (nxt, cur != dst)

    _, (nodes, moved) = lax.scan(hop, src, None, length=max_len)
    length = jnp.sum(moved, dtype=jnp.int32)
    nodes = jnp.where(reachable, nodes, src).astype(jnp.int32)
    return nodes, jnp.where(reachable, length, -1).astype(jnp.int32)
