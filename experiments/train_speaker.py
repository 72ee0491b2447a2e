"""Trains the `learned` hindsight speaker (Speaker-Follower style) on a dataset's train paths.

  python -m experiments.train_speaker --data_dir=data/small --out=runs/speaker [--steps=300]

Renders the frames along the ground-truth paths of `train` and the evaluation splits (as
experiments.train_navclip does), trains the encoder-decoder on the train split's (path,
instruction) pairs, then describes every path of each evaluation split four ways: the paper's
sampling settings and greedy, each zero-shot (no example) and in-context (a random train
instruction as the expert example, its tokens and length bucket, as the hindsight cycle samples
it). With --share < 1 it trains on that share of the train split's expert episodes only, the
subset the agent's --config.expert.fraction draws (`experiments.expert_share`), and records it in
OUT/expert_share.json.
Prints BLEU-1, BLEU-4 and ROUGE-L against all of a path's instructions beside a human ceiling (one
instruction of each path against its others), the mean length per length bucket (does the
in-context cue control the granularity?) and a few generations next to their references. Writes
the speaker to OUT (`phinav_jax.speakers.learned.load` / `learned_backend` read it),
OUT/expert_share.json and OUT/metrics.json.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
from absl import app, flags

from experiments import expert_share
from experiments.cli import main_for
from experiments.configs.common import SIZES
from phinav_jax.data.dataset import load_split
from phinav_jax.data.r2r_format import DatasetError, write_report
from phinav_jax.evaluation.language import language_metrics
from phinav_jax.scenes.mjcf import CameraConfig
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.speakers import learned

_DATA = flags.DEFINE_string("data_dir", None, "A dataset built by experiments.build_dataset "
                            "(default: the --size preset's).")
_OUT = flags.DEFINE_string("out", None, "Folder for the speaker and metrics.json.")
_SIZE = flags.DEFINE_enum("size", "small", sorted(SIZES), "Preset of the model and frame sizes.")
_STEPS = flags.DEFINE_integer("steps", 300, "Training steps.")
_BATCH = flags.DEFINE_integer("batch_size", 32, "Instructions per step.")
_LR = flags.DEFINE_float("lr", 2e-3, "Peak learning rate (AdamW, warm-up then cosine).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the initial params, batches and sampling.")
_WIDTH = flags.DEFINE_integer("width", None, "Frame width = height in pixels (default: the size "
                              "preset's, which must match the env the speaker will serve).")
_VIEWS = flags.DEFINE_enum("views", "mono", list(learned.VIEWS), "Frames of each step.")
_EVAL = flags.DEFINE_list("eval_splits", ["val_seen", "val_unseen"], "Splits to describe.")
_EXAMPLES = flags.DEFINE_integer("examples", 3, "Generations printed per evaluation split.")
flags.mark_flags_as_required(["out"])

DECODINGS = ("sampled", "greedy")
MODES = ("zero_shot", "in_context")


def check_flags() -> Path:
    data_dir = Path(_DATA.value or SIZES[_SIZE.value][0])
    if not data_dir.is_dir():
        raise DatasetError(f"--data_dir={str(data_dir)!r}: folder not found")
    for name, value in (("steps", _STEPS.value), ("batch_size", _BATCH.value)):
        if value < 1:
            raise app.UsageError(f"--{name}={value}: must be >= 1")
    if _WIDTH.value is not None and _WIDTH.value < 8:
        raise app.UsageError(f"--width={_WIDTH.value}: must be >= 8")
    if _LR.value <= 0:
        raise app.UsageError(f"--lr={_LR.value}: must be > 0")
    if not _EVAL.value:
        raise app.UsageError("--eval_splits: give at least one split")
    return data_dir


def human_ceiling(refs: list[list[str]]) -> dict[str, float] | None:
    """One instruction of each path (the first) scored against the path's others."""
    pairs = [(r[0], r[1:]) for r in refs if len(r) > 1]
    if not pairs:
        return None
    return language_metrics([h for h, _ in pairs], [rs for _, rs in pairs])


def format_table(rows: list[dict]) -> str:
    head = (f"{'split':<11} {'decoding':<8} {'mode':<10} {'BLEU-1':>7} {'BLEU-4':>7} "
            f"{'ROUGE-L':>7} {'words':>6}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['split']:<11} {r['decoding']:<8} {r['mode']:<10} {r['bleu1']:7.2f} "
                     f"{r['bleu4']:7.2f} {r['rouge_l']:7.2f} {r['words']:6.1f}")
    return "\n".join(lines)


