"""The update's frames/s (issue 41): the per-update program (`make_update`, a host-assembled
batch per call, what `experiments.benchmark --what=train` times) against the epoch program
(`make_epoch`, C updates per call reading a device-resident buffer), float32 against bfloat16,
one seed against S vmapped seeds, with each update's matrix-product FLOPs
(`training.cost.matmul_flops`), XLA's own count and the achieved fraction of the H100's peaks.

    PYTHONPATH=. python scripts/bench_epoch.py --data_dir=data/small [--batch=32,256] [--steps=200]
        [--dtypes=float32,bfloat16] [--seeds=1,10] [--chunk=16] [--repeats=3] [--policy=full]
        [--json=$OUT/bench_epoch.json]

The buffer holds synthetic entries (poses within 0.5 m of the train episodes' starts, random
actions, all steps valid): the render's cost is the scene's, not the path's. A frame is one
re-rendered pose replayed (B x T per update and seed). The per-update rows include the host's
batch assembly and transfer (`Buffer.take`, `episode_batch`, `device_put`) and a metrics read
per update, as the DAgger loop did before the epoch program; `update_only` times the compiled
update alone on a batch already on the device (the benchmark's figure).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from phinav_jax.data.dataset import load_split
from phinav_jax.policy import cma
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training import cost
from phinav_jax.training.buffer import Buffer, DeviceBuffer
from phinav_jax.training.rollout import Trajectory
from phinav_jax.training.trainer import cma_policy
from phinav_jax.training.update import (
    Batch,
    LossConfig,
    SceneTable,
    init_train_state,
    make_epoch,
    make_update,
)


def synthetic_buffer(train, n: int, steps: int, rng: np.random.Generator) -> Buffer:
    buf = Buffer.empty(n, steps, train.instruction_tokens.shape[1])
    ep = rng.integers(0, len(train), n).astype(np.int32)
    xy = train.start_position[ep][:, None, :2] + rng.uniform(-0.5, 0.5, (n, steps, 2))
    yaw = rng.uniform(-np.pi, np.pi, (n, steps, 1))
    buf.add(ep, train.instruction_tokens[ep], Trajectory(
        pose=np.concatenate([xy, yaw], -1).astype(np.float32),
        action=rng.integers(0, 4, (n, steps)).astype(np.int32),
        expert_action=rng.integers(0, 4, (n, steps)).astype(np.int32),
        mask=np.ones((n, steps), bool), progress=rng.uniform(0, 1, (n, steps)).astype(np.float32)))
    return buf


def host_batch(train, bufs: list[Buffer], rows: np.ndarray) -> Batch:
    """[S, B, ...] of each seed's rows, assembled on the host and put on the device."""
    e = [b.take(r) for b, r in zip(bufs, rows)]
    s = {k: np.stack([d[k] for d in e]) for k in e[0]}
    return jax.device_put(Batch(
        episodes=train.episode_batch(s["episode_index"]), tokens=s["tokens"], pose=s["pose"],
        action=s["action"], expert_action=s["expert_action"], mask=s["mask"],
        progress=s["progress"], lam=s["lam"], kind=s["kind"]))


