"""One compiled program per shape, and the persistent compilation cache (phinav_jax/
compile_cache.py): the programs a short training job compiles, counted from jax's compile log."""

from __future__ import annotations

import logging
import os
import stat
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs.cma_dagger import get_config
from phinav_jax import compile_cache
from phinav_jax.evaluation import rollouts
from phinav_jax.policy import cma
from phinav_jax.training.run import train_and_evaluate
from tests.conftest import build_tiny, tiny_run

# The job's own jitted programs (training/rollout.py, training/update.py, training/rollout.py's
# greedy evaluation, policy/cma.py's init): each must compile once per run, whatever the number
# of iterations, epochs and evaluation splits.
JOB_PROGRAMS = ("jit(rollout)", "jit(update)", "jit(run)", "jit(_init)")


def tiny_job(data: Path, iterations: int, epochs: int) -> dict:
    c = tiny_run(get_config("tiny"))
    c.data_dir = str(data)
    c.trainer.iterations, c.trainer.epochs = iterations, epochs
    return c.to_dict()


def run_counted(data: Path, workdir: Path, iterations: int, epochs: int):
    with compile_cache.CompileCounter() as counter:
        train_and_evaluate(tiny_job(data, iterations, epochs), workdir, log=lambda s: None)
    return counter


@pytest.fixture(scope="module")
def jobs(tmp_path_factory):
    """(1 iteration x 1 epoch, 2 iterations x 2 epochs) of the tiny job in this process."""
    root = tmp_path_factory.mktemp("compile")
    data = build_tiny(root / "data")
    short = run_counted(data, root / "short", 1, 1)
    longer = run_counted(data, root / "longer", 2, 2)
    return short, longer


@pytest.mark.slow
def test_job_programs_compile_once(jobs):
    short, longer = jobs
    for name in JOB_PROGRAMS:
        assert longer.counts[name] <= 1, (
            f"{name} compiled {longer.counts[name]} times in one run of 2 iterations x 2 epochs "
            f"and 2 evaluation splits; its shapes: {longer.shapes(name)}")
    # The rollout, the update and the evaluation were compiled by the first run (in-process
    # caches of the eager ops keep the rest); init once per process (module-level jit).
    for name in ("jit(rollout)", "jit(update)", "jit(run)"):
        assert short.counts[name] == 1, (name, dict(short.counts))


@pytest.mark.slow
def test_more_iterations_compile_nothing_more(jobs):
    short, longer = jobs
    extra = longer.counts - short.counts  # programs the longer run compiled more often
    assert not extra, (
        "more DAgger iterations / epochs compiled programs the short run did not: "
        + "; ".join(f"{name} x{n} (shapes {longer.shapes(name)})" for name, n in extra.items()))


def test_counter_names_a_new_shape():
    """The count is real: a program called at a new shape is one more compile, named."""
    f = jax.jit(lambda x: x * 2 + 1)
    with compile_cache.CompileCounter() as c:
        f(jnp.zeros(3))
        f(jnp.ones(3))
        f(jnp.zeros(5))
    assert c.counts["jit(<lambda>)"] == 2, dict(c.counts)
    assert len(c.shapes("jit(<lambda>)")) == 2


def test_init_param_shapes_do_not_depend_on_calls():
    """`cma.init` gives the same tree for the same sizes, and the depth layer follows the
    image size (the only obs-dependent parameter)."""
    config = cma.CMAConfig.tiny()
    a = jax.eval_shape(lambda k: cma.init(config, k, (16, 16)), jax.random.key(0))
    b = jax.eval_shape(lambda k: cma.init(config, k, (32, 32)), jax.random.key(0))
    sa = jax.tree.map(lambda x: x.shape, a)
    sb = jax.tree.map(lambda x: x.shape, b)
    assert sa.keys() == sb.keys()
    diff = [k for k in sa if sa[k] != sb[k]]
    assert diff == ["depth_linear"], diff


def test_bucket_tokens_keeps_instructions():
    t = np.array([[5, 6, 0], [7, 0, 0]], np.int32)
    out = rollouts.bucket_tokens(t, 4)
    assert out.shape == (2, 4) and (out[:, :3] == t).all() and (out[:, 3] == 0).all()
    assert rollouts.bucket_tokens(np.ones((1, 32), np.int32)).shape == (1, 32)


