"""From a config (ml_collections, as a plain dict) to a trainer and an evaluation: the testable core
of `experiments/train.py` and `experiments/evaluate.py`.

A run's files. The workdir gets `config.json` once the run has really started (its dataset
loaded, its trainer built: a start that fails on bad input leaves no config that would refuse
the corrected command), `vocab.json` (the train split's vocabulary, VLN-CE's layout: what the
model's word ids mean, so that it can be evaluated on any other dataset), the checkpoints, the
logs and the evaluations.

Paths in config.json (`PATH_KEYS`: the dataset and the model folders) are made absolute at the
start (relative ones are taken from the current directory), then stored relative to the workdir
when both the path and the workdir lie under the current directory (a checkout's `runs/` and
`data/`: the pair can be moved or copied together), absolute otherwise. `load_run_config` reads a
stored relative path against the workdir, or, for runs made before this rule (paths relative to
the folder the run started from, e.g. "data/small"), against the current directory where only
that one exists; either way the run can then be resumed or evaluated from any directory.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from phinav_jax import compile_cache, provenance
from phinav_jax.data.builder import build_augmentation
from phinav_jax.data.dataset import SplitData, load_split, merge_splits, subset_split
from phinav_jax.data.r2r_format import (AUG_SPLIT, DatasetError, episodes_file, read_episodes,
                                        write_report)
from phinav_jax.data.vocab import Vocab, tokenize
from phinav_jax.evaluation import metrics, rollouts, stats
from phinav_jax.evaluation.curve import CURVE_FILE
from phinav_jax.policy import cma, etp
from phinav_jax.scenes.mjcf import CameraConfig, GeomBudget
from phinav_jax.sim.env import EnvConfig, NavEnv
from phinav_jax.training import sharding
from phinav_jax.training.checkpoint import (
    CONFIG_FILE,
    Checkpointer,
    ConfigMismatch,
    load_config,
    save_config,
)
from phinav_jax.training.etp_rollout import ETPAgent, ETPAgentConfig
from phinav_jax.training.etp_trainer import ETPTrainer, load_waypoints
from phinav_jax.training.etp_trainer import make_greedy_eval as etp_greedy_eval
from phinav_jax.training.hindsight import PhiNavConfig
from phinav_jax.training.rollout import make_greedy_eval
from phinav_jax.training.trainer import (
    Trainer,
    TrainerConfig,
    cma_policy,
    seed_slice,
)


def is_etp(config: dict) -> bool:
    """The config trains the panoramic topological agent (`agent = "etp"`), not CMA."""
    agent = config.get("agent", "cma")
    if agent not in ("cma", "etp"):
        raise ValueError(f"agent: unknown value {agent!r}; expected 'cma' or 'etp'")
    return agent == "etp"


def _configs(config: dict, vocab_size: int, max_tokens: int = 200):
    """(policy config, env config, TrainerConfig); the ETP agent's policy is an `ETPConfig` (its
    learned positions cover the dataset's `max_tokens`) and its env the panoramic one."""
    policy = dict(config["policy"])
    for k in ("rgb_channels", "depth_channels", "kernel_sizes", "strides"):
        if k in policy:
            policy[k] = tuple(policy[k])
    e = config["env"]
    if is_etp(config):
        policy.setdefault("max_instruction_len", max_tokens)
        pc = etp.ETPConfig(vocab_size=vocab_size, **policy)
        env_cfg = EnvConfig(camera=CameraConfig(e["width"], e["height"]), views="pano",
                            caster=e["caster"], semantic=False, render=False)
    else:
        pc = cma.CMAConfig(vocab_size=vocab_size, **policy)
        env_cfg = EnvConfig(camera=CameraConfig(e["width"], e["height"]), views=e["views"],
                            caster=e["caster"], semantic=False)
    tc = TrainerConfig(seed=config["seed"], num_seeds=config.get("num_seeds", 1),
                       phinav=PhiNavConfig(**config.get("phinav", {})),
                       mesh=sharding.MeshConfig(**config.get("mesh", {})), **config["trainer"])
    return pc, env_cfg, tc


