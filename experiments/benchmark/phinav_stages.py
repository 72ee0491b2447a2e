"""The Phi-Nav stages on a built dataset (cfg.data_dir): instructions/s of each speaker, pairs/s
of TIAW's scoring (Eqs. 2-5), and env-steps/s of whole DAgger iterations with the real Trainer
against issue 5's GPU targets."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from experiments.benchmark.harness import BenchConfig, batches, oom_row, sweep
from experiments.benchmark.tables import cell
from phinav_jax.sim import bench
from phinav_jax.sim.env import EnvConfig, NavEnv


# Issue 5's GPU targets: CMA-DAgger rollouts plus updates end to end; Phi-Nav with the learned
# speaker, its pairs per second (TPS, APS).
PHINAV_TARGETS = {"baseline": (("env-steps/s", "env_steps_per_s", 30_000),),
                  "phinav/learned": (("APS", "aps", 35_000), ("TPS", "tps", 500))}


def _split(cfg: BenchConfig):
    """The train split of `cfg.data_dir` and an env of its geom budget at the bench's camera."""
    from phinav_jax.data.dataset import load_split

    train = load_split(cfg.data_dir, "train")
    m = train.manifest
    env = NavEnv(m.budget, EnvConfig(camera=cfg.camera, views=cfg.views, caster=cfg.caster,
                                     semantic=False), agent_radius=m.agent_radius)
    return train, env


def recorded_trajectories(train, b: int, max_steps: int, seed: int):
    """`b` recorded trajectories: ground-truth paths of the train split (episodes drawn without
    repeats, cycled past the split's size), cut at `max_steps`, as the rollout records them:
    episode ids [b] and pose [b, T, 3] f32, action [b, T] i32 (STOP at each path's end) and
    mask [b, T] bool, padded with the last pose."""
    import types

    from phinav_jax.data.poses import path_poses
    from phinav_jax.sim.env import STOP

    order = np.random.default_rng(seed).permutation(len(train))
    idx = order[np.arange(b) % len(train)]
    poses = [path_poses(train, int(i))[:max_steps] for i in idx]
    t = max(len(p) for p in poses)
    pose = np.zeros((b, t, 3), np.float32)
    action = np.full((b, t), STOP, np.int32)
    mask = np.zeros((b, t), bool)
    for k, (i, p) in enumerate(zip(idx, poses)):
        gt = train.gt[str(train.episodes[int(i)]["episode_id"])]["actions"]
        n = len(p)
        pose[k, :n], pose[k, n:] = p, p[-1]
        action[k, : n - 1] = np.asarray(gt, np.int32)[: n - 1]
        mask[k, :n] = True
    return idx, types.SimpleNamespace(pose=pose, action=action, mask=mask)


def _speaker_dir(cfg: BenchConfig, train, tmp: str) -> tuple[str, bool]:
    """(`cfg.speaker_dir`, True) if it holds a trained speaker, else (a folder in `tmp` holding a
    freshly initialised one of the preset's size at the bench's camera, False)."""
    from phinav_jax.speakers import learned

    if (Path(cfg.speaker_dir) / learned.PARAMS_FILE).exists():
        return cfg.speaker_dir, True
    size = cfg.preset if cfg.preset in ("tiny", "r2r") else "small"
    config = learned.SpeakerConfig.preset(size, len(train.vocab), views=cfg.views,
                                          image_shape=(cfg.camera.height, cfg.camera.width))
    out = str(Path(tmp) / "untrained_speaker")
    learned.save(out, learned.init(config, jax.random.key(cfg.seed)), config, train.vocab)
    return out, False


def _hindsight_stage(cfg: BenchConfig, train, env, speaker: str, speaker_dir: str,
                     score: bool = False):
    """The trainer's Stage 2 (`training.phinav.make_stage2`) with one speaker; TIAW with
    `cfg.navclip_dir` where `score` (else the fixed lambda 1)."""
    from phinav_jax.training import phinav
    from phinav_jax.training.hindsight import PhiNavConfig

    pc = PhiNavConfig(enabled=True, speaker=speaker, speaker_dir=speaker_dir,
                      navclip_dir=cfg.navclip_dir, lvlm_model=cfg.lvlm_model or "unused",
                      speaker_workers=cfg.speaker_workers,
                      landmark_workers=cfg.landmark_workers,
                      speaker_batch=cfg.speaker_batch,
                      **({} if score else {"scorer": "none", "lambda_mode": "fixed"}))
    return phinav.make_stage2(pc, train, env, train.instruction_tokens.shape[1])


