"""The idle-fraction profile of Phi-Nav's collection: the trace parser
(phinav_jax/evaluation/profile.py) on small synthetic traces, the order of `phinav.overlapped` with
the host overlap on and off, and `experiments/profile_phinav.py` end to end on the tiny preset
with the narrator (both orders give the same trajectories and buffers)."""

from __future__ import annotations

import gzip
import json

import jax
import numpy as np
import pytest

from phinav_jax.evaluation import profile as pr
from phinav_jax.training import phinav
from tests.conftest import build_tiny


def meta(pid, name, tid=None):
    if tid is None:
        return {"ph": "M", "pid": pid, "name": "process_name", "args": {"name": name}}
    return {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": name}}


def ev(pid, tid, ts, dur, name="op", hlo=True):
    return {"ph": "X", "pid": pid, "tid": tid, "ts": ts, "dur": dur, "name": name,
            "args": {"hlo_op": name, "hlo_module": "jit_f"} if hlo else {}}


def test_intervals_merge_clip_and_intersect():
    assert pr.merge_intervals([(5, 7), (0, 2), (1, 3), (3, 4), (6, 6.5), (9, 9)]) == [
        (0, 4), (5, 7)]
    assert pr.total([(0, 10), (2, 3), (8, 12)]) == 12
    assert pr.clip([(0, 4), (5, 7), (9, 12)], 3, 10) == [(3, 4), (5, 7), (9, 10)]
    assert pr.intersection([(0, 4), (6, 10)], [(3, 7), (9, 20)]) == 1 + 1 + 1


CPU_TRACE = [
    meta(1, "/host:CPU"), meta(1, "python", 10), meta(1, "tf_XLAEigen/123", 11),
    meta(1, "tf_XLAEigen/-456", 12), meta(1, "tf_XLAPjRtCpuClient/7", 13),
    ev(1, 10, 100, 1000, "phinav/collect", hlo=False),  # the window: [100, 1100)
    ev(1, 10, 300, 200, "phinav/stage2", hlo=False), ev(1, 10, 700, 300, "phinav/stage2",
                                                         hlo=False),
    ev(1, 11, 50, 150),  # [100, 200) inside the window
    ev(1, 12, 150, 100), ev(1, 12, 160, 20),  # overlapping and nested: [150, 250)
    ev(1, 13, 400, 100),  # [400, 500): half of the first Stage 2
    ev(1, 11, 1000, 500),  # [1000, 1100) inside
    ev(1, 13, 600, 50, "ThreadpoolListener::Record", hlo=False),  # not an XLA op
    {"ph": "i", "pid": 1, "tid": 11, "ts": 800, "name": "marker"},
    ev(1, 10, 2000, 100),  # outside the window
]


def test_cpu_idle_fraction_counts_the_threads_running_xla_ops():
    p = pr.idle_profile(CPU_TRACE)
    busy = (250 - 100) + (500 - 400) + (1100 - 1000)  # 350 us
    assert p["wall_s"] == pytest.approx(1000e-6)
    assert p["device_busy_s"] == pytest.approx(busy * 1e-6)
    assert p["idle_fraction"] == pytest.approx(1 - busy / 1000)
    assert p["host_s"] == pytest.approx(500e-6)
    assert p["host_device_busy_s"] == pytest.approx(100e-6)
    assert p["tracks"] == ["/host:CPU tf_XLAEigen x2", "/host:CPU tf_XLAPjRtCpuClient"]
    with pytest.raises(ValueError, match="phinav/nothing"):
        pr.idle_profile(CPU_TRACE, window="phinav/nothing")


def test_gpu_idle_fraction_counts_the_stream_tracks_only():
    trace = [
        meta(1, "/host:CPU"), meta(1, "python", 10), meta(1, "tf_XLAPjRtCpuClient/1", 11),
        meta(2, "/device:GPU:0"), meta(2, "Stream #14(Compute)", 20), meta(2, "XLA Modules", 21),
        meta(2, "XLA Ops", 22), meta(2, "Stream #18(MemcpyD2H)", 23),
        ev(1, 10, 0, 100, "phinav/collect", hlo=False),
        ev(1, 11, 0, 100),  # host-side events naming an op: not the device
        ev(2, 21, 0, 100, "jit_rollout"),  # the module's span, gaps included: not counted
        ev(2, 20, 10, 20, "fusion.1"), ev(2, 20, 25, 15, "fusion.2"),  # [10, 40)
        ev(2, 23, 60, 10, "memcpy", hlo=False),  # [60, 70)
    ]
    p = pr.idle_profile(trace)
    assert p["device_busy_s"] == pytest.approx(40e-6)
    assert p["idle_fraction"] == pytest.approx(0.6)
    assert p["tracks"] == ["/device:GPU:0 Stream #14(Compute)",
                           "/device:GPU:0 Stream #18(MemcpyD2H)"]


def test_find_and_load_a_gzipped_trace(tmp_path):
    with pytest.raises(FileNotFoundError, match="perfetto_trace.json.gz"):
        pr.find_trace(tmp_path)
    run = tmp_path / "plugins" / "profile" / "2026_01_01_00_00_00"
    run.mkdir(parents=True)
    with gzip.open(run / pr.TRACE_FILE, "wt") as f:
        json.dump({"displayTimeUnit": "ns", "traceEvents": CPU_TRACE}, f)
    assert pr.load_trace(pr.find_trace(tmp_path)) == CPU_TRACE


def _overlapped_calls(overlap: bool, stage2: bool) -> list[str]:
    calls = []

    def dispatch(c):
        calls.append(f"rollout {c}")
        return c

    def prepare(c, job):
        assert job == c
        calls.append(f"device part {c}")
        return c

    phinav.overlapped(3, dispatch, prepare, lambda c: calls.append(f"host part {c}"), overlap,
                      stage2)
    return calls


@pytest.mark.parametrize("overlap, order", [
    (True, ["rollout 0", "rollout 1", "device part 0", "host part 0", "rollout 2",
            "device part 1", "host part 1", "device part 2", "host part 2"]),
    (False, ["rollout 0", "device part 0", "host part 0", "rollout 1", "device part 1",
             "host part 1", "rollout 2", "device part 2", "host part 2"]),
])
def test_collect_dispatches_ahead_only_with_the_overlap(overlap, order):
    assert _overlapped_calls(overlap, stage2=False) == order


def test_with_phinav_the_next_rollout_is_dispatched_between_stage2s_parts():
    # Stage 2's own device work (frames, the learned speaker) must not queue behind the next
    # rollout: that is dispatched after Stage 2's device part, before its host part
    assert _overlapped_calls(True, stage2=True) == [
        "rollout 0", "device part 0", "rollout 1", "host part 0", "device part 1", "rollout 2",
        "host part 1", "device part 2", "host part 2"]
    assert _overlapped_calls(False, stage2=True) == _overlapped_calls(False, stage2=False)


@pytest.fixture(scope="module")
def profiled(tmp_path_factory):
    from experiments import profile_phinav
    from phinav_jax.data.dataset import load_split
    from phinav_jax.scoring import navclip

    root = tmp_path_factory.mktemp("profile")
    build_tiny(root / "data")
    clip_cfg = navclip.NavCLIPConfig.tiny(len(load_split(root / "data", "train").vocab))
    navclip.save(root / "clip", navclip.init(clip_cfg, jax.random.key(0), (16, 16)), clip_cfg)
    cfg = profile_phinav.ProfileConfig(  # a random navclip: TIAW's parts run, lambda is noise
        data_dir=str(root / "data"), size="tiny", speaker="narrator",
        navclip_dir=str(root / "clip"), collect_batch=3, chunks=2, rollout_steps=24,
        landmark_workers=(0, 2), out_dir=str(root / "out"), out=str(root / "benchmarks.md"),
        json=str(root / "benchmarks.json"), command="test")
    return root, profile_phinav.run(cfg, log=lambda s: None)


@pytest.mark.slow
def test_the_script_profiles_both_orders_and_writes_its_section(profiled):
    root, result = profiled
    rows = {r["overlap"]: r for r in result["rows"]}
    names = ["on", "off", "on, spaCy x2", "off, spaCy x2"]  # each order, each process count
    assert list(rows) == names
    assert [r["landmark_workers"] for r in rows.values()] == [0, 0, 2, 2]
    for r in rows.values():
        assert 0 < r["device_busy_s"] <= r["wall_s"] and 0 <= r["idle_fraction"] < 1
        assert 0 < r["host_s"] < r["wall_s"] and r["device_events"] > 0
        parts = r["phases"]  # Stage 2's annotated parts, within its own time
        assert set(parts) == {"frames", "speaker", "landmarks", "scorer"}
        assert all(p["device_busy_s"] <= p["host_s"] for p in parts.values())
        assert sum(p["host_s"] for p in parts.values()) <= r["host_s"] + 1e-6
        assert parts["landmarks"]["host_s"] > 0 and parts["scorer"]["device_busy_s"] > 0
    assert rows["off"]["host_device_busy_s"] < rows["off"]["host_s"]
    assert result["meta"]["tracks"] and result["meta"]["identical"] is True
    saved = json.loads((root / "out" / "profile.json").read_text())
    assert [r["overlap"] for r in saved["rows"]] == names
    key = "cpu/profile/narrator"
    assert json.loads((root / "benchmarks.json").read_text())[key]["rows"] == saved["rows"]
    md = (root / "benchmarks.md").read_text()
    assert f"<!-- benchmark: {key} -->" in md and "| on |" in md and "| off, spaCy x2 |" in md
    assert "Stage 2 parts s: frames / speaker / landmarks / scorer" in md


@pytest.mark.slow
def test_a_non_default_speaker_batch_gets_a_section_of_its_own(profiled):
    from experiments import profile_phinav

    _, result = profiled
    assert result["meta"]["speaker_batch"] == 32  # the config's, recorded
    key = profile_phinav.profile_key
    assert key({"device": "H100", "speaker": "learned", "speaker_batch": 32}) == \
        "H100/profile/learned"
    assert key({"device": "H100", "speaker": "learned", "speaker_batch": 512}) == \
        "H100/profile/learned/speaker-b512"
    assert key({"device": "H100", "speaker": "narrator", "speaker_batch": 512}) == \
        "H100/profile/narrator"  # the narrator has no batch
    assert key({"device": "H100", "speaker": "learned", "speaker_batch": 32,
                "variant": "batch-2048"}) == "H100/profile/learned/batch-2048"
    assert result["meta"]["variant"] == ""  # none asked: the default key


def test_a_variant_that_is_no_key_suffix_is_refused(tmp_path):
    from experiments import profile_phinav

    cfg = profile_phinav.ProfileConfig(variant="a/b", out_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"variant: 'a/b' is not a key suffix"):
        profile_phinav.run(cfg)


@pytest.mark.slow
def test_both_orders_give_the_same_trajectories_and_buffers(profiled):
    _, result = profiled
    on = result["runs"]["on"]
    for name in ("off", "on, spaCy x2"):  # the order and spaCy's processes change nothing
        other = result["runs"][name]
        for a, b in zip(jax.tree.leaves(on["traj"]), jax.tree.leaves(other["traj"])):
            np.testing.assert_array_equal(a, b)
        (buf_on,), (buf_other,) = on["buffers"], other["buffers"]
        # every rollout, and the hindsight pairs whose (random navclip's) lambda is > 0
        assert 6 <= buf_on.size == buf_other.size <= 2 * 6
        for k, v in buf_on.state_dict().items():
            np.testing.assert_array_equal(v, buf_other.state_dict()[k], err_msg=f"{name}: {k}")


@pytest.mark.slow
def test_a_real_capture_reads_the_same_from_the_xplane_and_the_perfetto_json(tmp_path):
    f = jax.jit(lambda x: jax.numpy.tanh(x @ x).sum())
    x = jax.numpy.ones((64, 64))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        with jax.profiler.TraceAnnotation("phinav/collect"):
            for _ in range(3):
                with jax.profiler.TraceAnnotation("phinav/stage2"):
                    f(x).block_until_ready()
    events, source = pr.load_events(tmp_path)
    assert source.name.endswith(".xplane.pb")
    from_xplane = pr.idle_profile(events)
    from_json = pr.idle_profile(pr.load_trace(pr.find_trace(tmp_path)))
    assert from_xplane["host_spans"] == from_json["host_spans"] == 3
    assert from_xplane["device_events"] == from_json["device_events"] > 0
    assert from_xplane["tracks"] == from_json["tracks"] != []
    for k in ("wall_s", "device_busy_s", "idle_fraction", "host_s", "host_device_busy_s"):
        assert from_xplane[k] == pytest.approx(from_json[k], rel=1e-6, abs=1e-9), k
    assert 0 < from_xplane["device_busy_s"] < from_xplane["wall_s"]
