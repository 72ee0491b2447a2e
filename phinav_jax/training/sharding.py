"""Data parallelism with `jax.sharding`: one `Mesh` over a batch axis of the local (or, with
`jax.distributed`, all hosts') devices; the episode axis of the Stage 1 rollouts and of the
Stage 3 update batches is split over it, parameters and optimizer state are replicated, and the
compiler averages the gradients (the loss is a mean over the sharded batch). The Stage 2 rows a
host's speaker handles are `process_rows`. See docs/multi_gpu.md.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


@dataclasses.dataclass(frozen=True)
class MeshConfig:
    """`--config.mesh.*`: how many devices share the batch axis."""

    devices: int = 1  # 1: one device, no mesh (the plain single-device programs); 0: all devices
    axis: str = "batch"  # the mesh axis name the batch axis is sharded over
    distributed: bool = False  # experiments/train.py calls jax.distributed.initialize() first

    def __post_init__(self):
        if self.devices < 0:
            raise ValueError(f"mesh.devices must be >= 0 (0: all devices), got {self.devices}")


def make_mesh(cfg: MeshConfig) -> Mesh | None:
    """A 1-D mesh named `cfg.axis` over the first `cfg.devices` devices (all for 0), or None for
    one device (then nothing is sharded and every program is the single-device one)."""
    if cfg.devices == 1:
        return None
    devices = jax.devices()
    n = len(devices) if cfg.devices == 0 else cfg.devices
    if n > len(devices):
        raise ValueError(f"mesh.devices = {cfg.devices} but only {len(devices)} devices are "
                         f"visible ({devices[0].platform})")
    if jax.process_count() > 1 and n != len(devices):
        raise ValueError(f"mesh.devices = {cfg.devices}: with {jax.process_count()} processes "
                         f"the mesh spans all {len(devices)} devices (use mesh.devices=0)")
    return Mesh(np.asarray(devices[:n]), (cfg.axis,))


def mesh_size(mesh: Mesh | None) -> int:
    return 1 if mesh is None else mesh.size


def check_divisible(mesh: Mesh | None, **fields: int) -> None:
    """A clear error for a batch size (`field=value`, e.g. `trainer.collect_batch=30`) that the
    mesh's device count does not divide."""
    n = mesh_size(mesh)
    for name, value in fields.items():
        if value % n:
            raise ValueError(f"{name} = {value} is not divisible by the {n} devices of the mesh "
                             f"(mesh.devices); pick a multiple of {n}")


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (parameters, optimizer state, keys, metrics)."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh, batch_axis: int) -> NamedSharding:
    """Axis `batch_axis` split over the mesh (1 for the seed-stacked [K, B, ...] arrays)."""
    return NamedSharding(mesh, PartitionSpec(*([None] * batch_axis), mesh.axis_names[0]))


def put(tree, sharding: NamedSharding):
    """`tree`'s leaves on the mesh with `sharding`, in explicit transfers. With several processes
    each host passes the same global value and keeps only the shards its devices own."""

    def leaf(x):
        if jax.dtypes.issubdtype(getattr(x, "dtype", None), jax.dtypes.prng_key):
            return jax.random.wrap_key_data(leaf(jax.random.key_data(x)),
                                            impl=jax.random.key_impl(x))
        if jax.process_count() == 1:
            return jax.device_put(x, sharding)
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda i: x[i])

    return jax.tree.map(leaf, tree)


def to_host(x) -> np.ndarray:
    """The whole of a (possibly sharded) array as numpy, gathered from every host if needed."""
    if jax.process_count() == 1 or getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    if x.is_fully_replicated:
        return np.asarray(x.addressable_data(0))
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


# --- Stage 2 per host -----------------------------------------------------------------------


def row_blocks(n: int, count: int) -> list[np.ndarray]:
    """The rows 0..n-1 in `count` contiguous blocks, the first `n % count` one row longer."""
    if count < 1:
        raise ValueError(f"process count must be >= 1, got {count}")
    return np.array_split(np.arange(n), count)


def process_rows(n: int, index: int | None = None, count: int | None = None) -> np.ndarray:
    """The rows of a chunk of `n` trajectories that process `index` of `count` (by default this
    process of `jax.process_count()`) hands to its hindsight speaker: all rows on one host."""
    index = jax.process_index() if index is None else index
    count = jax.process_count() if count is None else count
    if not 0 <= index < count:
        raise ValueError(f"process index {index} outside 0..{count - 1}")
    return row_blocks(n, count)[index]


def pad_rows(local: np.ndarray, n: int, count: int) -> np.ndarray:
    """A process's block (its `process_rows`) padded with zeros to the longest block's length,
    so that every process contributes the same shape to an all-gather."""
    m = -(-n // count)
    pad = np.zeros((m - len(local), *local.shape[1:]), local.dtype)
    return np.concatenate([local, pad])


def assemble_rows(gathered: np.ndarray, n: int) -> np.ndarray:
    """All `n` rows, in order, from the padded blocks of every process `gathered` [count, m, ...]
    (the inverse of `process_rows` + `pad_rows`)."""
    blocks = row_blocks(n, gathered.shape[0])
    return np.concatenate([g[: len(b)] for g, b in zip(gathered, blocks)])


def allgather_rows(local: np.ndarray, n: int) -> np.ndarray:
    """Every process's Stage 2 rows (`local`: this process's `process_rows(n)` of them) as the
    whole chunk [n, ...], identical on every host (so every host's buffer stays the same)."""
    count = jax.process_count()
    if count == 1:
        return local
    from jax.experimental import multihost_utils

    gathered = multihost_utils.process_allgather(pad_rows(local, n, count))  # [count, m, ...]
    return assemble_rows(np.asarray(gathered), n)
