"""The pre-registered protocol of the controlled test (issue 42): loads and validates a protocol
file (experiments/protocols/phinav_claims.json), reads the arms' per-episode records and
evaluates every claim with the paired hierarchical bootstrap (`phinav_jax.evaluation.stats`),
Holm-Bonferroni over the primary claims.

  python -m experiments.protocol --protocol=experiments/protocols/phinav_claims.json  # validate
  python -m experiments.protocol --arm=B1_cma_d=runs/b1/seed0,runs/b1/seed1 \\
      --arm=phinav_learned_cma_d=runs/p/seed0,runs/p/seed1 --out=analysis.json --forest=f.png
  python -m experiments.protocol --runs_root=runs/arms --out=a.json  # experiments.run_arms' arms
  python -m experiments.protocol --calibrate=small --effect=0.02 --reps=300  # the rules' rates

Each policy arm names its training config (experiments/configs/*.py) and the overrides that make
it that arm (`arm_config` builds it); an arm with `share` < 1 trains on that share of the expert
episodes, and the analysis refuses a run of it whose speaker, navclip or waypoint predictor was
trained on another (`check_run`, `phinav_jax.data.expert_share`).

The protocol is JSON, not Python: a pre-registered file must be data that cannot run code or
change with an import, its bytes hashable (`Protocol.digest`) to show it was not edited after
the results, and readable by other tools.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from phinav_jax.evaluation import metrics, stats

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PROTOCOL = ROOT / "experiments" / "protocols" / "phinav_claims.json"
ARM_KINDS = ("policy", "instruction_source")
# instruction-source arms are measured by TIAW's weight per path, policies by METRIC_KEYS
KIND_METRICS = {"policy": tuple(metrics.METRIC_KEYS), "instruction_source": ("lambda",)}
_TOP = ("name", "version", "presets", "split", "primary_metric", "secondary_metrics", "seeds",
        "arms", "claims", "analysis")
_ANALYSIS = ("resamples", "level", "alpha", "correction", "pair_seeds")
ARM_FIELDS = ("agent", "kind", "description", "config", "overrides", "share", "match_compute")
# The sections of a training config (experiments/configs/common.py) an override may set.
CONFIG_SECTIONS = ("trainer", "phinav", "expert", "etp", "policy", "env", "eval", "augment",
                   "mesh", "seed", "num_seeds")
TOP_KEYS = ("seed", "num_seeds")  # the config's keys outside a section


class ProtocolError(ValueError):
    """A protocol file or an analysis input that does not fit the protocol."""


@dataclasses.dataclass(frozen=True)
class Claim:
    id: str
    text: str
    a: str  # the arm claimed better
    b: str
    primary: bool
    metric: str  # the verdict's metric
    margin: float  # > 0: non-inferiority ("a reaches b")


@dataclasses.dataclass(frozen=True)
class Protocol:
    name: str
    path: str
    digest: str  # sha256 of the file's bytes, first 16 hex
    presets: tuple[str, ...]
    split: str
    development_split: str  # where decisions are made (val_unseen); `split` is reported
    primary_metric: str
    secondary_metrics: tuple[str, ...]
    seeds: tuple[int, ...]
    arms: dict[str, dict]
    claims: tuple[Claim, ...]
    analysis: dict


def _need(obj: Mapping, key: str, where: str, kind):
    if key not in obj:
        raise ProtocolError(f"{where}: missing field {key!r}")
    if not isinstance(obj[key], kind):
        raise ProtocolError(f"{where}: field {key!r} must be a {getattr(kind, '__name__', kind)}, "
                            f"got {obj[key]!r}")
    return obj[key]


def _metric(name: str, where: str, allowed: Sequence[str]) -> str:
    if name not in allowed:
        raise ProtocolError(f"{where}: unknown metric {name!r}; expected one of "
                            f"{', '.join(allowed)}")
    return name


def load_protocol(path: str | os.PathLike = DEFAULT_PROTOCOL) -> Protocol:
    """Reads and validates a protocol file.

    Args:
        path: The JSON file.

    Returns:
        The `Protocol`.

    Raises:
        ProtocolError: A missing file or field, an unknown metric (not in metrics.METRIC_KEYS)
            or arm (not in the protocol's own arms), a claim on undeclared arms; one line,
            naming the file and the field.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
        doc = json.loads(raw)
    except OSError as e:
        raise ProtocolError(f"{path}: cannot read the protocol ({e.strerror})") from e
    except ValueError as e:
        raise ProtocolError(f"{path}: not JSON ({e})") from e
    where = str(path)
    if not isinstance(doc, dict):
        raise ProtocolError(f"{where}: the top level must be an object")
    for key in _TOP:
        _need(doc, key, where, object)
    arms = _need(doc, "arms", where, dict)
    if not arms:
        raise ProtocolError(f"{where}: field 'arms' declares no arm")
    for name, arm in arms.items():
        if not isinstance(arm, dict):
            raise ProtocolError(f"{where}: arms.{name} must be an object")
        _check_arm(where, name, arm, arms)
    nav = KIND_METRICS["policy"]
    primary = _metric(_need(doc, "primary_metric", where, str), f"{where}: primary_metric", nav)
    secondary = tuple(_metric(m, f"{where}: secondary_metrics", nav)
                      for m in _need(doc, "secondary_metrics", where, list))
    seeds = _need(doc, "seeds", where, list)
    if not seeds or not all(isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds):
        raise ProtocolError(f"{where}: field 'seeds' must be distinct integers, got {seeds!r}")
    analysis = _need(doc, "analysis", where, dict)
    for key in _ANALYSIS:
        _need(analysis, key, f"{where}: analysis", object)
    if analysis["correction"] != "holm":
        raise ProtocolError(f"{where}: analysis.correction: unknown {analysis['correction']!r}; "
                            "expected 'holm'")
    if not (isinstance(analysis["resamples"], int) and analysis["resamples"] >= 100):
        raise ProtocolError(f"{where}: analysis.resamples must be an integer >= 100")
    for key in ("match_fewer", "match_more"):  # optional: 0.05 when absent (check_spends)
        if key in analysis and not (isinstance(analysis[key], (int, float))
                                    and 0 <= analysis[key] < 1):
            raise ProtocolError(f"{where}: analysis.{key} must be a share in [0, 1), got "
                                f"{analysis[key]!r}")
    claims, ids = [], set()
    for i, c in enumerate(_need(doc, "claims", where, list)):
        cw = f"{where}: claims[{i}]"
        if not isinstance(c, dict):
            raise ProtocolError(f"{cw} must be an object")
        cid = _need(c, "id", cw, str)
        if cid in ids:
            raise ProtocolError(f"{cw}: claim id {cid!r} appears twice")
        ids.add(cid)
        cw = f"{where}: claim {cid!r}"
        for side in ("a", "b"):
            arm = _need(c, side, cw, str)
            if arm not in arms:
                raise ProtocolError(f"{cw}: unknown arm {arm!r} (field {side!r}); declare it "
                                    "under 'arms'")
        kinds = {arms[c["a"]].get("kind", "policy"), arms[c["b"]].get("kind", "policy")}
        if len(kinds) != 1:
            raise ProtocolError(f"{cw}: compares a policy with an instruction source")
        metric = _metric(c.get("metric", primary), f"{cw}: metric", KIND_METRICS[kinds.pop()])
        margin = c.get("margin", 0.0)
        if not isinstance(margin, (int, float)) or margin < 0:
            raise ProtocolError(f"{cw}: margin must be a number >= 0, got {margin!r}")
        claims.append(Claim(cid, _need(c, "text", cw, str), c["a"], c["b"],
                            bool(c.get("primary", False)), metric, float(margin)))
    return Protocol(name=str(doc["name"]), path=str(path),
                    digest=hashlib.sha256(raw).hexdigest()[:16],
                    presets=tuple(doc["presets"]), split=str(doc["split"]),
                    development_split=str(doc.get("development_split", "val_unseen")),
                    primary_metric=primary, secondary_metrics=secondary, seeds=tuple(seeds),
                    arms=arms, claims=tuple(claims), analysis=analysis)


def _check_arm(where: str, name: str, arm: dict, arms: Mapping[str, dict]) -> None:
    """One arm's fields: its kind; a policy's config file, overrides and share."""
    aw = f"{where}: arms.{name}"
    unknown = sorted(set(arm) - set(ARM_FIELDS))
    if unknown:
        raise ProtocolError(f"{aw}: unknown field {unknown[0]!r}; expected some of "
                            f"{', '.join(ARM_FIELDS)}")
    kind = arm.get("kind", "policy")
    if kind not in ARM_KINDS:
        raise ProtocolError(f"{aw}.kind: unknown kind {kind!r}; expected one "
                            f"of {', '.join(ARM_KINDS)}")
    if kind != "policy":
        return
    config = _need(arm, "config", aw, str)
    if not (ROOT / config).is_file():
        raise ProtocolError(f"{aw}.config: {config} not found (a file of experiments/configs)")
    overrides = _need(arm, "overrides", aw, dict)
    for key, value in overrides.items():
        parts = key.split(".")
        if parts[0] not in CONFIG_SECTIONS or (len(parts) < 2) != (parts[0] in TOP_KEYS):
            raise ProtocolError(f"{aw}.overrides: {key!r} is no config key (sections: "
                                f"{', '.join(CONFIG_SECTIONS)})")
        if not isinstance(value, (str, int, float, bool)):
            raise ProtocolError(f"{aw}.overrides: {key!r} must be a string, number or bool, "
                                f"got {value!r}")
    share = arm.get("share", 1.0)
    if not isinstance(share, (int, float)) or not 0.0 < share <= 1.0:
        raise ProtocolError(f"{aw}.share must be a number in (0, 1], got {share!r}")
    if float(overrides.get("expert.fraction", 1.0)) != float(share):
        raise ProtocolError(f"{aw}: share {share} but overrides set expert.fraction "
                            f"{overrides.get('expert.fraction', 1.0)}; make them the same")
    match = arm.get("match_compute")
    if match is not None and (match not in arms or match == name):
        raise ProtocolError(f"{aw}.match_compute: unknown arm {match!r}; name another declared "
                            "arm")


def config_node(config, key: str):
    """(the ConfigDict holding dotted `key`, its last part), or (None, that part) where the
    config has no such key."""
    *parents, leaf = key.split(".")
    node = config
    for k in parents:
        node = node.get(k) if hasattr(node, "get") else None
    if node is None or not hasattr(node, "keys") or leaf not in node.keys():
        return None, leaf
    return node, leaf


def arm_config(protocol: Protocol, name: str, size: str = "small"):
    """The training config of policy arm `name`: its config file's `get_config(size)` with the
    arm's overrides set (an override of a key the config lacks is an error naming it)."""
    import importlib.util

    if name not in protocol.arms:
        raise ProtocolError(f"unknown arm {name!r}: not declared in {protocol.path}")
    arm = protocol.arms[name]
    if arm.get("kind", "policy") != "policy":
        raise ProtocolError(f"arm {name!r} is an instruction source: it has no training config")
    spec = importlib.util.spec_from_file_location(f"_protocol_config_{name}", ROOT / arm["config"])
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config(size)
    for key, value in arm["overrides"].items():
        node, leaf = config_node(config, key)
        if node is None:
            raise ProtocolError(f"arm {name!r}: override {key!r} is not a key of "
                                f"{arm['config']}'s config")
        node[leaf] = value
    return config


def check_run(protocol: Protocol, name: str, run_dir: str | os.PathLike) -> list[dict]:
    """Refuses a run of arm `name` that trained on another share of the expert episodes than the
    arm declares, or whose speaker, navclip or waypoint predictor was trained on more (or other)
    episodes than the run (`phinav_jax.data.expert_share.check_asset`). Returns the assets'
    records.

    Raises:
        ProtocolError: one line naming the run or the asset, and the fix.
    """
    from phinav_jax.data import expert_share
    from phinav_jax.training.run import load_run_config

    arm = protocol.arms[name]
    share = float(arm.get("share", 1.0))
    try:
        config = load_run_config(run_dir)
    except (OSError, ValueError) as e:
        raise ProtocolError(f"arm {name!r}: {run_dir}: cannot read the run's config ({e})") from e
    expert = config.get("expert", {})
    fraction, seed = float(expert.get("fraction", 1.0)), int(expert.get("subset_seed", 0))
    if fraction != share:
        raise ProtocolError(f"arm {name!r}: {run_dir} trained on {100 * fraction:g}% of the "
                            f"expert episodes, the arm declares {100 * share:g}%")
    phinav, assets = config.get("phinav", {}), []
    if phinav.get("enabled", False):
        if phinav.get("speaker") == "learned":
            assets.append(("speaker", phinav.get("speaker_dir", "")))
        if phinav.get("lambda_mode") != "fixed" and phinav.get("scorer") == "navclip":
            assets.append(("navclip", phinav.get("navclip_dir", "")))
    if config.get("etp", {}).get("waypoint_dir"):
        assets.append(("waypoint predictor", config["etp"]["waypoint_dir"]))
    records = []
    for what, path in assets:
        try:
            records.append(expert_share.check_asset(path, fraction, seed,
                                                    f"arm {name!r}, {run_dir}: its {what}"))
        except expert_share.ShareError as e:
            raise ProtocolError(str(e)) from e
    return records


def load_arm(name: str, run_dirs: Sequence[str | os.PathLike], split: str) -> stats.Arm:
    """An arm from its runs' per-episode records (`episodes_<split>.jsonl.gz`, one or more seeds
    each); a seed found in two runs is an error naming the arm."""
    records = []
    seen: dict[int, str] = {}
    for d in run_dirs:
        recs = stats.read_records(stats.records_path(d, split))
        for s in sorted({r["seed"] for r in recs}):
            if s in seen:
                raise ProtocolError(f"arm {name!r}: seed {s} is in both {seen[s]} and {d}")
            seen[s] = str(d)
        records += recs
    return stats.arm_from_records(name, records)


def arm_spend(run_dirs: Sequence[str | os.PathLike]) -> dict:
    """What an arm's runs spent, from their run.json, metrics.jsonl and config.json: gradient
    updates a seed (`updates`: the mean over the seeds of all its runs, each seed's in
    `seed_updates`; a run.json from before `seed_updates` gives its seed 0's count for each of
    its seeds), entries per update, and summed over the runs the env steps collected, hindsight
    pairs and training wall time; the devices, and the commits and code fingerprints they ran
    at (a folder of records without a training run's run.json and config.json is listed in
    "unrecorded")."""
    out = {"updates": 0, "seed_updates": [], "entries_per_update": set(), "env_steps": 0,
           "hindsight_pairs": 0, "train_wall_s": 0.0, "devices": set(), "commits": set(),
           "code_versions": set(), "unrecorded": []}
    for d in run_dirs:
        d = Path(d)
        try:
            run = json.loads((d / "run.json").read_text())
            config = json.loads((d / "config.json").read_text())
        except (OSError, ValueError):
            out["unrecorded"].append(str(d))
            continue
        out["seed_updates"] += [int(n) for n in run.get(
            "seed_updates", [run["updates"]] * len(run.get("seeds", [0])))]
        out["train_wall_s"] += float(run["train_wall_s"])
        out["devices"].add(str(run.get("device", "unknown")))
        out["commits"].add(str(run.get("commit", "unknown")))
        out["code_versions"].add(str(run.get("code_version", "unknown")))
        out["entries_per_update"].add(int(config["trainer"]["batch_size"]))
        metrics_file = d / "metrics.jsonl"
        for line in (metrics_file.read_text().splitlines() if metrics_file.is_file() else ()):
            rec = json.loads(line)
            out["env_steps"] += int(rec.get("collected_steps", 0))
            out["hindsight_pairs"] += int(rec.get("hindsight_pairs", 0))
    if out["seed_updates"]:
        out["updates"] = round(float(np.mean(out["seed_updates"])))
    return {k: sorted(v) if isinstance(v, set) else v for k, v in out.items()}


def check_spends(protocol: Protocol, spends: Mapping[str, dict]) -> None:
    """Refuses arms of one analysis that ran at different code fingerprints, and an arm whose
    updates are not matched to those of the arm its `match_compute` names: fewer by more than
    the protocol's `analysis.match_fewer` or more by more than `analysis.match_more` (shares
    of the named arm's updates; 0.05 each when the protocol names none)."""
    versions = {v for s in spends.values() for v in s["code_versions"]} - {"unknown"}
    if len(versions) > 1:
        by = {n: s["code_versions"] for n, s in spends.items()}
        raise ProtocolError(f"the arms ran at {len(versions)} code fingerprints ({by}); rerun "
                            "them at one commit (experiments.run_arms)")
    fewer = float(protocol.analysis.get("match_fewer", 0.05))
    more = float(protocol.analysis.get("match_more", 0.05))
    for name, spend in spends.items():
        match = protocol.arms[name].get("match_compute")
        if match and match in spends:
            a, b = spend["updates"], spends[match]["updates"]
            if a < b * (1 - fewer) or a > b * (1 + more):
                raise ProtocolError(
                    f"arm {name!r} made {a} updates, its match_compute arm {match!r} {b}: "
                    f"outside {100 * fewer:g}% fewer to {100 * more:g}% more; the matched "
                    "compute does not hold")


def _missing_seeds(protocol: Protocol, arm: stats.Arm) -> str:
    missing = sorted(set(protocol.seeds) - set(arm.seeds))
    if not missing:
        return ""
    return (f"arm {arm.name} has {len(protocol.seeds) - len(missing)} of the "
            f"{len(protocol.seeds)} seeds the protocol names (missing {missing})")


def evaluate_claim(protocol: Protocol, claim: Claim, arms: Mapping[str, stats.Arm],
                   metric: str | None = None) -> dict:
    """The bootstrap of one claim on one metric, without its verdict (see `analyse`).

    Args:
        protocol: The protocol (its seeds and analysis settings).
        claim: One of its claims.
        arms: Arm name -> `stats.Arm` (per-episode records); an arm may be absent.
        metric: The metric (default: the claim's).

    Returns:
        {"metric", "comparison": Comparison.to_json() or None, "missing": why not evaluated}.
        An arm with fewer seeds than the protocol names is reported in "missing", never
        averaged; only the protocol's seeds are used.
    """
    metric = metric or claim.metric
    for side in (claim.a, claim.b):
        if side not in arms:
            return {"metric": metric, "comparison": None, "missing": f"arm {side} not run"}
        why = _missing_seeds(protocol, arms[side])
        if why:
            return {"metric": metric, "comparison": None, "missing": why}
    a, b = (_only_seeds(arms[n], protocol.seeds) for n in (claim.a, claim.b))
    an = protocol.analysis
    comp = stats.bootstrap_diff(a, b, metric, paired_seeds=bool(an["pair_seeds"]),
                                resamples=int(an["resamples"]), level=float(an["level"]),
                                seed=int(an.get("bootstrap_seed", 0)))
    return {"metric": metric, "comparison": comp.to_json(), "missing": ""}


def _only_seeds(arm: stats.Arm, seeds: Sequence[int]) -> stats.Arm:
    keep = [i for i, s in enumerate(arm.seeds) if s in set(seeds)]
    return dataclasses.replace(arm, seeds=tuple(arm.seeds[i] for i in keep),
                               values={k: v[keep] for k, v in arm.values.items()})


def analyse(protocol: Protocol, arms: Mapping[str, stats.Arm]) -> dict:
    """Every claim: its bootstrap on its metric, Holm over the primary claims evaluated, the
    verdict; the secondary metrics' intervals beside (no verdict).

    Args:
        protocol: The protocol.
        arms: Arm name -> `stats.Arm`.

    Returns:
        {"protocol", "digest", "split", "alpha", "claims": [{id, text, a, b, primary, metric,
        margin, comparison, p_holm, verdict, secondary}]}, JSON-ready.
    """
    unknown = sorted(set(arms) - set(protocol.arms))
    if unknown:
        raise ProtocolError(f"unknown arm {unknown[0]!r}: not declared in {protocol.path}")
    alpha = float(protocol.analysis["alpha"])
    rows = []
    for c in protocol.claims:
        res = evaluate_claim(protocol, c, arms)
        kind = protocol.arms[c.a].get("kind", "policy")
        secondary = {m: evaluate_claim(protocol, c, arms, m)["comparison"]
                     for m in protocol.secondary_metrics
                     if kind == "policy" and res["comparison"] is not None}
        rows.append(dataclasses.asdict(c) | {"comparison": res["comparison"],
                                             "missing": res["missing"], "p_holm": None,
                                             "secondary": secondary})
    primary = [r for r in rows if r["primary"] and r["comparison"]]
    for r, p in zip(primary, stats.holm([r["comparison"]["p_value"] for r in primary])):
        r["p_holm"] = float(p)
    for r in rows:
        if r["comparison"] is None:
            r["verdict"] = f"inconclusive ({r['missing']})"
            continue
        comp = stats.Comparison(**{k: tuple(v) if k == "seeds" else v
                                   for k, v in r["comparison"].items()})
        r["verdict"] = stats.verdict(comp, r["metric"] not in stats.LOWER_IS_BETTER,
                                     r["margin"], r["p_holm"] if r["primary"] else None, alpha)
    return {"protocol": protocol.name, "digest": protocol.digest, "split": protocol.split,
            "alpha": alpha, "primary_claims": len(primary), "claims": rows}


def format_analysis(result: dict) -> str:
    """One line per claim: verdict, the difference [CI] and p (Holm-adjusted for primaries)."""
    lines = [f"protocol {result['protocol']} ({result['digest']}), split {result['split']}"]
    for r in result["claims"]:
        comp = r["comparison"]
        if comp is None:
            lines.append(f"{r['verdict']}: {r['text']}")
            continue
        scale = 1.0 if r["metric"] in ("tl", "ne", "lambda") else 100.0
        holm = f", Holm p = {r['p_holm']:.3g}" if r["p_holm"] is not None else ""
        lines.append(f"{r['verdict']}: {r['text']} ({r['metric']} {r['a']} - {r['b']} = "
                     f"{stats.format_comparison(stats.Comparison(**comp), scale)}{holm})")
    for name, sp in sorted(result.get("spend", {}).items()):
        if sp["unrecorded"] and not sp["commits"]:
            lines.append(f"spent by {name}: not recorded (no run.json in "
                         f"{', '.join(sp['unrecorded'])})")
            continue
        lines.append(f"spent by {name}: {sp['updates']} updates a seed of "
                     f"{'/'.join(map(str, sp['entries_per_update']))} entries, "
                     f"{sp['env_steps']} env steps, {sp['hindsight_pairs']} hindsight pairs, "
                     f"{sp['train_wall_s']:.0f} s on {', '.join(sp['devices'])} at "
                     f"{', '.join(sp['commits'])} (code {', '.join(sp['code_versions'])})")
    return "\n".join(lines)


def _std_overlap_held(a: np.ndarray, b: np.ndarray) -> bool:
    """The rule the bootstrap replaced: held when the means differ by more than the sum of the
    two ddof-0 stds over seeds, in A's favour."""
    return bool(a.mean() - b.mean() > a.std() + b.std())


def simulate_calibration(houses: int, paths: int, per_path: int, seeds: int, effect: float,
                         reps: int = 200, resamples: int = 1000, base: float = 0.4,
                         house_sd: float = 0.1, path_sd: float = 0.15, seed_sd: float = 0.02,
                         paired_seeds: bool = True, seed: int = 0) -> dict:
    """How often each rule says "held" for a simulated controlled test.

    Episodes succeed with probability base + house + path + seed effect (+ `effect` for arm A),
    clipped to [0.01, 0.99]; both arms share the house and path effects (the same episodes),
    each (arm, seed) has its own seed effect. Per rep: the bootstrap verdict (its CI above 0)
    and the std-overlap rule on the per-seed SRs.

    Args:
        houses, paths, per_path: The split's layout (houses, paths a house, episodes a path).
        seeds: Seeds per arm.
        effect: The true difference of success probability, A - B.
        reps: Simulated tests.
        resamples: The bootstrap's, per test.
        base, house_sd, path_sd, seed_sd: The simulation's success model.
        paired_seeds: The bootstrap's seed pairing.
        seed: The simulation's seed.

    Returns:
        {"bootstrap_held", "std_overlap_held", "ci_covers_effect", "seed_sr_std"} rates and the
        mean std of an arm's per-seed SR.
    """
    rng = np.random.default_rng([seed, 0xCA1])
    n = houses * paths * per_path
    house = np.repeat(np.arange(houses), paths * per_path)  # [E]
    traj = np.arange(n) // per_path + 1  # [E]
    scenes = np.array([f"scenes/test_{h:03d}.xml" for h in house])
    held = overlap = covers = 0
    spread = []
    for r in range(reps):
        p0 = base + rng.normal(0, house_sd, houses)[house] \
            + rng.normal(0, path_sd, houses * paths)[traj - 1]  # [E]
        arms = []
        for eff in (effect, 0.0):
            prob = np.clip(p0 + eff + rng.normal(0, seed_sd, (seeds, 1)), 0.01, 0.99)  # [K, E]
            arms.append((rng.random((seeds, n)) < prob).astype(np.float64))
        a, b = (stats.Arm(name, tuple(range(seeds)), np.arange(n), traj, scenes, {"sr": v})
                for name, v in zip("AB", arms))
        comp = stats.bootstrap_diff(a, b, "sr", paired_seeds=paired_seeds, resamples=resamples,
                                    seed=r)
        held += comp.ci_low > 0
        covers += comp.ci_low <= effect <= comp.ci_high
        overlap += _std_overlap_held(arms[0].mean(1), arms[1].mean(1))
        spread.append(arms[1].mean(1).std(ddof=1))
    return {"bootstrap_held": held / reps, "std_overlap_held": overlap / reps,
            "ci_covers_effect": covers / reps, "seed_sr_std": float(np.mean(spread))}


def _parse_arm(spec: str) -> tuple[str, list[str]]:
    name, sep, dirs = spec.partition("=")
    if not sep or not name or not dirs:
        raise ProtocolError(f"--arm: {spec!r} is not NAME=DIR[,DIR...]")
    return name, [d for d in dirs.split(",") if d]


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m experiments.protocol",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--protocol", default=str(DEFAULT_PROTOCOL))
    ap.add_argument("--arm", action="append", default=[],
                    help="NAME=DIR[,DIR...]: the run folders of one arm (one per seed)")
    ap.add_argument("--runs_root", default="", help="the root of experiments.run_arms: "
                    "every arm with a run folder there that has the split's records")
    ap.add_argument("--split", default="", help="default: the protocol's split")
    ap.add_argument("--out", default="", help="write the analysis JSON here")
    ap.add_argument("--forest", default="", help="draw the forest plot PNG here")
    ap.add_argument("--calibrate", default="", metavar="PRESET",
                    help="simulate how often the bootstrap and the std-overlap rule say held, "
                    "on PRESET's test layout with the protocol's seeds (--effect, --reps)")
    ap.add_argument("--effect", type=float, default=0.0, help="--calibrate's true SR difference")
    ap.add_argument("--reps", type=int, default=200, help="--calibrate's simulated tests")
    args = ap.parse_args(argv)
    try:
        for flag, value in (("--out", args.out), ("--forest", args.forest)):
            if value and Path(value).exists():  # never overwrite a file this did not write
                raise ProtocolError(f"{flag}: {value} exists; pick a new path")
        proto = load_protocol(args.protocol)
        if args.calibrate:
            from phinav_jax.data.presets import get_preset

            try:
                preset = get_preset(args.calibrate)
            except ValueError as e:
                raise ProtocolError(f"--calibrate: {e}") from e
            paths = -(-preset.episodes["test"] // preset.instructions_per_path)
            res = simulate_calibration(preset.test_scenes, paths // preset.test_scenes,
                                       preset.instructions_per_path, len(proto.seeds),
                                       args.effect, args.reps,
                                       paired_seeds=bool(proto.analysis["pair_seeds"]))
            print(json.dumps({"preset": preset.name, "seeds": len(proto.seeds),
                              "effect": args.effect, "reps": args.reps} | res))
            return 0
        specs = list(args.arm)
        if args.runs_root:
            split = args.split or proto.split
            specs += [f"{n}={Path(args.runs_root) / n}" for n in proto.arms
                      if stats.records_path(Path(args.runs_root) / n, split).is_file()]
            if not specs:
                raise ProtocolError(f"--runs_root: no arm under {args.runs_root} has records of "
                                    f"{split}; run experiments.run_arms first")
        if not specs:
            print(f"{proto.path}: {len(proto.arms)} arms, {len(proto.claims)} claims "
                  f"({sum(c.primary for c in proto.claims)} primary), {len(proto.seeds)} seeds, "
                  f"split {proto.split}, digest {proto.digest}: valid")
            return 0
        arms, spends = {}, {}
        for spec in specs:
            name, dirs = _parse_arm(spec)
            if name not in proto.arms:
                raise ProtocolError(f"--arm: unknown arm {name!r}; the protocol declares "
                                    f"{', '.join(sorted(proto.arms))}")
            for d in dirs:  # a training run's config: its share and its assets' shares
                if proto.arms[name].get("kind", "policy") == "policy" and \
                        (Path(d) / "config.json").is_file():
                    check_run(proto, name, d)
            arms[name] = load_arm(name, dirs, args.split or proto.split)
            if proto.arms[name].get("kind", "policy") == "policy":
                spends[name] = arm_spend(dirs)
        check_spends(proto, spends)
        result = analyse(proto, arms) | {"spend": spends}
        print(format_analysis(result))
        if args.out:
            from phinav_jax.data.r2r_format import write_report

            write_report(args.out, result, ensure_ascii=False)
        if args.forest:
            from phinav_jax.evaluation.figures import forest_plot

            forest_plot(result, args.forest)
    except (ProtocolError, stats.StatsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
