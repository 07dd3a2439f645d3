"""The CLIs' compiled-program cache (:func:`jaxloc.cli.enable_compile_cache`)."""

import subprocess
import sys

import jax
import pytest

from jaxloc import cli


@pytest.fixture
def restore_jax_cache_config():
    keys = ("jax_compilation_cache_dir",)
    saved = {k: getattr(jax.config, k) for k in keys}
    yield
    for k, v in saved.items():
        jax.config.update(k, v)


def test_cache_folder_is_under_the_cache_root(monkeypatch, tmp_path, restore_jax_cache_config):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("JAXLOC_CACHE", str(tmp_path))
    assert cli.enable_compile_cache() == tmp_path / "xla"
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "xla")


def test_jax_setting_is_left_alone(monkeypatch, restore_jax_cache_config):
    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", "")    # the user's: off
    assert cli.enable_compile_cache() is None
    assert jax.config.jax_compilation_cache_dir == before


def test_a_second_run_reads_the_compiled_program(tmp_path):
    """Two fresh processes through ``main_guard`` jit the same program of a few seconds'
    compile: the first writes it to the cache, the second reads it (a cache hit, no compile)."""
    script = f"""
import sys
import jax, jax.numpy as jnp
from jaxloc.cli import main_guard
events = []
jax.monitoring.register_event_listener(lambda e, **k: events.append(e))
jax.monitoring.register_event_duration_secs_listener(lambda e, d, **k: events.append(e))
def main(argv):
    f = jax.jit(lambda x: jax.lax.fori_loop(0, 50, lambda i, y: jnp.sin(y @ y.T) @ y, x))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    f(jnp.ones((64, 64))).block_until_ready()
    print("hits", events.count("/jax/compilation_cache/cache_hits"))
    return 0
sys.exit(main_guard(main)([]))
"""
    env = {k: v for k, v in __import__("os").environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["JAXLOC_CACHE"] = str(tmp_path)
    runs = [subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                           text=True, timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    assert "hits 0" in runs[0].stdout and "hits 0" not in runs[1].stdout, [r.stdout for r in runs]
    assert any((tmp_path / "xla").iterdir())
