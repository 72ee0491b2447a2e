"""Trains the waypoint predictor of the panoramic topological agent (ETPNav, An et al. 2024;
`phinav_jax.policy.waypoints`) on random navigable poses of a dataset's train houses.

  python -m experiments.train_waypoints --data_dir=data/small --out=runs/waypoints \
      [--width=32 --height=32 --steps=2000 --batch_size=32 --lr=3e-3 --seed=0]

Renders `--pool_size` random poses (uniform navigable cells, random yaw) of the train split's
houses with the 4-view panorama, trains the circular 1-D CNN on the open-direction targets of their
free distances, then renders `--eval_poses` random poses of the val_unseen houses and prints the
recall and precision of the candidates (NMS of the heatmap) of the trained predictor, of the
untrained one and of the depth-only heuristic (the same target rule and NMS on free distances
estimated geometrically from the depth, no learning). Writes OUT/waypoints.msgpack,
OUT/waypoints_config.json (`phinav_jax.policy.waypoints.load` reads them back) and OUT/metrics.json.
With --share < 1 the train poses are drawn in the houses that share of the expert episodes visits
(the agent's subset: `experiments.expert_share`), recorded in OUT/expert_share.json.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
from absl import app, flags

from experiments import expert_share
from experiments.cli import main_for
from phinav_jax.data.dataset import load_split
from phinav_jax.data.expert_share import houses_of
from phinav_jax.data.r2r_format import DatasetError, write_report
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.policy import waypoints
from phinav_jax.sim.env import EnvConfig, NavEnv

_DATA = flags.DEFINE_string("data_dir", None, "A dataset built by experiments.build_dataset.")
_OUT = flags.DEFINE_string("out", None, "Folder for the model and metrics.json.")
_STEPS = flags.DEFINE_integer("steps", 2000, "Training steps.")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the initial params, the poses and the batches.")
_WIDTH = flags.DEFINE_integer("width", 32, "Width of each panorama view (pixels).")
_HEIGHT = flags.DEFINE_integer("height", 32, "Height of each panorama view (pixels).")
_BATCH = flags.DEFINE_integer("batch_size", 32, "Poses per step.")
_LR = flags.DEFINE_float("lr", 3e-3, "Adam learning rate.")
_POOL = flags.DEFINE_integer("pool_size", 4096, "Random train poses rendered for training.")
_EVAL = flags.DEFINE_integer("eval_poses", 1024, "Random val_unseen poses rendered for the "
                             "evaluation.")
_THRESHOLD = flags.DEFINE_float("threshold", 0.5, "Heatmap threshold of the candidates.")
flags.mark_flags_as_required(["data_dir", "out"])

EVAL_SPLIT = "val_unseen"


def check_flags() -> None:
    if not Path(_DATA.value).is_dir():
        raise DatasetError(f"--data_dir={_DATA.value!r}: folder not found")
    for name, value in (("steps", _STEPS.value), ("width", _WIDTH.value),
                        ("height", _HEIGHT.value), ("batch_size", _BATCH.value),
                        ("pool_size", _POOL.value), ("eval_poses", _EVAL.value)):
        if value < 1:
            raise app.UsageError(f"--{name}={value}: must be >= 1")
    if _LR.value <= 0:
        raise app.UsageError(f"--lr={_LR.value}: must be > 0")
    if not 0.0 < _THRESHOLD.value < 1.0:
        raise app.UsageError(f"--threshold={_THRESHOLD.value}: must be in (0, 1)")


def format_metrics(name: str, m: dict[str, float]) -> str:
    return (f"  {name:<22} recall {m['recall']:.3f}  precision {m['precision']:.3f}  "
            f"({m['candidates']:.2f} candidates, {m['targets']:.2f} true waypoints per pose)")


def run() -> dict:
    check_flags()
    t0 = time.time()
    full = load_split(_DATA.value, "train")
    share_split = expert_share.from_flags(full)  # --share: the agent's subset of the episodes
    train_split = houses_of(share_split)  # random poses of the houses it visits
    eval_split = load_split(_DATA.value, EVAL_SPLIT)
    m = train_split.manifest
    camera = CameraConfig(_WIDTH.value, _HEIGHT.value, camera_height=m.camera.camera_height)
    env = NavEnv(m.budget, EnvConfig(views="pano", camera=camera, semantic=False,
                                     grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    key = jax.random.key(_SEED.value)
    k_train, k_eval = jax.random.split(key)
    k_init, k_pool, k_batch = jax.random.split(k_train, 3)
    config = waypoints.WaypointConfig(rows=min(_HEIGHT.value, 16))
    tc = waypoints.TrainConfig(steps=_STEPS.value, batch_size=_BATCH.value, lr=_LR.value,
                               pool_size=_POOL.value)
    pool = waypoints.render_pool(train_split, env, tc.pool_size, k_pool, tc.render_chunk)
    eval_pool = waypoints.render_pool(eval_split, env, _EVAL.value, k_eval, tc.render_chunk)
    render_s = time.time() - t0
    print(f"rendered {tc.pool_size} train poses ({len(train_split.houses)} houses) and "
          f"{_EVAL.value} {EVAL_SPLIT} poses ({len(eval_split.houses)} houses), 4 views of "
          f"{_WIDTH.value}x{_HEIGHT.value}, in {render_s:.1f} s")
    t1 = time.time()
    params = waypoints.train(train_split, env, config, tc, k_train, pool=pool)
    train_s = time.time() - t1
    print(f"trained {tc.steps} steps in {train_s:.1f} s "
          f"({waypoints.num_params(params)} parameters)")
    out = Path(_OUT.value)
    waypoints.save(out, params, config)  # before the evaluation: a cut run keeps its model
    expert_share.record(out, share_split, len(full))
    untrained = waypoints.init(config, k_init)
    th = _THRESHOLD.value
    results = {
        EVAL_SPLIT: {
            "trained": waypoints.evaluate(params, config, eval_pool, th),
            "untrained": waypoints.evaluate(untrained, config, eval_pool, th),
            "depth_heuristic": waypoints.evaluate(None, config, eval_pool, th),
        },
        "train": {"trained": waypoints.evaluate(params, config, pool, th)},
    }
    for split, rows in results.items():
        print(f"{split} (random poses):")
        for name, met in rows.items():
            print(format_metrics(name, met))
    report = {
        "data_dir": _DATA.value, "seed": _SEED.value, "frame_size": [_HEIGHT.value, _WIDTH.value],
        "threshold": th, "eval_poses": _EVAL.value, "config": config.to_json(),
        "train_config": dataclasses.asdict(tc), "render_s": round(render_s, 1),
        "train_s": round(train_s, 1), "wall_s": round(time.time() - t0, 1),
        "device": jax.devices()[0].device_kind, "metrics": results,
    }
    write_report(out / "metrics.json", report)
    print(f"wrote {out / waypoints.PARAMS_FILE}, {out / waypoints.CONFIG_FILE} and "
          f"{out / 'metrics.json'} ({time.time() - t0:.1f} s in all)")
    return report


main = main_for(run)


if __name__ == "__main__":
    app.run(main)
