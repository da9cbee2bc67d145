"""Imports mujoco.mjx with stdout silenced.

mujoco.mjx prints "Failed to import warp" to stdout when its optional Warp backend is absent
(always, on machines without it), which would land in front of JSON that ``dats-jax bench``
writes to stdout and in ``dats-jax envs``. Modules that import brax import this first.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
  import mujoco.mjx  # noqa: F401