def bench_speaker(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Instructions/s of each speaker backend of `cfg.speakers` (in context: each request with
    one expert example) on `batch` recorded trajectories of `cfg.data_dir`'s train split, through
    the trainer's own Stage 2 (`training.phinav.requests`, `speakers.base.speak`). A backend that
    reads pixels (learned, lvlm) gets both paths' frames re-rendered on the device first: that
    time (with the building of the requests) is reported apart from the generation's."""
    del pool
    from phinav_jax.speakers.base import SpeakStats, speak
    from phinav_jax.training import phinav

    train, env = _split(cfg)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for speaker in cfg.speakers:
            if speaker == "lvlm" and not cfg.lvlm_model:
                print("  speaker lvlm: skipped (no --lvlm_model)", flush=True)
                continue
            label, directory = speaker, cfg.speaker_dir
            if speaker == "learned":
                directory, trained = _speaker_dir(cfg, train, tmp)
                label = "learned" if trained else "learned (untrained)"
            elif speaker == "lvlm":
                label = f"lvlm ({Path(cfg.lvlm_model).name})"
            elif speaker == "narrator" and cfg.speaker_workers > 1:
                label = f"narrator ({cfg.speaker_workers} processes)"
            stage = _hindsight_stage(cfg, train, env, speaker, directory)

            def measure(b: int, stage=stage) -> dict:
                idx, traj = recorded_trajectories(train, b, cfg.train_steps, cfg.seed)
                stats = SpeakStats()

                def once(k: int):
                    rng = np.random.default_rng([cfg.seed, k])
                    t0 = time.perf_counter()
                    frames, steps = phinav.path_frames(stage, traj, idx)
                    requests = phinav.requests(stage, traj, idx, rng, frames, steps)
                    t1 = time.perf_counter()
                    texts = speak(stage.speaker, requests, rng, stats)
                    return t1 - t0, time.perf_counter() - t1, texts

                t0 = time.perf_counter()
                once(cfg.repeats)  # compiles the renderer and the sampling
                compile_s = time.perf_counter() - t0
                stats.requests = stats.failures = 0
                runs = [once(k) for k in range(cfg.repeats)]
                ctx, gen = [r[0] for r in runs], [r[1] for r in runs]
                words = [len(t.split()) for r in runs for t in r[2] if t]
                r = bench.rates(b, gen)
                total = b / float(np.median(np.add(ctx, gen)))
                print(f"  speaker {label:<22} batch {b:>5}: {r['median']:9.1f} instr/s "
                      f"generating, {total:9.1f} end to end (render+context "
                      f"{np.median(ctx):.3f} s, compile {compile_s:.1f} s)", flush=True)
                return {"rate_median": r["median"], "rate_min": r["min"], "unit": "instr/s",
                        "end_to_end_per_s": total, "render_s": float(np.median(ctx)),
                        "generate_s": float(np.median(gen)), "failures": stats.failures,
                        "requests": stats.requests, "words_mean": float(np.mean(words or [0])),
                        "frames": int(traj.pose.shape[1]), "renders": stage.speaker_needs.frames,
                        "compile_s": compile_s, "times_s": gen, "render_times_s": ctx}

            rows += sweep(cfg, lambda b, label=label: {
                "stage": "speaker", "views": cfg.views, "speaker": label, "batch": b,
                "resolution": cfg.resolution}, measure)
    return rows


def _navclip(cfg: BenchConfig, vocab_size: int):
    """(params, config, label): `cfg.navclip_dir`'s navclip, else an untrained one of the
    default architecture (`NavCLIPConfig`'s defaults)."""
    from phinav_jax.scoring import navclip

    if (Path(cfg.navclip_dir) / "navclip.msgpack").exists():
        params, config = navclip.load(cfg.navclip_dir)
        if config.vocab_size != vocab_size:
            raise ValueError(f"{cfg.navclip_dir}: navclip vocab_size {config.vocab_size} != the "
                             f"dataset's {vocab_size} ({cfg.data_dir})")
        return params, config, f"navclip D={config.embed_dim}"
    config = navclip.NavCLIPConfig(vocab_size=vocab_size)
    params = navclip.init(config, jax.random.key(cfg.seed), (cfg.camera.height, cfg.camera.width))
    return params, config, f"navclip (untrained) D={config.embed_dim}"


def make_encoder(navclip_config, chunk: int) -> Callable:
    """`encode(params, rgb [B,T,H,W,3] u8, sentence [B,L], marks [B,M,Lp]) -> (frame_emb
    [B,T,D], sentence_emb [B,D], landmark_emb [B,M,D])`: navclip's f and g, `chunk` trajectories
    at a time."""
    from phinav_jax.scoring import navclip

    def one(p, a):
        rgb, sentence, marks = a
        return (navclip.embed_frames(p, navclip_config, rgb),
                navclip.embed_text(p, navclip_config, sentence),
                navclip.embed_text(p, navclip_config, marks))

    return lambda p, rgb, sentence, marks: jax.lax.map(lambda a: one(p, a),
                                                       (rgb, sentence, marks), batch_size=chunk)


def bench_tiaw(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Pairs/s of TIAW's scoring stage (Eqs. 2-5) on `batch` recorded trajectories of
    `cfg.data_dir` with their instructions as I_H: spaCy's landmark nouns (parsed afresh each
    run), navclip's embeddings of the frames, sentences and landmarks (`make_encoder`), then the
    batched jnp TIAW (`scoring.tiaw.batched_tiaw`, jitted); the frames are re-rendered on the
    device first (reported apart). A second row times the jitted `batched_tiaw` alone on random
    embeddings."""
    del pool
    import jax.numpy as jnp

    from phinav_jax.scoring.landmarks import LandmarkExtractor
    from phinav_jax.scoring.tiaw import batched_tiaw
    from phinav_jax.scoring.scorers import encode_landmarks
    from phinav_jax.sim.frames import make_path_renderer
    from phinav_jax.training.hindsight import round_up

    train, env = _split(cfg)
    params, config, label = _navclip(cfg, len(train.vocab))
    extractor = LandmarkExtractor(workers=cfg.landmark_workers)
    renderer = make_path_renderer(env, 16)
    max_landmarks, landmark_tokens = 8, 6  # PhiNavConfig's defaults
    lam_fn = jax.jit(batched_tiaw)

    def measure(b: int) -> list[dict]:
        idx, traj = recorded_trajectories(train, b, cfg.train_steps, cfg.seed)
        t = round_up(traj.pose.shape[1])
        pose = np.concatenate([traj.pose, np.repeat(traj.pose[:, -1:], t - traj.pose.shape[1],
                                                    1)], 1)  # [b, T, 3]
        mask = np.zeros((b, t), bool)
        mask[:, : traj.mask.shape[1]] = traj.mask
        texts = [train.episodes[int(i)]["instruction"]["instruction_text"] for i in idx]
        scenes = jax.device_put(jax.tree.map(lambda x: x[train.scene_index[idx]], train.scenes))
        rnd, rnd_c = bench.compile_timed(renderer, scenes, jax.device_put(pose))
        rgb = rnd(scenes, jax.device_put(pose))  # [b, T, H, W, 3] u8, on the device
        render_t = bench.time_runs(rnd, (scenes, jax.device_put(pose)), cfg.repeats)

        def landmarks():
            extractor.clear()  # parse afresh: no run reuses another's parses
            words = extractor.batch(texts, "tiaw_landmark")
            return encode_landmarks(train.vocab, words, max_landmarks, landmark_tokens)

        spacy_t = []
        marks, mark_mask = landmarks()  # warm-up
        for _ in range(cfg.repeats):
            t0 = time.perf_counter()
            marks, mark_mask = landmarks()
            spacy_t.append(time.perf_counter() - t0)
        enc_args = (params, rgb, jax.device_put(train.instruction_tokens[idx]),
                    jax.device_put(marks))
        enc, enc_c = bench.compile_timed(make_encoder(config, min(b, 64)), *enc_args)
        frame_emb, sent, lms = enc(*enc_args)
        encode_t = bench.time_runs(enc, enc_args, cfg.repeats)
        tiaw_args = (frame_emb, jax.device_put(mask), sent, lms, jax.device_put(mark_mask))
        tiaw_c = time.perf_counter()
        jax.block_until_ready(lam_fn(*tiaw_args))
        tiaw_c = time.perf_counter() - tiaw_c
        tiaw_t = bench.time_runs(lam_fn, tiaw_args, cfg.repeats)
        per_run = np.add(np.add(spacy_t, encode_t), tiaw_t)  # the scoring stage, frames given
        r = bench.rates(b, per_run)
        med = lambda x: float(np.median(x))  # noqa: E731
        base = {"stage": "tiaw", "views": cfg.views, "batch": b, "resolution": cfg.resolution,
                "frames": t, "status": "ok", "unit": "pairs/s"}
        spacy_label = ("spaCy" if cfg.landmark_workers <= 1
                       else f"spaCy x{cfg.landmark_workers} processes")
        pipeline = {**base, "scorer": f"{label} + {spacy_label}", "rate_median": r["median"],
                    "rate_min": r["min"], "render_s": med(render_t), "spacy_s": med(spacy_t),
                    "encode_s": med(encode_t), "tiaw_s": med(tiaw_t),
                    "with_render_per_s": b / (med(per_run) + med(render_t)),
                    "landmarks_mean": float(mark_mask.sum(1).mean()),
                    "compile_s": rnd_c + enc_c + tiaw_c, "times_s": per_run.tolist()}
        # The pure jitted tiaw on random unit embeddings of the same shapes.
        keys = jax.random.split(jax.random.key(cfg.seed), 3)
        d = config.embed_dim
        pure_args = (jax.random.normal(keys[0], (b, t, d)), jnp.asarray(mask),
                     jax.random.normal(keys[1], (b, d)),
                     jax.random.normal(keys[2], (b, max_landmarks, d)), jnp.asarray(mark_mask))
        pure_fn, pure_c = bench.compile_timed(lam_fn, *pure_args)
        pure_t = bench.time_runs(pure_fn, pure_args, cfg.repeats)
        p = bench.rates(b, pure_t)
        pure = {**base, "scorer": "jnp tiaw only", "rate_median": p["median"],
                "rate_min": p["min"], "tiaw_s": med(pure_t), "compile_s": pure_c,
                "times_s": pure_t}
        for row in (pipeline, pure):
            print(f"  tiaw {row['scorer']:<34} batch {b:>5}: {row['rate_median']:12.1f} pairs/s",
                  flush=True)
        return [pipeline, pure]

    rows = []
    for b in batches(cfg):
        try:
            rows += measure(b)
        except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
            if not bench.is_out_of_memory(err):
                raise
            rows.append(oom_row({"stage": "tiaw", "views": cfg.views, "scorer": label,
                                  "batch": b, "resolution": cfg.resolution}, err))
            break
    return rows


def target_verdicts(method: str, row: dict) -> list[str]:
    """Issue 5's GPU targets for this method next to the row's measurement: met or missed by x."""
    out = []
    for name, field, target in PHINAV_TARGETS.get(method, ()):
        ratio = row[field] / target
        verdict = f"met ({ratio:.2f}x)" if ratio >= 1 else f"missed by {1 / ratio:.1f}x"
        out.append(f"{name} {cell(row[field])} vs >= {target:,}: {verdict}")
    return out


def bench_phinav(cfg: BenchConfig, pool: bench.EpisodePool) -> list[dict]:
    """Env-steps/s of whole DAgger iterations with the real `Trainer` on `cfg.data_dir`: the
    rollout of two chunks of `batch` episodes (beta = 0.5; the host's Stage 2 of chunk 1 while
    chunk 2 rolls out), each chunk's buffer entries (and, with Phi-Nav, its speaker, spaCy and
    TIAW: `Trainer.collect`), then `cfg.updates` updates of the config's batch size from the
    buffer. One compiling iteration first, then `cfg.iterations` timed ones; for the baseline
    and Phi-Nav with each speaker of `cfg.speakers` (one Trainer, so one compile of the rollout
    and the update; the learned speaker freshly initialised where `cfg.speaker_dir` has none)."""
    del pool
    import itertools

    from experiments.configs.cma_dagger import get_config
    from experiments.configs.common import SIZES
    from phinav_jax.training import run as run_lib

    train, _ = _split(cfg)
    have_clip = (Path(cfg.navclip_dir) / "navclip.msgpack").exists()
    config = get_config(cfg.preset if cfg.preset in SIZES else "small").to_dict()
    config["data_dir"] = cfg.data_dir
    config["env"].update(width=cfg.camera.width, height=cfg.camera.height, views=cfg.views,
                         caster=cfg.caster)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        speaker_dir, trained = _speaker_dir(cfg, train, tmp)
        for b in batches(cfg):
            config["trainer"].update(collect_batch=b, update_size=2 * b, progress_bar=False,
                                     iterations=cfg.iterations + 1)
            if cfg.rollout_steps:
                config["trainer"]["rollout_steps"] = cfg.rollout_steps
            pc, env_cfg, tc = run_lib._configs(config, len(train.vocab))
            trainer = run_lib.Trainer(tc, pc, env_cfg, train, Path(tmp) / f"run{b}",
                                      log=lambda s: None)
            for speaker in (None, *cfg.speakers):
                if speaker == "lvlm" and not cfg.lvlm_model:
                    continue
                method = "baseline" if speaker is None else f"phinav/{speaker}"
                trainer.stage2 = None if speaker is None else _hindsight_stage(
                    cfg, train, trainer.env, speaker, speaker_dir, score=have_clip)
                try:
                    row = _dagger_iterations(cfg, trainer, tc, b, itertools)
                except Exception as err:  # XLA raises RESOURCE_EXHAUSTED as a runtime error
                    if not bench.is_out_of_memory(err):
                        raise
                    rows.append(oom_row({"stage": "phinav", "views": cfg.views,
                                          "policy": method, "batch": b,
                                          "resolution": cfg.resolution}, err))
                    continue
                label = method + ("" if speaker != "learned" or trained else " (untrained)")
                row = {"stage": "phinav", "views": cfg.views, "policy": label, "batch": b,
                       "resolution": cfg.resolution, "steps": tc.rollout_steps, "status": "ok",
                       "update_batch": tc.batch_size,
                       "scorer": "navclip" if have_clip and speaker else
                       ("fixed" if speaker else "-"), **row}
                row["targets"] = target_verdicts(method, row)
                rows.append(row)
                print(f"  phinav {label:<28} chunk {b:>4}: {row['env_steps_per_s']:9.1f} "
                      f"env-steps/s, {row['updates_per_s']:6.2f} updates/s, TPS "
                      f"{row['tps']:.2f}, APS {row['aps']:.1f}; collect/host/update "
                      f"{row['collect_share']:.0%}/{row['host_share']:.0%}/"
                      f"{row['update_share']:.0%}" + "".join(f"; {t}" for t in row["targets"]),
                      flush=True)
            trainer.files.close()
    return rows


def _dagger_iterations(cfg: BenchConfig, trainer, tc, b: int, itertools) -> dict:
    """One compiling then `cfg.iterations` timed DAgger iterations (see `bench_phinav`)."""
    from phinav_jax.training import loops

    state, buffers, _ = trainer.initial()
    sums = dict.fromkeys(("env_steps", "episodes", "pairs", "action_pairs", "updates", "collect_s",
                          "host_s", "update_s"), 0.0)
    compile_s = 0.0
    for it in range(cfg.iterations + 1):
        idx = np.random.default_rng([cfg.seed, it]).choice(len(trainer.train), (1, 2 * b))
        totals: dict = {}
        # Stages 1 and 2 as training runs them; the host's share is Trainer.timings' host_s
        host0, t0 = trainer.timings["host_s"], time.perf_counter()
        steps = trainer.collect(state.params, idx, 0.5, (it,), buffers, totals)["collected_steps"]
        t1 = time.perf_counter()
        host = trainer.timings["host_s"] - host0
        order = buffers[0].batches(tc.batch_size, np.random.default_rng([cfg.seed, it, 1]))
        for rows in itertools.islice(itertools.cycle(list(order)), cfg.updates):
            state, _ = loops.train_step(trainer, state, trainer.batch(buffers[:1], [rows]),
                                        f"bench {it}")
        jax.block_until_ready(state)
        t2 = time.perf_counter()
        if it == 0:  # compiles the rollout, the update and Stage 2's programs: not counted
            compile_s = t2 - t0
            continue
        n = idx.size
        kept = totals.get("hindsight_kept", 0) if trainer.stage2 is not None else 0
        sums["env_steps"] += steps
        sums["episodes"] += n
        sums["pairs"] += n + kept
        sums["action_pairs"] += steps + steps * kept // n
        sums["updates"] += cfg.updates
        sums["collect_s"] += t1 - t0 - host
        sums["host_s"] += host
        sums["update_s"] += t2 - t1
    wall = sums["collect_s"] + sums["host_s"] + sums["update_s"]
    return {"env_steps_per_s": sums["env_steps"] / wall,
            "updates_per_s": sums["updates"] / max(sums["update_s"], 1e-9),
            "tps": sums["pairs"] / wall, "aps": sums["action_pairs"] / wall,
            "collect_share": sums["collect_s"] / wall, "host_share": sums["host_s"] / wall,
            "update_share": sums["update_s"] / wall, "seconds": wall, "compile_s": compile_s,
            "iterations": cfg.iterations, "updates": cfg.updates,
            **{k: int(v) for k, v in sums.items() if not k.endswith("_s")}}