def agent_config(config: dict) -> tuple[ETPAgentConfig, str]:
    """The ETP agent's decision loop and its waypoint predictor's directory (`config.etp`)."""
    fields = dict(config["etp"])
    return ETPAgentConfig(**{k: v for k, v in fields.items() if k != "waypoint_dir"}), \
        fields.get("waypoint_dir", "")


def make_trainer(config: dict, train: SplitData, workdir: Path, log=print):
    """The CMA `Trainer` or the `ETPTrainer`, as the config's `agent` says."""
    pc, env_cfg, tc = _configs(config, len(train.vocab), train.instruction_tokens.shape[1])
    if is_etp(config):
        agent_cfg, waypoint_dir = agent_config(config)
        return ETPTrainer(tc, pc, agent_cfg, env_cfg, train, workdir, waypoint_dir, log=log)
    return Trainer(tc, pc, env_cfg, train, workdir, log=log)


def expert_subset(train: SplitData, fraction: float, seed: int) -> SplitData:
    """The share `fraction` of the train split's expert episodes (a seeded draw without
    replacement, the same for every training seed): the sample-efficiency study of the paper's
    Sec. 4.4 (best SR against the fraction of expert demonstrations used)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"expert.fraction must be in (0, 1], got {fraction}")
    if fraction == 1.0:
        return train
    n = max(1, round(fraction * len(train)))
    idx = np.sort(np.random.default_rng([seed, 0x5EED]).choice(len(train), n, replace=False))
    return subset_split(train, idx, f"{train.split}[{n} of {len(train)}]")


def training_pool(config: dict, log=print) -> SplitData:
    """The train split (its `expert.fraction`), with the augmentation pairs appended when
    `augment.enabled` (built into the dataset folder first if absent)."""
    train = load_split(config["data_dir"], "train")
    expert = config.get("expert", {})
    fraction = float(expert.get("fraction", 1.0))
    train = expert_subset(train, fraction, int(expert.get("subset_seed", 0)))
    if fraction < 1.0:
        log(f"training on {len(train)} expert episodes ({100 * fraction:g}% of the train split)")
    aug = config.get("augment", {})
    if not aug.get("enabled", False):
        return train
    if not episodes_file(config["data_dir"], AUG_SPLIT).exists():
        log(f"building {AUG_SPLIT} in {config['data_dir']} ...")
        build_augmentation(config["data_dir"], aug["paths_per_train_path"], aug["seed"],
                           tuple(aug["styles"]), log=log)
    pool = merge_splits(train, load_split(config["data_dir"], AUG_SPLIT))
    log(f"training on {len(train)} train + {len(pool) - len(train)} {AUG_SPLIT} episodes")
    return pool


# The config's paths (a key path into the nested dict): resolved at the start, stored portably.
PATH_KEYS = (("data_dir",), ("phinav", "navclip_dir"), ("phinav", "speaker_dir"),
             ("etp", "waypoint_dir"))
VOCAB_FILE = "vocab.json"


def _get(config: dict, key: tuple[str, ...]):
    for k in key:
        if not isinstance(config, dict) or k not in config:
            return None
        config = config[k]
    return config


def _set(config: dict, key: tuple[str, ...], value) -> dict:
    """A copy of `config` with `key` set (the dicts on its way copied, the rest shared)."""
    out = dict(config)
    node = out
    for k in key[:-1]:
        node[k] = dict(node[k])
        node = node[k]
    node[key[-1]] = value
    return out


def _absolute(path: str | os.PathLike, base: Path) -> Path:
    return Path(os.path.normpath(base / Path(path).expanduser()))


def resolve_paths(config: dict, cwd: str | os.PathLike | None = None) -> dict:
    """`config` with the `PATH_KEYS` (those present and not empty) absolute, relative ones
    taken from `cwd` (default: the current directory)."""
    base = Path(os.path.abspath(cwd or os.getcwd()))
    for key in PATH_KEYS:
        value = _get(config, key)
        if isinstance(value, str) and value:
            config = _set(config, key, str(_absolute(value, base)))
    return config


def stored_paths(config: dict, workdir: str | os.PathLike,
                 cwd: str | os.PathLike | None = None) -> dict:
    """The form config.json keeps: each absolute `PATH_KEYS` path relative to the workdir when
    it and the workdir lie under `cwd` (default: the current directory), else absolute."""
    base = Path(os.path.abspath(cwd or os.getcwd()))
    work = _absolute(workdir, base)
    for key in PATH_KEYS:
        value = _get(config, key)
        if isinstance(value, str) and value:
            path = _absolute(value, base)
            if path.is_relative_to(base) and work.is_relative_to(base):
                config = _set(config, key, os.path.relpath(path, work))
            else:
                config = _set(config, key, str(path))
    return config


def _candidates(stored: str, workdir: Path, cwd: Path) -> list[Path]:
    """Where a stored path may point: itself if absolute, else against the workdir (this
    module's rule), then against the current directory (runs made before it)."""
    if Path(stored).expanduser().is_absolute():
        return [_absolute(stored, cwd)]
    return [_absolute(stored, workdir), _absolute(stored, cwd)]


def load_run_config(workdir: str | os.PathLike, cwd: str | os.PathLike | None = None) -> dict:
    """The config.json of a run with its `PATH_KEYS` absolute (see the module docstring).

    Args:
      workdir: the run's folder.
      cwd: the folder old runs' relative paths are taken from (default: the current one).

    Returns:
      The config as a plain dict.

    Raises:
      FileNotFoundError: the workdir has no config.json.
    """
    base = Path(os.path.abspath(cwd or os.getcwd()))
    work = _absolute(workdir, base)
    config = load_config(work)
    if config is None:
        raise FileNotFoundError(f"{Path(workdir) / CONFIG_FILE} not found: {workdir} is not a "
                                "training workdir (give the --workdir of a run of "
                                "experiments.train or experiments.main)")
    for key in PATH_KEYS:
        value = _get(config, key)
        if isinstance(value, str) and value:
            options = _candidates(value, work, base)
            found = [c for c in options if c.exists()]
            config = _set(config, key, str((found or options)[0]))
    return config


def _same_path(stored, absolute, workdir: Path, cwd: Path) -> bool:
    if not (isinstance(stored, str) and isinstance(absolute, str)) or not stored or not absolute:
        return stored == absolute
    return Path(absolute) in _candidates(stored, workdir, cwd)


def _config_to_store(config: dict, workdir: Path) -> dict:
    """The config as config.json keeps it; where config.json exists, a path that names the same
    folder keeps the spelling stored there (an old run's "data/small" is no other config)."""
    base = Path(os.getcwd())
    stored = stored_paths(config, workdir)
    old = load_config(workdir)
    if old is not None:
        for key in PATH_KEYS:
            before = _get(old, key)
            if before is not None and _same_path(before, _get(config, key), workdir, base):
                stored = _set(stored, key, before)
    return stored


def run_vocab(workdir: str | os.PathLike, config: dict | None = None) -> Vocab:
    """The vocabulary the run's model was trained with: the workdir's vocab.json, or for runs
    made before it was saved, the train split's of the run's own dataset.

    Args:
      workdir: the run's folder.
      config: its config (`load_run_config`'s; read from the workdir when None).

    Returns:
      The run's `Vocab`.
    """
    path = Path(workdir) / VOCAB_FILE
    if path.exists():
        try:
            return Vocab.from_json(json.loads(path.read_text()))
        except (json.JSONDecodeError, ValueError) as e:
            raise DatasetError(f"{path}: not a vocabulary ({e})") from e
    config = config if config is not None else load_run_config(workdir)
    data_dir = config["data_dir"]
    _, vocab_json = read_episodes(data_dir, "train")
    try:
        return Vocab.from_json(vocab_json)
    except ValueError as e:
        raise DatasetError(
            f"{Path(data_dir) / 'train.json.gz'}: field 'instruction_vocab': {e}") from e


def _save_vocab(workdir: Path, vocab: Vocab) -> None:
    path = workdir / VOCAB_FILE
    if path.exists():
        if run_vocab(workdir) != vocab:
            raise ConfigMismatch(f"{path}: the run was trained with another vocabulary than "
                                 "its dataset's train split has now (was the dataset rebuilt?); "
                                 "use a new --workdir or the run's original dataset")
        return
    write_report(path, vocab.to_json())


def train_and_evaluate(config: dict, workdir: str | Path, log=print) -> dict:
    """Trains (or resumes) the run in `workdir`, then evaluates it on the config's eval splits.

    Relative paths of `config` are taken from the current directory. config.json and vocab.json
    are written once the dataset is loaded and the trainer built; an existing config.json is
    checked against `config` first.
    """
    # The config's names first (agent, phinav's speaker, scorer, modes): a typo fails before
    # the augmentation pairs or anything else are built.
    t0_job = time.time()
    compile_cache.listen()  # run.json's "compile": the programs and seconds from here on
    is_etp(config)
    PhiNavConfig(**config.get("phinav", {}))
    config = resolve_paths(config)
    workdir = Path(os.path.abspath(workdir))
    stored = _config_to_store(config, workdir)
    if (workdir / CONFIG_FILE).exists():
        save_config(workdir, stored)  # only checks: a workdir of another config is refused now
    made = [d for d in (workdir / "checkpoints", workdir, *workdir.parents) if not d.exists()]
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        train = training_pool(config, log)
        t0 = time.time()
        trainer = make_trainer(config, train, workdir, log)
        save_config(workdir, stored)
        _save_vocab(workdir, train.vocab)
    except BaseException:
        # A failed start leaves none of the folders it made, where they are still empty.
        for d in made:  # innermost first
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        raise
    tc = trainer.cfg
    evaluators: dict = {}  # split -> make_evaluator's, built once for the curve and the end

    def evaluator(split_name: str):
        if split_name not in evaluators:
            evaluators[split_name] = make_evaluator(config, split_name)
        return evaluators[split_name]

    every = int(config["eval"].get("every", 0))
    if every > 0:
        trainer.files.curve_every = every
        trainer.files.curve = learning_curve(
            evaluator(config["eval"].get("curve_split", "val_unseen")), workdir, log)
    t_loop = time.time()
    state = trainer.run()
    wall = time.time() - t0
    log(f"trained in {wall:.1f} s ({int(state.step[0])} updates"
        + (f" of each of {tc.num_seeds} seeds)" if tc.num_seeds > 1 else ")"))
    results = {}
    t_eval = time.time()
    for split in config["eval"]["splits"]:
        results[split] = evaluate_params(config, state.params, split, workdir, log=log,
                                         evaluate=evaluator(split))
    # The job's wall-time breakdown (experiments.benchmark --what=job reads it): the trainer's
    # stages, the evaluation, and the process's compile work so far.
    # setup_s: config, data and trainer; loop_s: trainer.run (init, collect, host, update,
    # checkpoint inside it); job_s: this function up to here.
    t_end = time.time()
    timings = {**trainer.timings, "setup_s": t_loop - t0_job,
               "loop_s": t_eval - t_loop, "eval_s": t_end - t_eval, "job_s": t_end - t0_job}
    record = {"train_wall_s": wall, "device": jax.devices()[0].device_kind,
              "mesh_devices": sharding.mesh_size(getattr(trainer, "mesh", None)),
              "platform": platform.platform(), "commit": provenance.commit(),
              "code_version": provenance.code_version(),
              **provenance.host(),
              "updates": int(state.step[0]), "seeds": tc.seeds,
              "seed_updates": [int(n) for n in np.asarray(state.step)],  # per seed
              "stopped_by_time_budget": trainer.files.stopped_by_time_budget,
              "timings": timings, "compile": compile_cache.totals()}
    write_report(workdir / "run.json", record, sort_keys=True)
    return results


def learning_curve(evaluate, workdir: Path, log=print):
    """`curve(step, state)`: the greedy SR, SPL and NE of every seed on the split of `evaluate`
    (`make_evaluator`'s, compiled once), one line of `workdir/curve.jsonl` per point."""
    split_name = evaluate.split.split

    def curve(step: int, state) -> None:
        per_seed = [agg for agg, _, _ in evaluate(state.params)]
        rec = {"step": step, "split": split_name, "updates": int(state.step[0]),
               **{k: [float(a[k]) for a in per_seed] for k in ("sr", "spl", "ne")}}
        with open(workdir / CURVE_FILE, "a") as f:
            f.write(json.dumps(rec) + "\n")
        log(f"curve at {step}: {split_name} SR "
            + ", ".join(f"{100 * v:.1f}" for v in rec["sr"]))

    return curve


@functools.lru_cache(maxsize=16)
def greedy_program(budget: GeomBudget, env_cfg: EnvConfig, agent_radius: float,
                   policy_cfg: cma.CMAConfig, mesh_cfg: sharding.MeshConfig = sharding.MeshConfig(),
                   seeds: bool = False) -> tuple[NavEnv, Callable]:
    """(env, jitted greedy evaluation) of the CMA policy, one per (env, policy, mesh, seeds): the
    splits of a dataset (one manifest: the same budget and grid) and a run's learning curve
    share it.

    Args:
      budget: the dataset manifest's geom budget.
      env_cfg: the evaluation env's config.
      agent_radius: the manifest's agent radius.
      policy_cfg: the CMA sizes.
      mesh_cfg: the data-parallel mesh (`training.sharding`).
      seeds: the parameters of a vmapped run's seeds evaluated together ([K, ...]).

    Returns:
      The env and `make_greedy_eval`'s function.
    """
    env = NavEnv(budget, env_cfg, agent_radius=agent_radius)
    return env, make_greedy_eval(env, cma_policy(policy_cfg), sharding.make_mesh(mesh_cfg),
                                 seeds=seeds)


def make_evaluator(config: dict, split_name: str, split: SplitData | None = None):
    """`evaluate(params [K, ...]) -> [(aggregate, per-episode, raw rollout)] per seed`: the
    greedy evaluation on one split, its env and compiled rollout built once; the K seeds of a
    vmapped run are evaluated together, one program per chunk of episodes. `split`: the
    episodes to use (e.g. `encode_for_run`'s of another dataset) instead of the config's."""
    split = split if split is not None else load_split(config["data_dir"], split_name)
    pc, env_cfg, tc = _configs(config, len(split.vocab), split.instruction_tokens.shape[1])
    m = split.manifest
    seeds = tc.num_seeds > 1
    if is_etp(config):  # the decision loop walks between nodes with the env's actions
        env = NavEnv(m.budget, env_cfg, agent_radius=m.agent_radius)
        agent_cfg, waypoint_dir = agent_config(config)
        eval_fn = etp_greedy_eval(ETPAgent(env, pc, agent_cfg,
                                           *load_waypoints(agent_cfg, waypoint_dir)))
        if seeds:
            eval_fn = jax.jit(jax.vmap(eval_fn, in_axes=(0, None, None, None)))
    else:
        sharding.check_divisible(sharding.make_mesh(tc.mesh),
                                 **{"eval.batch_size": config["eval"]["batch_size"]})
        # One program for all the splits (and the learning curve) of this dataset.
        env, eval_fn = greedy_program(m.budget, env_cfg, m.agent_radius, pc, tc.mesh, seeds)

    # CMA skips trailing PAD: its splits share one program at 32-token buckets; the ETP
    # agent's learned positions are sized by the split's own length.
    bucket = None if is_etp(config) else rollouts.TOKEN_BUCKET

    def evaluate(params):
        if seeds:
            return rollouts.evaluate_seeds(split, eval_fn, params, tc.num_seeds,
                                           batch_size=config["eval"]["batch_size"],
                                           token_bucket=bucket)
        return [rollouts.evaluate_policy(env, split, eval_fn, seed_slice(params, 0),
                                         batch_size=config["eval"]["batch_size"],
                                         token_bucket=bucket)]

    evaluate.split, evaluate.seeds = split, tc.seeds
    return evaluate


def evaluate_params(config: dict, params, split_name: str, workdir: Path, log=print,
                    evaluate=None, out: Path | None = None, extra: dict | None = None) -> dict:
    """Greedy evaluation of every seed of `params` [K, ...] on one split.

    Writes `workdir/eval_<split>.json`: `metrics_version` (`metrics.METRICS_VERSION`),
    `aggregate` (the mean over seeds, fractions; the metrics
    of the one seed when K = 1), `aggregate_std` (std over seeds), `seeds` (each seed's
    aggregate) and `episodes` (per episode of the first seed; `seed_episodes` has all of them),
    and `workdir/episodes_<split>.jsonl.gz`: every seed's per-episode scalar records
    (`stats.episode_scalars`: success, SPL, NE, nDTW, SDTW, TL, steps, STOP; the input of the
    paired bootstrap). Returns that dict. `evaluate`: `make_evaluator(config, split_name)`'s,
    where one exists; `out`: the report's file instead (its records then beside it, named
    after it); `extra`: more keys for it.
    """
    evaluate = evaluate or make_evaluator(config, split_name)
    split, seeds = evaluate.split, evaluate.seeds
    per_seed, episodes, forced, scalars = [], [], [], []
    for seed, (agg, per, run) in zip(seeds, evaluate(params)):
        per_seed.append(agg)
        episodes.append(rollouts.episode_records(split, run, per))
        scalars += stats.episode_scalars(split.episodes, run, per, seed)
        if "forced_stop" in run:
            forced.append(float(np.mean(run["forced_stop"])))
    mean = {k: float(np.mean([a[k] for a in per_seed])) for k in per_seed[0]}
    std = {k: float(np.std([a[k] for a in per_seed])) for k in per_seed[0]}
    result = {"split": split_name, "aggregate": mean, "aggregate_std": std, "seeds": seeds,
              "seed_aggregates": per_seed, "episodes": episodes[0]}
    if len(seeds) > 1:
        result["seed_episodes"] = episodes
    if forced:  # the ETP agent: the share of episodes whose STOP its decision limit forced
        result["forced_stop_rate"] = forced
        log(f"{split_name}: STOP forced at the decision limit in "
            + ", ".join(f"{100 * f:.1f}%" for f in forced) + " of the episodes")
    report = out
    out = metrics.tag_version({**(extra or {}), **result})
    write_report(report or workdir / f"eval_{split_name}.json", out, sort_keys=True)
    records = (stats.records_path(workdir, split_name) if report is None else
               Path(report).with_name(Path(report).name.replace("eval_", "episodes_", 1)
                                      .removesuffix(".json") + ".jsonl.gz"))
    stats.write_records(records, scalars)
    name = config.get("name", "policy")
    if len(seeds) > 1:
        rows = {f"{name} seed {s}": a for s, a in zip(seeds, per_seed)}
        table = metrics.format_table(rows | {f"{name} mean": mean, f"{name} std": std})
        log(f"{split_name} ({len(seeds)} seeds):\n{table}")
    else:
        log(f"{split_name}:\n" + metrics.format_table({name: mean}))
    return out


def encode_for_run(split: SplitData, vocab: Vocab, width: int) -> tuple[SplitData, dict]:
    """`split` with its instructions re-encoded from their text through the run's vocabulary.

    Words the vocabulary lacks become its unknown token; an instruction of more than `width`
    tokens (the run's instruction width) is truncated.

    Args:
      split: a split of any dataset of this format.
      vocab: the run's vocabulary (`run_vocab`).
      width: the run's token width (its train split's `instruction_tokens.shape[1]`).

    Returns:
      (the split with `vocab` and tokens [N, width] int32, the counts: tokens, unknown tokens,
      distinct unknown words, instructions with an unknown word, truncated instructions).
    """
    tokens = np.zeros((len(split), width), np.int32)  # [N, width]
    n_tok = n_unk = n_unk_eps = n_cut = 0
    unknown: set[str] = set()
    for i, ep in enumerate(split.episodes):
        text = ep["instruction"]["instruction_text"]
        words = tokenize(text)
        ids = vocab.encode(text, max(len(words), 1))
        unk = sum(1 for j in ids[:len(words)] if j == vocab.UNK)
        unknown.update(w for w in words if w not in vocab)
        tokens[i], cut = vocab.encode(text, width, return_truncated=True)
        n_tok, n_unk = n_tok + len(words), n_unk + unk
        n_unk_eps, n_cut = n_unk_eps + (unk > 0), n_cut + (cut > 0)
    counts = {"instructions": len(split), "tokens": n_tok, "unknown_tokens": n_unk,
              "unknown_words": len(unknown), "instructions_with_unknown": n_unk_eps,
              "truncated_instructions": n_cut, "width": width, "run_vocab_size": len(vocab)}
    return dataclasses.replace(split, vocab=vocab, instruction_tokens=tokens), counts


def format_encoding(counts: dict) -> str:
    """One line on how another dataset's instructions map to the run's vocabulary."""
    c = counts
    share = 100 * c["unknown_tokens"] / max(c["tokens"], 1)
    return (f"{c['unknown_tokens']} of {c['tokens']} words ({share:.1f}%; {c['unknown_words']} "
            f"distinct) are not in the run's {c['run_vocab_size']}-word vocabulary and map to the "
            f"unknown token, in {c['instructions_with_unknown']} of {c['instructions']} "
            f"instructions; {c['truncated_instructions']} instructions are longer than the run's "
            f"{c['width']} tokens and were truncated")


def other_eval_file(workdir: Path, split_name: str, data_dir: str | os.PathLike) -> Path:
    """`W/eval_<split>.<dataset folder name>-<6 hex of its absolute path>.json`: the report of
    an evaluation on another dataset, beside (never over) the run's own eval_<split>.json."""
    path = os.path.abspath(data_dir)
    tag = hashlib.sha1(path.encode()).hexdigest()[:6]
    return workdir / f"eval_{split_name}.{Path(path).name}-{tag}.json"


def evaluate_workdir(workdir: str | Path, split_name: str, log=print,
                     data_dir: str | os.PathLike | None = None) -> dict:
    """Evaluates the latest checkpoint of a finished or partial run.

    Args:
      workdir: the run's folder.
      split_name: the split to evaluate.
      log: progress and table lines.
      data_dir: another dataset of this format (another seed, preset or style): its
        instructions are re-encoded through the run's vocabulary (`encode_for_run`) and the
        report goes to `other_eval_file`'s name; None: the run's own dataset, into
        W/eval_<split>.json.

    Returns:
      The report (`evaluate_params`'s; with `data_dir` and the `encoding` counts for another
      dataset).
    """
    workdir = Path(workdir)
    config = load_run_config(workdir)
    train = training_pool(config, log)
    trainer = make_trainer(config, train, workdir, log)
    if Checkpointer(workdir).latest_step() is None:
        raise FileNotFoundError(f"{workdir}/checkpoints holds no checkpoint: the run has not "
                                "saved one yet (train it with experiments.train first)")
    state = trainer.restore()[0]
    if data_dir is None:
        return evaluate_params(config, state.params, split_name, workdir, log=log)
    vocab = run_vocab(workdir, config)
    if vocab != train.vocab:
        raise DatasetError(f"{workdir / VOCAB_FILE}: differs from the train split's vocabulary "
                           f"of the run's dataset {config['data_dir']} (was it rebuilt?)")
    split, counts = encode_for_run(load_split(data_dir, split_name), vocab,
                                   train.instruction_tokens.shape[1])
    log(f"{Path(data_dir)} {split_name}: " + format_encoding(counts))
    evaluate = make_evaluator(config, split_name, split)
    return evaluate_params(config, state.params, split_name, workdir, log=log, evaluate=evaluate,
                           out=other_eval_file(workdir, split_name, data_dir),
                           extra={"data_dir": os.path.abspath(data_dir), "encoding": counts})
