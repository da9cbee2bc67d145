"""The test run's compilation cache (conftest.py) hides no recompilation from `compile_count`."""

import jax
import jax.numpy as jnp


def test_compile_count_counts_a_persistent_cache_hit(compile_count):
  hits = []
  jax.monitoring.register_event_listener(
      lambda event, **kw: hits.append(event) if event.endswith("cache_hits") else None)
  old = jax.config.jax_persistent_cache_min_compile_time_secs
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  try:
    f = lambda x: jnp.sin(x) * 3.0 + 1.0
    x = jnp.arange(7.0) * 0.123          # a shape and constant no other test compiles
    before = compile_count()
    jax.jit(f)(x).block_until_ready()
    assert compile_count() == before + 1
    jax.clear_caches()                   # in-memory caches gone: the next call reads the disk
    jax.jit(f)(x).block_until_ready()
    assert hits, "the second compile did not come from the persistent cache"
    assert compile_count() == before + 2   # the hit counts as a compilation
  finally:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", old)