def test_resolve_order(monkeypatch, tmp_path):
    monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
    monkeypatch.setenv(compile_cache.JAX_ENV_VAR, str(tmp_path / "jax"))
    assert compile_cache.resolve() == tmp_path / "jax"
    monkeypatch.setenv(compile_cache.ENV_VAR, str(tmp_path / "ours"))
    assert compile_cache.resolve() == tmp_path / "ours"
    assert compile_cache.resolve(str(tmp_path / "flag")) == tmp_path / "flag"
    assert compile_cache.resolve("off") is None
    monkeypatch.delenv(compile_cache.ENV_VAR)
    monkeypatch.delenv(compile_cache.JAX_ENV_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.resolve() == tmp_path / "xdg" / "phinav_jax" / "xla"


@pytest.fixture
def restore_cache_config(monkeypatch):
    """Puts jax's cache settings (and the env var `enable` sets) back after a test."""
    keys = ("jax_enable_compilation_cache", "jax_compilation_cache_dir",
            "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes")
    saved = {k: getattr(jax.config, k) for k in keys}
    monkeypatch.setenv(compile_cache.ENV_VAR, os.environ.get(compile_cache.ENV_VAR, ""))
    state = dict(compile_cache._state)
    yield
    for k, v in saved.items():
        jax.config.update(k, v)
    compile_cache._state.update(state)
    from jax.experimental.compilation_cache import compilation_cache as jax_cc

    jax_cc.reset_cache()  # reopened at the next compile, in the suite's folder again


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_unwritable_dir_warns_once_and_runs_without(tmp_path, restore_cache_config):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    compile_cache._state["warned"] = False
    lines = []
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert compile_cache.enable(str(ro / "cache"), log=lines.append) is None
        assert compile_cache.enable(str(ro / "cache"), log=lines.append) is None
    assert len(lines) == 1 and "cannot be written" in lines[0] and "--compilation_cache" in lines[0]
    assert len(w) == 1
    assert not jax.config.jax_enable_compilation_cache


def test_unwritable_file_in_place_of_dir(tmp_path, restore_cache_config):
    """A path that is a file (works as root too): one line, no cache, no crash."""
    f = tmp_path / "a_file"
    f.write_text("not a folder")
    compile_cache._state["warned"] = False
    lines = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert compile_cache.enable(str(f), log=lines.append) is None
    assert len(lines) == 1 and str(f) in lines[0]
    assert f.read_text() == "not a folder"  # nothing of the user's is touched


def test_enable_sets_jax_and_subprocess_env(tmp_path, restore_cache_config):
    d = compile_cache.enable(str(tmp_path / "c"), log=lambda s: None)
    assert d == tmp_path / "c" and d.is_dir()
    assert jax.config.jax_compilation_cache_dir == str(d)
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
    assert os.environ[compile_cache.ENV_VAR] == str(d)
    assert list(d.iterdir()) == []  # the write probe is gone


def test_other_writers_logged(tmp_path):
    """A folder that also holds another jax's or device's entries: one line, no crash."""
    import json

    (tmp_path / compile_cache.WRITERS_FILE).write_text(json.dumps(
        [{"jax": "0.0.1", "jaxlib": "0.0.1", "platform": "gpu", "device_kind": "H200"}]))
    lines = []
    others = compile_cache.check_writers(tmp_path, log=lines.append)
    assert len(others) == 1 and len(lines) == 1 and "H200" in lines[0]
    known = json.loads((tmp_path / compile_cache.WRITERS_FILE).read_text())
    assert len(known) == 2  # this process added
    lines.clear()
    (tmp_path / compile_cache.WRITERS_FILE).write_text("{not json")
    assert compile_cache.check_writers(tmp_path, log=lines.append) == []
    assert len(lines) == 1 and "unreadable" in lines[0]


def test_counter_restores_log_compiles():
    before = jax.config.jax_log_compiles
    with compile_cache.CompileCounter():
        assert jax.config.jax_log_compiles
    assert jax.config.jax_log_compiles == before
    assert not any(isinstance(h, compile_cache.CompileCounter)
                   for h in logging.getLogger("jax").handlers)


def test_fast_gpu_compiles_unless_the_environment_decides(monkeypatch):
    before = jax.config.jax_threefry_gpu_kernel_lowering
    try:
        jax.config.update("jax_threefry_gpu_kernel_lowering", False)
        monkeypatch.setenv("JAX_THREEFRY_GPU_KERNEL_LOWERING", "0")
        compile_cache.fast_gpu_compiles()
        assert jax.config.jax_threefry_gpu_kernel_lowering is False
        monkeypatch.delenv("JAX_THREEFRY_GPU_KERNEL_LOWERING")
        compile_cache.fast_gpu_compiles()
        assert jax.config.jax_threefry_gpu_kernel_lowering is True
        # On the CPU the kernel lowering does not apply: the same bits either way.
        on = np.asarray(jax.random.normal(jax.random.key(3), (64,)))
        jax.config.update("jax_threefry_gpu_kernel_lowering", False)
        assert np.array_equal(on, np.asarray(jax.random.normal(jax.random.key(3), (64,))))
    finally:
        jax.config.update("jax_threefry_gpu_kernel_lowering", before)
