"""The CLIs' persistent compilation cache: where it goes, how it is turned off."""

import jax

from mpchgg_jax.runtime import compile_cache as cc


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("MPCHGG_JAX_CACHE", "off")
    assert cc.cache_dir() is None and cc.enable() is None
    monkeypatch.delenv("MPCHGG_JAX_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cc.cache_dir() == tmp_path / "xdg" / "mpchgg_jax" / "xla"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert cc.cache_dir() == tmp_path / "jax"  # a folder the user gave JAX is kept


def test_enable_points_jax_at_the_folder(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("MPCHGG_JAX_CACHE", str(tmp_path / "cache"))
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    try:
        assert cc.enable() == tmp_path / "cache" and (tmp_path / "cache").is_dir()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "cache")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == cc.MIN_COMPILE_S
    finally:
        jax.config.update("jax_compilation_cache_dir", before[0])
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
