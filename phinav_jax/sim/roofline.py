"""The ray casters' roofline (issue 5, part 2): FLOPs and bytes per ray, counted from the code of
the intersection tests, against the device's peak arithmetic and memory bandwidth.

How the FLOPs are counted. One FLOP per f32 add, subtract, multiply, divide, sqrt, min, max, abs
or compare, as written in `house_caster.cast_house` and `render.cast_fast` (common subexpressions
that XLA merges counted once; `where` selects, boolean `&` and integer index arithmetic not
counted). Per ray and geom slot actually tested:

caster  primitive          FLOPs per ray-geom test
house   box (not a wall)   11  the z slab (2 mul, min, max, max, min), `near > 0`, `far >= near`,
                               `s > eps`, + the running-min compare
house   sphere             29  `roots` (closest approach 6, offset 6, discriminant 7, sqrt+max 2,
                               two roots 4, `disc >= 0` 1), 2 compares, the running min
house   capsule            63  side (`s / h`, z at the entry 2, abs, 2 compares: 6), two caps
                               (`roots` + compare + min: 28 each), the running min
house   ellipsoid          38  scaled direction 3, 1/|d|^2 6, closest approach 6, offset 6,
                               discriminant 7, sqrt+max 2, roots 4, 3 compares, the running min
fast    box                55  frame change of the direction (3x3: 15), 1/d with its 1e-12 guard
                               (12), two slab planes (12), min/max over axes (10), hit tests (4),
                               argmin/min over the slots (2)
fast    sphere, ellipsoid  53  frame change 15, scaling 6, a, b, c of the quadratic 16,
                               discriminant 3, sqrt+max 2, two roots 6, 3 compares, argmin/min 2
fast    capsule            89  frame change 15, the cylinder's quadratic and entry 26, two caps
                               (23 each), argmin/min 2

Per ray beside the tests, `house` spends 12 FLOPs on the pixel's setup (|d_xy|, |d|^2, its
inverse, the height ratio w with its guard, the distance threshold), 8 on the wall rule (s_top,
two compares, the three-way tie-break against the swept boxes) and 3 at the end; its per-column
work (2-D slabs: 23 per box slot and column, a capsule's side circle: 16, an ellipsoid's scaled
direction: 2) is divided by the image height. The geoms tested per ray by `house`: the used
non-wall boxes and the used spheres, capsules and ellipsoids, each type rounded up to its sweep
chunk (4); walls cost the per-pixel wall rule whatever their number, parked slots nothing. `fast`
tests every slot of the geom budget.

Bytes per ray: the compulsory traffic, a lower bound: the pixel's direction in the camera frame
(12 B, from the constant table), its distance and geom id out (8 B), and the scene's geom table
(pos 12 + xmat 36 + size 12 + semantic 4 = 64 B per slot) once per env and view, shared by its
H x W rays. The intermediates that XLA keeps in memory (the sweep's running nearest hit) are not
counted, so the achieved GB/s is a lower bound of the real traffic.

Peaks: NVIDIA's H100 datasheet (H100 SXM: 67 TFLOP/s FP32 without tensor cores, 3.35 TB/s HBM3;
H200 SXM: the same FP32, 4.8 TB/s HBM3e); a CPU's from /proc/cpuinfo as cores x clock x SIMD f32
lanes x 2 (FMA) x 2 FMA units per core (the units assumed, not in /proc/cpuinfo), its memory
bandwidth unknown ("n/a").
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from phinav_jax.scenes import catalogue as cat

# FLOPs per ray-geom test, by caster and primitive (box, sphere, capsule, ellipsoid): see above.
TEST_FLOPS = {"house": (11, 29, 63, 38), "fast": (55, 53, 89, 53)}
HOUSE_PIXEL_FLOPS = 12 + 8 + 3  # setup, the wall rule, the end
HOUSE_COLUMN_FLOPS = (23, 0, 16, 2)  # per slot and image column (box, sphere, capsule, ellipsoid)
FAST_PIXEL_FLOPS = 1  # the hit test at the end
SWEEP_CHUNK = 4  # `cast_house`'s default chunk
RAY_BYTES = 12 + 8  # direction in, distance and geom id out
GEOM_BYTES = 12 + 36 + 12 + 4  # geom_xpos, geom_xmat, geom_size, geom_semantic per slot

# (FP32 FLOP/s without tensor cores, memory bytes/s), NVIDIA's H100 / H200 datasheets (SXM).
GPU_PEAKS = {"H100": (67e12, 3.35e12), "H200": (67e12, 4.8e12)}
PEAK_SOURCE = {"gpu": "NVIDIA H100/H200 datasheet (SXM): FP32 non-tensor, HBM bandwidth",
               "cpu": "/proc/cpuinfo: cores x MHz x f32 SIMD lanes x 2 (FMA) x 2 FMA units "
                      "(assumed)"}


def geoms_tested(geom_semantic: np.ndarray, counts: tuple[int, int, int, int], caster: str,
                 chunk: int = SWEEP_CHUNK) -> np.ndarray:
    """Slots per primitive type (box, sphere, capsule, ellipsoid) that each ray of a scene with
    `geom_semantic` [G] (0: parked) tests: [4] int. `house`: used non-wall boxes and used quadrics,
    each rounded up to `chunk`; `fast`: every slot."""
    if caster == "fast":
        return np.asarray(counts, np.int64)
    if caster != "house":
        raise ValueError(f"no FLOP count for caster {caster!r}; expected house or fast")
    sem = np.asarray(geom_semantic)
    if sem.shape != (sum(counts),):
        raise ValueError(f"geom_semantic of shape {sem.shape} for {sum(counts)} slots {counts}")
    starts = np.concatenate([[0], np.cumsum(counts)])
    out = []
    for k in range(4):
        part = sem[starts[k]: starts[k + 1]]
        active = part > 0
        if k == 0:
            active &= part != cat.SEMANTIC_ID["wall"]
        n = int(active.sum())
        out.append(math.ceil(n / chunk) * chunk)
    return np.asarray(out, np.int64)


def flops_per_ray(tested: np.ndarray, counts: tuple[int, int, int, int], caster: str,
                  height: int) -> float:
    """FLOPs of one ray given the slots it tests per type (`geoms_tested`); `house` adds its
    per-pixel work and its per-column work over `height` rows."""
    tests = float(np.dot(np.asarray(tested, np.float64), TEST_FLOPS[caster]))
    if caster == "fast":
        return tests + FAST_PIXEL_FLOPS
    column = float(np.dot(np.asarray(counts, np.float64), HOUSE_COLUMN_FLOPS)) / height
    return tests + HOUSE_PIXEL_FLOPS + column


def bytes_per_ray(num_slots: int, rays_per_view: int) -> float:
    """Compulsory bytes of one ray: direction in, hit out, the geom table shared by a view."""
    return RAY_BYTES + GEOM_BYTES * num_slots / rays_per_view


def _cpu_peak() -> float | None:
    info = Path("/proc/cpuinfo")
    if not info.exists():
        return None
    mhz, flags = None, set()
    for line in info.read_text().splitlines():
        if line.startswith("cpu MHz") and mhz is None:
            mhz = float(line.split(":", 1)[1])
        elif line.startswith("flags") and not flags:
            flags = set(line.split(":", 1)[1].split())
    if mhz is None or not flags:
        return None
    lanes = 16 if "avx512f" in flags else 8 if "avx" in flags else 4 if "sse" in flags else 1
    fma = 2 if ("fma" in flags or "avx512f" in flags) else 1
    return (os.cpu_count() or 1) * mhz * 1e6 * lanes * fma * 2


def device_peaks(device_kind: str, platform: str) -> dict:
    """{"flops": FP32 FLOP/s or None, "bytes": bytes/s or None, "source": text} of a device."""
    if platform == "cpu":
        return {"flops": _cpu_peak(), "bytes": None, "source": PEAK_SOURCE["cpu"]}
    for name, (flops, bw) in GPU_PEAKS.items():
        if name in device_kind:
            return {"flops": flops, "bytes": bw, "source": PEAK_SOURCE["gpu"]}
    return {"flops": None, "bytes": None, "source": f"no peak figures for {device_kind!r}"}


def roofline(rays_per_s: float, flops: float, nbytes: float, peaks: dict) -> dict:
    """Achieved GFLOP/s and GB/s of a rate and their fractions of the peaks (None: unknown)."""
    gflops, gbs = rays_per_s * flops / 1e9, rays_per_s * nbytes / 1e9
    return {"gflops": gflops, "gbs": gbs,
            "flops_frac": None if not peaks["flops"] else gflops * 1e9 / peaks["flops"],
            "bytes_frac": None if not peaks["bytes"] else gbs * 1e9 / peaks["bytes"],
            "arith_intensity": flops / nbytes}
