"""The panoramic topological agent (the ETPNav setting, An et al. 2024) with scheduled sampling:
4-view RGB-D panoramas at every decision, waypoints from `experiments/train_waypoints.py`, a
topological map, the cross-modal graph policy, low-level FORWARD/TURN control between nodes,
ETPNav's teacher ratio 0.75^(k+1) stepping every `decay_every` updates.

  python -m experiments.train_waypoints --data_dir=data/small --out=runs/waypoints --width=32 \
      --height=32
  python -m experiments.train --config=experiments/configs/etp_scheduled_sampling.py \
      --workdir=runs/etp_ss
"""

import ml_collections

from experiments.configs.common import base_config

# Per size: env width, policy, the decision loop, the trainer.
POLICY = {
    "tiny": dict(embed_dim=16, hidden=32, heads=2, mlp_ratio=2, text_layers=1, graph_layers=2,
                 rgb_channels=(8, 16), depth_channels=(4, 8), kernel_sizes=(3, 3),
                 strides=(2, 2), max_nodes=16),
    "small": dict(embed_dim=64, hidden=128, heads=4, mlp_ratio=2, text_layers=2, graph_layers=2,
                  rgb_channels=(16, 32, 32), depth_channels=(8, 16, 16), kernel_sizes=(8, 4, 3),
                  strides=(4, 2, 1), max_nodes=48),
    "r2r": dict(embed_dim=128, hidden=256, heads=4, mlp_ratio=4, text_layers=2, graph_layers=2,
                rgb_channels=(32, 64, 64), depth_channels=(16, 32, 32), kernel_sizes=(8, 4, 3),
                strides=(4, 2, 1), max_nodes=64),
}
AGENT = {
    "tiny": dict(max_decisions=5, max_hops=6, low_level_steps=16, waypoints="heuristic"),
    "small": dict(max_decisions=12, max_hops=8, low_level_steps=24, waypoints="learned"),
    "r2r": dict(max_decisions=15, max_hops=8, low_level_steps=24, waypoints="learned"),
}
TRAINER = {  # updates, batch_size (episodes per update), decay_every
    "tiny": (4, 4, 2),
    "small": (150, 16, 25),
    "r2r": (1000, 32, 150),
}


def get_config(size: str = "small"):
    c = base_config(size)
    c.name = "etp_scheduled_sampling"
    c.agent = "etp"
    c.env.views = "pano"
    c.policy = ml_collections.ConfigDict(POLICY[size])
    c.etp = ml_collections.ConfigDict(dict(
        AGENT[size], arrive_distance=0.2, turn_tolerance_deg=7.5, no_candidate_turns=6,
        waypoint_threshold=0.5, teacher="geodesic", stop_distance=1.0,
        teleport=False,  # True: training rollouts jump between nodes (ETPNav's back_algo)
        force_stop=True, waypoint_dir="runs/waypoints"))
    updates, batch, decay = TRAINER[size]
    c.trainer.algorithm = "scheduled_sampling"
    c.trainer.updates = updates
    c.trainer.batch_size = batch
    c.trainer.collect_batch = batch
    c.trainer.decay_every = decay
    c.trainer.lr = 1e-4 if size == "r2r" else 3e-4
    return c
