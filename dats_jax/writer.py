"""One background thread for a run's per-trial files, so writing overlaps the next trial.

A checkpoint of the paper's pendulum ensemble for 10 seeds is about 74 MB (model, Adam state,
filled replay rows); serialising and writing it took 0.4-0.6 s per trial on the CPU, about a
tenth of a GPU trial of that run. :class:`BackgroundWriter` runs such jobs one at a time, in
submission order, while the caller goes on with the next trial. At most one job is in
flight: ``submit`` first waits for the previous one, so a run holds at most one extra copy of
its state, and a job's error surfaces at the next ``submit`` or at ``close``. ``close`` (also
on leaving the ``with`` block, exceptions and Ctrl-C included) waits for the job in flight, so
the files on disk always describe a completed trial.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable

import jax


def overlap_by_default() -> bool:
  """Whether a run writes its files in the background: only where an accelerator computes.

  On the CPU backend the host runs the trial itself, and a writer thread competes with XLA's
  threads: on a 2-core CPU (pendulum-mbbl, paper ensemble, 10 seeds, 74 MB checkpoints) it
  cut the gap between trials from 0.55 to 0.04 s but slowed each rollout by about 2 s.
  """
  return jax.default_backend() != "cpu"


class BackgroundWriter:
  """Runs ``fn(*args)`` jobs on one worker thread, at most one in flight.

  ``background=False`` runs each job at once in the caller's thread (same semantics, no
  overlap); ``None`` (the default) picks :func:`overlap_by_default`.
  """

  def __init__(self, background: bool | None = None):
    background = overlap_by_default() if background is None else background
    self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dats-jax-writer") \
        if background else None
    self._pending: Future | None = None

  def submit(self, fn: Callable, *args) -> None:
    """Waits for the previous job (re-raising its error), then starts ``fn(*args)``."""
    self.wait()
    if self._pool is None:
      fn(*args)
    else:
      self._pending = self._pool.submit(fn, *args)

  def wait(self) -> None:
    """Blocks until the job in flight, if any, has finished; re-raises its error."""
    pending, self._pending = self._pending, None
    if pending is not None:
      pending.result()

  def close(self) -> None:
    """Waits for the job in flight and stops the thread."""
    try:
      self.wait()
    finally:
      if self._pool is not None:
        self._pool.shutdown(wait=True)

  def __enter__(self) -> "BackgroundWriter":
    return self

  def __exit__(self, *exc) -> None:
    if exc[0] is None:
      self.close()
      return
    # Leaving on an error or Ctrl-C: finish the job in flight, but let the original
    # exception propagate rather than a write error it may have caused.
    try:
      self.close()
    except Exception:  # noqa: BLE001  (the exception being raised matters more)
      pass
