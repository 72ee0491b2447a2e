"""The benchmark's configuration, its device and provenance, and the sweep over batch sizes that
every stage shares (one row per batch size, stopped at the first out-of-memory)."""

from __future__ import annotations

import dataclasses
import datetime
import os
from collections.abc import Callable

import jax

from phinav_jax import provenance
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim import bench

STAGES = ("env", "render", "rollout", "train", "pairs", "speaker", "tiaw", "phinav", "job")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    what: tuple[str, ...] = ("env",)
    device: str = "cpu"
    preset: str = "r2r"
    houses: int = 8
    batch_sizes: tuple[int, ...] = (1, 8, 64)
    max_batch: int = 1 << 16
    repeats: int = 5
    steps: int = 20
    views: str = "mono"
    caster: str = "house"
    render_casters: tuple[str, ...] = ("house", "fast", "mjx")  # JAX casters of the render stage
    camera: CameraConfig = CameraConfig()
    policy: str = "full"  # CMA size of the rollout/train stages (experiments/configs/common.py)
    data_dir: str = "data/small"  # the pairs stage: a built dataset (instructions, examples)
    budget_s: float = 600.0  # the pairs stage: seconds of collection per method (paper: 600)
    navclip_dir: str = "runs/navclip"  # the pairs stage's scorer (fixed lambda if absent)
    speakers: tuple[str, ...] = ("narrator", "learned")  # the pairs stage's Phi-Nav backends
    speaker_dir: str = "runs/speaker"  # the learned speaker (experiments/train_speaker.py)
    lvlm_model: str = ""  # the lvlm speaker's checkpoint (a local directory or hub id)
    speaker_workers: int = 0  # the narrator's processes (phinav.speaker_workers)
    landmark_workers: int = 0  # spaCy's processes (phinav.landmark_workers)
    speaker_batch: int = 32  # the learned speaker's requests per generation (phinav.speaker_batch)
    updates: int = 8  # the phinav stage: updates per DAgger iteration
    iterations: int = 2  # the phinav stage: timed DAgger iterations (after a compiling one)
    rollout_steps: int = 0  # the phinav stage: longest rollout (0: the preset config's)
    train_steps: int = 64  # T of a training batch (time steps per episode) in the train stage
    devices: tuple[int, ...] = (1,)  # rollout/train: device counts of the batch mesh (sharding.py)
    seed: int = 0
    out: str = "out/benchmarks.md"  # "-": printed only (the tables are printed anyway)
    json: str = "out/benchmarks.json"  # "-": the JSON on stdout
    command: str = ""
    # the job stage: experiments.train's config and extra flags (--config.* overrides)
    job_config: str = "experiments/configs/cma_dagger.py:tiny"
    job_args: tuple[str, ...] = ()
    # train stage: "batched" applies CMA's CNNs to all B x T frames before the recurrent scan
    # (training/update.py's replay); "scan" runs them inside it, step by step (the old replay)
    replay: str = "batched"

    @property
    def resolution(self) -> str:
        return f"{self.camera.width}x{self.camera.height}"


def select_device(device: str) -> None:
    """Forces the CPU backend for `cpu`; for `gpu`, fails unless JAX's default backend is a GPU."""
    if device == "cpu":
        os.environ["JAX_PLATFORMS"] = "cpu"
        jax.config.update("jax_platforms", "cpu")  # no effect once a backend is up: checked below
    platform = jax.devices()[0].platform
    want = "cpu" if device == "cpu" else "gpu"
    if platform != want:
        raise RuntimeError(f"--device={device} asked for a {want} backend but JAX runs on "
                           f"{platform} ({jax.devices()}); install jax[cuda] or pick --device=cpu")


def run_metadata(cfg: BenchConfig, pool: bench.EpisodePool) -> dict:
    """What produced the numbers: device, versions, commit, date, command and workload."""
    dev = jax.devices()[0]
    return {
        "device": dev.device_kind, "platform": dev.platform, "num_devices": jax.device_count(),
        **provenance.host(), "jax_version": jax.__version__,
        "commit": provenance.commit(dirty=True),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": cfg.command, "preset": cfg.preset,
        "houses": len(pool.houses), "budget": dataclasses.asdict(pool.budget),
        "geoms": pool.budget.total, "grid_shape": list(pool.grid_shape), "steps": cfg.steps,
        "repeats": cfg.repeats, "resolution": cfg.resolution, "views": cfg.views,
    }


def batches(cfg: BenchConfig) -> list[int]:
    return [b for b in sorted(cfg.batch_sizes) if b <= cfg.max_batch]


def oom_row(base: dict, err: BaseException) -> dict:
    print(f"  batch {base['batch']}: out of memory, stopping this stage ({type(err).__name__})")
    return {**base, "status": "OOM", "error": str(err).splitlines()[0][:300]}


def sweep(cfg: BenchConfig, base_of: Callable[[int], dict],
           measure: Callable[[int], dict]) -> list[dict]:
    """One row per batch size b: `base_of(b)` with `measure(b)`'s fields and status ok; the first
    out-of-memory error ends the sweep with an OOM row (larger batches would fail too)."""
    rows = []
    for b in batches(cfg):
        base = base_of(b)
        try:
            rows.append({**base, "status": "ok", **measure(b)})
        except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
            if not bench.is_out_of_memory(err):
                raise
            rows.append(oom_row(base, err))
            break
    return rows

