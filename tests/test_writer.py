"""BackgroundWriter: per-trial files written while the next trial runs, never half-done."""

import threading
import time

import pytest

from dats_jax.writer import BackgroundWriter


def test_jobs_run_in_order_one_at_a_time_off_the_callers_thread():
  log, running = [], []
  main = threading.get_ident()

  def job(i):
    running.append(i)
    assert len(running) == 1          # never two jobs at once
    time.sleep(0.02)
    log.append((i, threading.get_ident() != main))
    running.remove(i)

  with BackgroundWriter(background=True) as w:
    for i in range(5):
      w.submit(job, i)
  assert log == [(i, True) for i in range(5)]


def test_submit_returns_while_the_job_is_still_running():
  """The overlap itself: the caller goes on before the job ends (the job waits for it)."""
  go, done = threading.Event(), []

  def job():
    assert go.wait(5.0)
    done.append(True)

  w = BackgroundWriter(background=True)
  w.submit(job)
  assert not done          # submit did not wait for the job
  go.set()
  w.close()
  assert done == [True]


def test_foreground_mode_runs_each_job_at_once():
  done = []
  with BackgroundWriter(background=False) as w:
    w.submit(done.append, 1)
    assert done == [1]


def test_a_failed_job_raises_at_the_next_submit_and_at_close():
  def bad():
    raise OSError("disk full")

  w = BackgroundWriter(background=True)
  w.submit(bad)
  with pytest.raises(OSError, match="disk full"):
    w.submit(lambda: None)
  w.submit(bad)
  with pytest.raises(OSError, match="disk full"):
    w.close()


def test_leaving_on_ctrl_c_finishes_the_job_in_flight_and_keeps_the_interrupt(tmp_path):
  path = tmp_path / "checkpoint"

  def slow_write():
    time.sleep(0.2)
    path.write_text("trial 0")

  with pytest.raises(KeyboardInterrupt):
    with BackgroundWriter(background=True) as w:
      w.submit(slow_write)
      raise KeyboardInterrupt
  assert path.read_text() == "trial 0"

  def failing():
    raise OSError("disk full")

  with pytest.raises(KeyboardInterrupt):   # the interrupt, not the write error, propagates
    with BackgroundWriter(background=True) as w:
      w.submit(failing)
      time.sleep(0.05)
      raise KeyboardInterrupt


def test_the_default_overlaps_only_off_the_cpu(monkeypatch):
  """On the CPU backend the writer thread would compete with XLA's: jobs run in the caller."""
  from dats_jax import writer
  done = []
  with BackgroundWriter() as w:
    w.submit(lambda: done.append(threading.get_ident()))
    assert done == [threading.get_ident()]   # already ran, in this thread (tests run on CPU)
  monkeypatch.setattr(writer.jax, "default_backend", lambda: "gpu")
  assert writer.overlap_by_default()