def timed(fn, repeats: int) -> float:
    fn()  # compile and warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data_dir", required=True)
    ap.add_argument("--batch", default="32,256")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--dtypes", default="float32,bfloat16")
    ap.add_argument("--seeds", default="1,10")
    ap.add_argument("--chunk", type=int, default=16, help="updates per epoch-program call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--policy", default="full", choices=["full", "tiny"])
    ap.add_argument("--flops_only", action="store_true",
                    help="print each update's matrix-product FLOPs (traced, not compiled or run)")
    ap.add_argument("--json", default="")
    args = ap.parse_args()

    train = load_split(args.data_dir, "train")
    env_cfg = EnvConfig(camera=CameraConfig(args.resolution, args.resolution), semantic=False)
    env = NavEnv(train.manifest.budget, env_cfg, agent_radius=train.manifest.agent_radius)
    base = (cma.CMAConfig(vocab_size=len(train.vocab)) if args.policy == "full"
            else cma.CMAConfig.tiny(vocab_size=len(train.vocab)))
    optimizer, loss_cfg = optax.adam(2.5e-4), LossConfig()
    table = jax.device_put(SceneTable(scenes=train.scenes, scene_index=train.scene_index))
    device = jax.devices()[0]
    print(f"device {device.device_kind}; jax {jax.__version__}", flush=True)
    rows_out = []
    for dtype in args.dtypes.split(","):
        policy_cfg = dataclasses.replace(base, dtype=dtype)
        policy = cma_policy(policy_cfg)
        for seeds in map(int, args.seeds.split(",")):
            for b in map(int, args.batch.split(",")):
                rng = np.random.default_rng(0)
                n = b * args.chunk
                bufs = [synthetic_buffer(train, n, args.steps, rng) for _ in range(seeds)]
                params = [cma.init(policy_cfg, jax.random.key(s),
                                   (args.resolution, args.resolution)) for s in range(seeds)]
                params = jax.tree.map(lambda *x: jnp.stack(x), *params)

                def fresh():
                    return jax.vmap(lambda p: init_train_state(p, optimizer))(
                        jax.tree.map(jnp.copy, params))  # the updates donate their state

                order = np.stack([rng.permutation(n).reshape(args.chunk, b)
                                  for _ in range(seeds)], 1).astype(np.int32)  # [C, S, B]
                frames = b * args.steps * seeds
                row = {"dtype": dtype, "seeds": seeds, "batch": b, "steps": args.steps,
                       "chunk": args.chunk, "device": device.device_kind}

                update = make_update(env, policy, optimizer, loss_cfg, seeds=True)
                holder = {"state": fresh()}
                batch0 = host_batch(train, bufs, order[0])
                flops = cost.matmul_flops(update, holder["state"], batch0) / seeds
                if args.flops_only:
                    row.update(matmul_flops_per_update_per_seed=flops,
                               matmul_flops_per_frame=flops / (b * args.steps))
                    print(json.dumps(row), flush=True)
                    rows_out.append(row)
                    continue

                def per_update_host():
                    for u in range(args.chunk):
                        holder["state"], m = update(holder["state"],
                                                    host_batch(train, bufs, order[u]))
                        float(m["loss"][0])  # the loop's metrics read per update

                def update_only():
                    holder["state"], m = jax.block_until_ready(update(holder["state"], batch0))

                t_host = timed(per_update_host, args.repeats) / args.chunk
                t_only = timed(update_only, args.repeats)
                xla = cost.xla_cost(update, holder["state"], batch0)
                del update, batch0

                epoch = make_epoch(env, policy, optimizer, loss_cfg, seeds=True)
                dev = DeviceBuffer.of(bufs)
                valid = np.ones(args.chunk, bool)
                holder["state"] = fresh()

                def epoch_call():
                    holder["state"], m = epoch(holder["state"], dev, table, order, valid)
                    np.asarray(m["loss"])

                t_epoch = timed(epoch_call, args.repeats) / args.chunk
                for name, t in (("per_update_host", t_host), ("update_only", t_only),
                                ("epoch_program", t_epoch)):
                    row[f"{name}_frames_per_s"] = frames / t
                    row[f"{name}_s_per_update"] = t
                row.update(matmul_flops_per_update_per_seed=flops,
                           xla_flops_per_update=xla["flops"],
                           xla_bytes_per_update=xla["bytes_accessed"],
                           epoch_tflop_per_s=flops * seeds / t_epoch / 1e12,
                           **{f"epoch_frac_{p}": cost.peak_fraction(flops * seeds, t_epoch, p)
                              for p in cost.PEAKS})
                print(json.dumps(row), flush=True)
                rows_out.append(row)
                del epoch, dev, holder
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows_out, f, indent=1)


if __name__ == "__main__":
    main()