def run() -> dict:
    data_dir = check_flags()
    t0 = time.time()
    names = ["train", *[s for s in _EVAL.value if s != "train"]]
    splits = {name: load_split(data_dir, name) for name in names}
    full = splits["train"]
    train = splits["train"] = expert_share.from_flags(full)
    if len(train) < len(full):
        print(f"training on {len(train)} of the {len(full)} train episodes (--share="
              f"{expert_share.SHARE.value:g}, --subset_seed={expert_share.SUBSET_SEED.value})")
    m = train.manifest
    width = _WIDTH.value or SIZES[_SIZE.value][1]
    config = learned.SpeakerConfig.preset(_SIZE.value, len(train.vocab), views=_VIEWS.value,
                                          image_shape=(width, width))
    env = NavEnv(m.budget, EnvConfig(camera=CameraConfig(width, width), views=_VIEWS.value,
                                     semantic=True, grid_resolution=m.grid_resolution),
                 agent_radius=m.agent_radius)
    data = {name: learned.speaker_data(s, env, config, train.vocab) for name, s in splits.items()}
    print(f"rendered {sum(int(d.step_mask.sum()) for d in data.values())} steps "
          f"({_VIEWS.value}, {width}x{width}) of "
          f"{sum(d.num_paths for d in data.values())} paths in {time.time() - t0:.1f} s; "
          f"train: {data['train'].num_paths} paths, {len(data['train'].texts)} instructions, "
          f"vocabulary {len(train.vocab)}")
    tc = learned.TrainConfig(steps=_STEPS.value, batch_size=_BATCH.value, lr=_LR.value)
    t1 = time.time()
    params, history = learned.fit(data["train"], config, tc, seed=_SEED.value,
                                  log_every=max(_STEPS.value // 10, 1))
    train_s = time.time() - t1
    print(f"trained {tc.steps} steps in {train_s:.1f} s "
          f"({learned.num_params(params)} parameters)")
    out = Path(_OUT.value)
    learned.save(out, params, config, train.vocab)
    share = expert_share.record(out, train, len(full))

    t2 = time.time()
    rng = np.random.default_rng(_SEED.value)
    key = jax.random.key(_SEED.value + 2)
    rows, results, lengths, examples = [], {}, {}, {}
    for name in _EVAL.value:
        d = data[name]
        refs = d.references()
        ex = rng.integers(len(data["train"].num_words), size=d.num_paths)  # I* of each path
        none = np.full((d.num_paths, config.example_len), learned.PAD, np.int32)
        buckets = {"zero_shot": np.full(d.num_paths, config.no_example_bucket, np.int32),
                   "in_context": learned.length_bucket(data["train"].num_words[ex], config)}
        cues = {"zero_shot": none, "in_context": data["train"].examples[ex]}
        texts = {}
        results[name] = {}
        for decoding in DECODINGS:
            for mode in MODES:
                key, sub = jax.random.split(key)
                tokens = learned.generate(params, config, d, buckets[mode], cues[mode], sub,
                                          greedy=decoding == "greedy")
                hyps = learned.decode(train.vocab, tokens)
                texts[decoding, mode] = hyps
                metrics = language_metrics(hyps, refs)
                results[name][f"{decoding}/{mode}"] = metrics
                rows.append({"split": name, "decoding": decoding, "mode": mode, **metrics})
        human = human_ceiling(refs)
        if human is not None:
            results[name]["human"] = human
            rows.append({"split": name, "decoding": "human", "mode": "1-vs-rest", **human})
        # Length control: greedy with every bucket for every path, the example a train
        # instruction of that bucket (none for the "no example" bucket).
        lengths[name] = {}
        train_buckets = learned.length_bucket(data["train"].num_words, config)
        for b in range(config.num_buckets):
            pool = np.nonzero(train_buckets == b)[0]
            if b != config.no_example_bucket and not len(pool):
                continue
            pick = pool[rng.integers(len(pool), size=d.num_paths)] if len(pool) else None
            example = none if pick is None else data["train"].examples[pick]
            tokens = learned.generate(params, config, d, np.full(d.num_paths, b, np.int32),
                                      example, key, greedy=True)
            words = float(np.mean([len(t.split()) for t in learned.decode(train.vocab, tokens)]))
            label = ("no example" if b == config.no_example_bucket
                     else _bucket_label(b, config.length_edges))
            lengths[name][label] = words
        examples[name] = [{"in_context_bucket": int(buckets["in_context"][p]),
                           "sampled": texts["sampled", "in_context"][p],
                           "greedy": texts["greedy", "zero_shot"][p], "references": refs[p]}
                          for p in range(min(_EXAMPLES.value, d.num_paths))]
    eval_s = time.time() - t2
    print(format_table(rows))
    print(f"(sampling: {learned.SAMPLING}; greedy applies the repetition penalty as well; "
          f"{eval_s:.1f} s)")
    for name in _EVAL.value:
        print(f"{name}: mean words of greedy text per length bucket: "
              + ", ".join(f"{k}: {v:.1f}" for k, v in lengths[name].items()))
    for name in _EVAL.value:
        for i, ex in enumerate(examples[name]):
            print(f"\n{name} path {i}:\n  sampled (in-context, bucket {ex['in_context_bucket']}): "
                  f"{ex['sampled']}\n  greedy (zero-shot): {ex['greedy']}")
            for r in ex["references"]:
                print(f"  reference: {r}")
    report = {
        "data_dir": str(data_dir), "size": _SIZE.value, "seed": _SEED.value,
        "views": _VIEWS.value, "config": config.to_json(), "train_config": dataclasses.asdict(tc),
        "sampling": learned.SAMPLING, "history": history, "train_s": round(train_s, 1),
        "eval_s": round(eval_s, 1), "wall_s": round(time.time() - t0, 1),
        "device": jax.devices()[0].device_kind, "num_params": learned.num_params(params),
        "metrics": results, "words_by_bucket": lengths, "examples": examples,
        "expert_share": {k: v for k, v in share.items() if k != "episode_ids"},
    }
    write_report(out / "metrics.json", report)
    print(f"\nwrote the speaker and {out / 'metrics.json'} ({time.time() - t0:.1f} s in all)")
    return report


def _bucket_label(b: int, edges: tuple[int, ...]) -> str:
    if b == 0:
        return f"<{edges[0]}"
    if b == len(edges):
        return f">={edges[-1]}"
    return f"{edges[b - 1]}-{edges[b] - 1}"


main = main_for(run)


if __name__ == "__main__":
    app.run(main)
