"""Throughput of the batched env (env steps/s of jit(vmap(step)) inside a jitted `lax.scan`), of
the batched JAX ray caster against MuJoCo's C `mj_multiRay` on the same scenes, poses and rays,
of the Stage 1 training rollout with the CMA policy (steps/s) and of the training update
(re-render + teacher-forced replay + Adam: updates/s and samples/s).

  python -m experiments.benchmark --what=env,render --device=cpu --batch_sizes=1,4,16,64
  python -m experiments.benchmark --what=env --device=gpu --batch_sizes=1,64,512,4096 --views=pano
  python -m experiments.benchmark --what=rollout,train --device=gpu --batch_sizes=5,32,128
  python -m experiments.benchmark --what=rollout,train --device=gpu --batch_sizes=64 --devices=1,8
  python -m experiments.benchmark --what=speaker,tiaw,phinav --device=cpu --preset=tiny \
      --data_dir=data/tiny --batch_sizes=2,8 --width=16 --height=16 --speakers=narrator,learned

The Phi-Nav stages read a built dataset (--data_dir): `speaker`, instructions/s of each speaker
backend on recorded trajectories; `tiaw`, pairs/s of TIAW's scoring (spaCy, navclip, the jnp
`tiaw`); `phinav`, env-steps/s of whole DAgger iterations with the real Trainer, against issue 5's
GPU targets. The render stage adds the `house` and `fast` casters' roofline (`sim.roofline`).

Results replace this device's section in the Markdown file --out and its key in the JSON file
--json: by default out/benchmarks.md and out/benchmarks.json (git-ignored, under the current
directory); the tracked docs/benchmarks.md and docs/benchmarks.json change only when named, e.g.
--out=docs/benchmarks.md --json=docs/benchmarks.json. An existing --out that is not a benchmark
file (no "# Benchmarks" title) or --json that is not a JSON object is refused before anything
runs; either may be '-' for stdout only.

The package, bottom first: `harness` (BenchConfig, the device, provenance and the sweep over
batch sizes every stage shares), `output` (section keys, the Markdown and JSON files),
`tables` (each stage's Markdown table and notes), the stages `sim_stages` (env, render and its
roofline), `policy_stages` (rollout, train, pairs), `phinav_stages` (speaker, tiaw, phinav) and
`job`, then `runner` (the stage table, `run`, the flags) and `__main__`.
"""
