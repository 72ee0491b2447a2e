"""Stage 1 and Stage 3 of the panoramic topological agent (the ETPNav setting, An et al. 2024):
decision-level rollouts with low-level control, the teachers, and the jitted update.

At each decision step the agent renders its 4-view panorama, predicts candidate waypoints
(`policy.waypoints`), updates its topological map (`policy.topo_map`: the current position becomes a
visited node, the candidates ghosts) and the graph policy (`policy.etp`) chooses a ghost or STOP.
The chosen ghost is then reached with the env's own FORWARD / TURN actions along the map's
shortest path (turn towards the next node, step when facing it), so the low-level steps happen in
the MJX env and TL, NE, nDTW stay comparable with CMA's. With `teleport` (training only, as
ETPNav's `back_algo`) the agent is put on the ghost in one step instead.

Teachers (paper Sec. 3.1 with ETPNav's scheduled sampling): `geodesic` (R2R-style) picks the ghost
with the smallest geodesic distance to the goal, STOP within `stop_distance` of it; `ndtw`
(RxR-style) the ghost whose addition to the path of visited decision positions gives the highest
nDTW against the reference path, STOP under the same distance rule. The executed choice is the
teacher's with probability `ratio` (0.75^(k+1) in the trainer), else a sample of the policy.

Every decision records its pose, the map the policy saw, the teacher's and the executed choice;
Stage 3 (`make_update`) re-renders the panoramas from those poses and replays the policy on the
recorded maps (no re-simulation): L = L_expert + lambda * L_hindsight (Eqs. 6-7) over decisions,
the expert entries supervised by the teacher, the hindsight ones by their own executed choices.

Counted, not fatal: a decision with no candidate waypoint and no ghost left in the map (the agent
turns in place 90 degrees), ghosts dropped from a full map (`TopoMap.dropped`), episodes that use
all `max_decisions` without stopping (a STOP is then forced, as ETPNav ends an episode at its
step limit).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import optax
from flax import struct

from phinav_jax.evaluation import metrics
from phinav_jax.policy import etp, topo_map, waypoints
from phinav_jax.policy.topo_map import TopoMap
from phinav_jax.sim import geodesic
from phinav_jax.sim.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, Episode, NavEnv, State

WAYPOINT_SOURCES = ("learned", "heuristic", "oracle")
TEACHERS = ("geodesic", "ndtw")


@dataclasses.dataclass(frozen=True)
class ETPAgentConfig:
    """The agent's decision loop (static; hashable)."""

    max_decisions: int = 12  # D: ETPNav's max_action_len is 15
    max_hops: int = 8  # nodes on the planned path to a chosen ghost (longer paths are cut)
    low_level_steps: int = 24  # env actions to reach a chosen ghost (FORWARD 0.25 m, TURN 15 deg)
    arrive_distance: float = 0.2  # a node of the path counts as reached this close (metres)
    turn_tolerance_deg: float = 7.5  # step FORWARD once the heading error is below this
    no_candidate_turns: int = 6  # TURN_LEFT actions when no ghost is left (6 x 15 = 90 deg)
    waypoints: str = "learned"  # learned (policy.waypoints, trained) | heuristic (depth) | oracle
    waypoint_threshold: float = 0.5
    teacher: str = "geodesic"  # geodesic (R2R) | ndtw (RxR)
    stop_distance: float = 1.0  # the teacher stops within this geodesic distance of the goal
    teleport: bool = False  # training rollouts jump to the chosen ghost (never in evaluation)
    force_stop: bool = True  # STOP after max_decisions decisions (ETPNav's step limit)

    def __post_init__(self):
        if self.waypoints not in WAYPOINT_SOURCES:
            raise ValueError(f"etp.waypoints: unknown value {self.waypoints!r}; expected one of "
                             f"{WAYPOINT_SOURCES}")
        if self.teacher not in TEACHERS:
            raise ValueError(f"etp.teacher: unknown value {self.teacher!r}; expected one of "
                             f"{TEACHERS}")
        for name in ("max_decisions", "max_hops", "low_level_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"etp.{name} must be >= 1, got {getattr(self, name)!r}")


@struct.dataclass
class Decisions:
    """What a rollout decided, per episode (a leading batch axis B when batched)."""

    pose: jax.Array  # [D, 3] f32 (x, y, yaw) at each decision
    map: TopoMap  # leaves [D, ...]: the map the policy saw at each decision
    teacher: jax.Array  # [D] i32 the teacher's choice (0 STOP, i + 1 node i)
    action: jax.Array  # [D] i32 the executed choice
    mask: jax.Array  # [D] bool: a real decision (episode running, a ghost to choose)
    no_candidates: jax.Array  # [D] bool: no ghost at all; the agent turned in place
    end_pose: jax.Array  # [3] f32 where the episode ended
    forced_stop: jax.Array  # [] bool STOP forced after max_decisions
    dropped: jax.Array  # [] i32 nodes the full map dropped


@struct.dataclass
class ETPBatch:
    """An update batch on the device: B entries of D decisions."""

    episodes: Episode  # leaves [B, ...]
    tokens: jax.Array  # [B, L] i32 (I*, or I_H for hindsight entries)
    decisions: Decisions  # leaves [B, D, ...]
    target: jax.Array  # [B, D] i32 the supervised choice
    lam: jax.Array  # [B] f32 Eq. 7's factor: 1 (expert entries), lambda (hindsight), 0 (padding)
    hindsight: jax.Array  # [B] bool


def _wrap(a: jax.Array) -> jax.Array:
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


class ETPAgent:
    """The static parts of the agent (env, configs, waypoint predictor) and its pure functions."""

    def __init__(self, env: NavEnv, policy_cfg: etp.ETPConfig, cfg: ETPAgentConfig,
                 waypoint_params=None, waypoint_cfg: waypoints.WaypointConfig | None = None):
        if env.config.views != "pano":
            raise ValueError(f"the ETP agent needs a panoramic env (EnvConfig.views='pano'), "
                             f"got views={env.config.views!r}")
        if cfg.waypoints == "learned" and waypoint_params is None:
            raise ValueError("etp.waypoints='learned' needs a trained predictor "
                             "(experiments/train_waypoints.py; etp.waypoint_dir)")
        self.env, self.policy_cfg, self.cfg = env, policy_cfg, cfg
        self.waypoint_params, self.waypoint_cfg = waypoint_params, waypoint_cfg

    # --- perception -------------------------------------------------------------------------

    def heatmap(self, scene, pose: jax.Array, depth: jax.Array) -> jax.Array:
        """[120, 12] waypoint probabilities around `pose` from the panorama's depth."""
        if self.cfg.waypoints == "learned":
            return jax.nn.sigmoid(waypoints.apply(self.waypoint_params, self.waypoint_cfg, depth))
        if self.cfg.waypoints == "heuristic":
            return waypoints.heuristic_heatmap(depth, self.env.config.camera.camera_height)
        free = waypoints.free_distances(scene.navigable, scene.origin,
                                        self.env.config.grid_resolution, pose[:2], pose[2])
        return waypoints.target_heatmap(free)

    def observe(self, params, scene, pose: jax.Array):
        """The panorama at `pose`: its features (pano [d], angular [A, d]) and the candidate
        waypoints (world xy [K, 2], mask [K], world heading [K])."""
        obs = self.env.render_pose(scene, pose)
        pano, ang = etp.encode_panorama(params, self.policy_cfg, obs["rgb"], obs["depth"])
        angle, dist, mask = waypoints.candidates(self.heatmap(scene, pose, obs["depth"]),
                                                 self.cfg.waypoint_threshold)
        xy = waypoints.to_world(pose[:2], pose[2], angle, dist)
        return pano, ang, xy, mask, pose[2] + angle

    # --- teachers ---------------------------------------------------------------------------

    def teacher(self, ep: Episode, m: TopoMap, here: jax.Array, visited_xy: jax.Array,
                n_visited: jax.Array, reference: jax.Array, reference_len: jax.Array):
        """The teacher's choice [] i32 (0 STOP, i + 1 ghost i) at a decision."""
        res = self.env.config.grid_resolution
        ghosts = topo_map.ghost_mask(m)
        d_here = geodesic.lookup(ep.geodesic, ep.scene.origin, res, here)
        if self.cfg.teacher == "geodesic":
            d_node = jax.vmap(lambda p: geodesic.lookup(ep.geodesic, ep.scene.origin, res, p))(
                m.pos)  # [N]
            best = jnp.argmin(jnp.where(ghosts, d_node, jnp.inf))
        else:
            def score(p):
                path = visited_xy.at[n_visited].set(p)  # [D + 1, 2]
                path3 = jnp.concatenate([path, jnp.zeros_like(path[:, :1])], -1)
                return metrics.ndtw(path3, n_visited + 1, reference, reference_len)

            best = jnp.argmax(jnp.where(ghosts, jax.vmap(score)(m.pos), -jnp.inf))
        stop = (d_here <= self.cfg.stop_distance) | ~jnp.any(ghosts)
        return jnp.where(stop, 0, best + 1).astype(jnp.int32)

    # --- low-level control ------------------------------------------------------------------

    def walk(self, state: State, m: TopoMap, next_hop: jax.Array, target: jax.Array,
             turn_only: jax.Array, teleport: bool) -> State:
        """Reaches node `target` (a slot index) along the map's shortest path (`next_hop` [N, N]
        of `topo_map.shortest_paths(m)`) with FORWARD/TURN actions (at most
        `low_level_steps`), or turns in place when `turn_only`."""
        cfg = self.cfg
        src = jnp.maximum(m.current, 0)
        nodes, length = topo_map.path_to(next_hop, src, target, cfg.max_hops)  # [H], []
        length = jnp.where(length < 0, 0, length)
        if teleport:
            goal = m.pos[target]
            delta = goal - state.data.qpos[:2]
            heading = jnp.arctan2(delta[1], delta[0])
            moved = self.env.teleport(state, goal, heading)
            turned = self._turn_in_place(state)
            return jax.tree.map(lambda t, mv: jnp.where(turn_only, t, mv), turned, moved)
        tol = math.radians(cfg.turn_tolerance_deg)

        def body(carry, _):
            st, hop, turns = carry
            xy, yaw = st.data.qpos[:2], st.data.qpos[2]
            goal = m.pos[nodes[jnp.minimum(hop, cfg.max_hops - 1)]]
            hop = hop + (jnp.linalg.norm(goal - xy) < cfg.arrive_distance)
            goal = m.pos[nodes[jnp.minimum(hop, cfg.max_hops - 1)]]
            err = _wrap(jnp.arctan2(goal[1] - xy[1], goal[0] - xy[0]) - yaw)
            act = jnp.where(jnp.abs(err) > tol, jnp.where(err > 0, TURN_LEFT, TURN_RIGHT),
                            FORWARD)
            act = jnp.where(turn_only, TURN_LEFT, act).astype(jnp.int32)
            go = jnp.where(turn_only, turns < cfg.no_candidate_turns, hop < length) & ~st.done
            nxt = self.env.step(st, act)
            st = jax.tree.map(lambda a, b: jnp.where(go, b, a), st, nxt)
            return (st, hop, turns + go.astype(jnp.int32)), None

        (state, _, _), _ = jax.lax.scan(body, (state, jnp.int32(0), jnp.int32(0)), None,
                                        length=cfg.low_level_steps)
        return state

    def _turn_in_place(self, state: State) -> State:
        for _ in range(self.cfg.no_candidate_turns):
            state = self.env.step(state, jnp.int32(TURN_LEFT))
        return state

    # --- one episode ------------------------------------------------------------------------

    def episode(self, params, ep: Episode, tokens: jax.Array, reference: jax.Array,
                reference_len: jax.Array, ratio: jax.Array, key: jax.Array, greedy: bool,
                teleport: bool) -> tuple[Decisions, State]:
        """One episode: `max_decisions` decisions, the executed choice the teacher's with
        probability `ratio`, else the policy's (argmax if `greedy`, else a sample)."""
        cfg, pc = self.cfg, self.policy_cfg
        d_max = cfg.max_decisions
        k_reset, k_steps = jax.random.split(key)
        state = self.env.reset(k_reset, ep)
        instruction = etp.encode_instruction(params, pc, tokens)
        n_cols = etp.NUM_VIEWS * (self.env.config.camera.width // pc.total_stride)  # A
        carry0 = dict(
            state=state, map=topo_map.empty(pc.max_nodes),
            memory=etp.Memory.empty(pc, d_max, n_cols),
            visited=jnp.zeros((d_max + 1, 2), jnp.float32))

        def body(c, x):
            d, k = x
            st, m = c["state"], c["map"]
            pose = st.data.qpos
            active = ~st.done
            pano, ang, cand_xy, cand_mask, heading = self.observe(params, ep.scene, pose)
            memory = c["memory"].write(d, pano, ang, pose[2])
            m_new = topo_map.localize(m, pose[:2], d)
            m_new = topo_map.add_ghosts(m_new, cand_xy, cand_mask, d, heading)
            m = jax.tree.map(lambda a, b: jnp.where(active, b, a), m, m_new)
            visited = c["visited"].at[d].set(pose[:2])
            dist, next_hop = topo_map.shortest_paths(m)  # once per decision: policy and walk
            logits = etp.logits(params, pc, instruction, memory, m, pose,
                                etp.current_graph_dist(m, dist))
            teach = self.teacher(ep, m, pose[:2], visited, d + 1, reference, reference_len)
            k_sample, k_mix = jax.random.split(k)
            own = (jnp.argmax(logits) if greedy
                   else jax.random.categorical(k_sample, logits)).astype(jnp.int32)
            choice = jnp.where(jax.random.uniform(k_mix) < ratio, teach, own)
            no_ghost = ~jnp.any(topo_map.ghost_mask(m))
            choice = jnp.where(no_ghost, 0, choice)  # recorded as STOP, executed as a turn
            stop = (choice == 0) & ~no_ghost
            stopped = self.env.step(st, jnp.int32(STOP))
            walked = self.walk(st, m, next_hop, jnp.maximum(choice - 1, 0), no_ghost, teleport)
            nxt = jax.tree.map(lambda a, b: jnp.where(stop, a, b), stopped, walked)
            nxt = jax.tree.map(lambda a, b: jnp.where(active, b, a), st, nxt)
            rec = dict(pose=pose, map=m, teacher=teach, action=choice,
                       mask=active & ~no_ghost, no_candidates=active & no_ghost)
            return dict(state=nxt, map=m, memory=memory, visited=visited), rec

        keys = jax.random.split(k_steps, d_max)
        c, rec = jax.lax.scan(body, carry0, (jnp.arange(d_max, dtype=jnp.int32), keys))
        final = c["state"]
        forced = ~final.done
        if cfg.force_stop:
            final = self.env.step(final, jnp.int32(STOP))
        # the evaluation's per-episode records say which STOPs were forced (rollouts.py)
        final = final.replace(info={**final.info, "forced_stop": forced & cfg.force_stop})
        return Decisions(pose=rec["pose"], map=rec["map"], teacher=rec["teacher"],
                         action=rec["action"], mask=rec["mask"],
                         no_candidates=rec["no_candidates"], end_pose=final.data.qpos,
                         forced_stop=forced & cfg.force_stop, dropped=c["map"].dropped), final

    # --- Stage 3 ----------------------------------------------------------------------------

    def decision_logits(self, params, scene, tokens: jax.Array, dec: Decisions) -> jax.Array:
        """Teacher-forced replay of one episode's decisions: logits [D, N + 1] from the
        re-rendered panoramas at the recorded poses and the recorded maps."""
        pc = self.policy_cfg
        obs = jax.lax.stop_gradient(jax.vmap(lambda q: self.env.render_pose(scene, q))(dec.pose))
        pano, ang = etp.encode_panorama(params, pc, obs["rgb"], obs["depth"])  # [D, d], [D, A, d]
        memory = etp.Memory(pano=pano, angular=ang, yaw=dec.pose[:, 2])
        instruction = etp.encode_instruction(params, pc, tokens)
        return jax.vmap(lambda m, pose: etp.logits(
            params, pc, instruction, memory, m, pose, etp.current_graph_dist(m)))(
                dec.map, dec.pose)


def etp_loss(agent: ETPAgent, params, batch: ETPBatch):
    """(L, metrics): Eq. 7 over decisions, the mean over entries of lam * per-entry CE (the
    CE averaged over the entry's real decisions); expert entries supervised by the teacher,
    hindsight entries by their executed choices under I_H."""
    logits = jax.vmap(agent.decision_logits, in_axes=(None, 0, 0, 0))(
        params, batch.episodes.scene, batch.tokens, batch.decisions)  # [B, D, N + 1]
    mask = batch.decisions.mask.astype(jnp.float32)  # [B, D]
    logp = jax.nn.log_softmax(logits, -1)
    ce = -jnp.take_along_axis(logp, batch.target[..., None], -1)[..., 0]  # [B, D]
    per = jnp.sum(ce * mask, -1) / jnp.maximum(mask.sum(-1), 1.0)  # [B]
    n = batch.lam.shape[0]
    loss = jnp.sum(batch.lam * per) / n
    real = batch.lam > 0
    exp_m, hind_m = real & ~batch.hindsight, real & batch.hindsight
    valid = mask * real[:, None]
    acc = jnp.sum((jnp.argmax(logits, -1) == batch.target) * valid) / jnp.maximum(valid.sum(), 1)
    return loss, {"loss": loss,
                  "expert_loss": jnp.sum(per * exp_m) / jnp.maximum(exp_m.sum(), 1),
                  "hindsight_loss": jnp.sum(per * hind_m) / jnp.maximum(hind_m.sum(), 1),
                  "accuracy": acc}


def make_rollout(agent: ETPAgent, greedy: bool = False, teleport: bool | None = None,
                 seeds: bool = False):
    """A jitted `rollout(params, episodes [B], tokens [B, L], reference [B, R, 3],
    reference_len [B], ratio [], key) -> (Decisions [B, ...], final State [B])`; with
    `seeds=True` a leading seed axis on everything but `ratio`."""
    teleport = agent.cfg.teleport if teleport is None else teleport

    def rollout(params, episodes, tokens, reference, reference_len, ratio, key):
        keys = jax.random.split(key, tokens.shape[0])
        ratio = jnp.asarray(ratio, jnp.float32)
        return jax.vmap(lambda e, t, r, rl, k: agent.episode(
            params, e, t, r, rl, ratio, k, greedy, teleport))(
            episodes, tokens, reference, reference_len, keys)

    fn = jax.vmap(rollout, in_axes=(0, 0, 0, 0, 0, None, 0)) if seeds else rollout
    return jax.jit(fn)


def make_update(agent: ETPAgent, optimizer: optax.GradientTransformation, seeds: bool = False):
    """A jitted `update(TrainState, ETPBatch) -> (TrainState, metrics)`, the state donated."""
    from phinav_jax.training.update import TrainState

    def update(state, batch: ETPBatch):
        grads, m = jax.grad(lambda p: etp_loss(agent, p, batch), has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        m["grad_norm"] = optax.tree_utils.tree_norm(grads)
        return TrainState(params=optax.apply_updates(state.params, updates),
                          opt_state=opt_state, step=state.step + 1), m

    return jax.jit(jax.vmap(update) if seeds else update, donate_argnums=(0,))
