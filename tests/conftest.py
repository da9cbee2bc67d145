"""Test setup: fast CPU compiles and float32, as users get by default.

XLA's backend optimisations buy little at the tiny sizes the tests use but cost most of the
compile time of MJX tasks on a 2-core CPU (about 50 s -> 9 s for walker2d), so tests turn them
off unless XLA_FLAGS is already set.

Compiled programs are shared through JAX's persistent compilation cache in a directory made
fresh for each pytest run (the xdist workers and the CLI subprocesses inherit it): many tests
build the same tiny experiment, and on a 2-core CPU compiling it again costs more than running it.
jax times a cache hit under the same event as a compilation, so `compile_count` still counts it
and the recompilation checks see a retrace that the cache answers (tests/test_compile_cache.py).
"""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault(
    "XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:   # the first process of the run makes it
  os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="dats-jax-test-xla-")
  atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)

import jax  # noqa: E402
import pytest  # noqa: E402


class CompileCounter:
  """Counts XLA compilations through jax's monitoring events, persistent-cache hits included
  (jax records both as backend_compile_duration)."""

  def __init__(self):
    self.count = 0
    jax.monitoring.register_event_duration_secs_listener(self._listen)

  def _listen(self, event, duration, **kwargs):
    if event.endswith("backend_compile_duration"):
      self.count += 1


_COUNTER = CompileCounter()


@pytest.fixture
def compile_count():
  """A callable returning the number of XLA compilations so far in this process."""
  return lambda: _COUNTER.count
