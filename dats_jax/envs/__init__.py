"""Task registry: ``make(name, **options)``, ``options(name, given)`` and ``names()``.

Every task is a brax ``Env`` with actions in [-1, 1] plus pure ``reward_fn`` and
``termination_fn`` over observations (see :mod:`dats_jax.envs.base`). MJX tasks are imported
lazily, so the classic tasks load without compiling or even importing MuJoCo.
"""

from __future__ import annotations

import importlib
import inspect

_REGISTRY = {
    "pendulum": ("dats_jax.envs.classic", "Pendulum"),
    "pendulum-mbbl": ("dats_jax.envs.classic", "PendulumMBBL"),
    "cartpole": ("dats_jax.envs.classic", "CartPole"),
    "walker2d": ("dats_jax.envs.mjx_tasks", "Walker2d"),
    "ant": ("dats_jax.envs.mjx_tasks", "Ant"),
    "halfcheetah": ("dats_jax.envs.mjx_tasks", "HalfCheetah"),
    "hopper": ("dats_jax.envs.mjx_tasks", "Hopper"),
    "inverted_pendulum": ("dats_jax.envs.mjx_tasks", "InvertedPendulum"),
    "reacher": ("dats_jax.envs.mjx_tasks", "Reacher"),
    "walker2d-mbbl": ("dats_jax.envs.mjx_tasks", "Walker2dMBBL"),
    "ant-mbbl": ("dats_jax.envs.mjx_tasks", "AntMBBL"),
}

MJX_TASKS = tuple(k for k, (mod, _) in _REGISTRY.items() if mod.endswith("mjx_tasks"))


def names() -> list[str]:
  """The registered task names."""
  return list(_REGISTRY)


def _task_class(name: str):
  if name not in _REGISTRY:
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(_REGISTRY)}")
  module, cls_name = _REGISTRY[name]
  return getattr(importlib.import_module(module), cls_name)


def options(name: str, given: dict | None = None) -> dict:
  """The options task ``name`` is built with: ``given`` checked, then every other option the
  task takes at its default (``{}`` for a task with none), without building the task.

  Unknown names, options or values raise ValueError naming the valid ones. A run's config
  records this dict, so a default changed later cannot change a resumed run's task.
  """
  cls = _task_class(name)
  params = {p.name: p.default for p in inspect.signature(cls.__init__).parameters.values()
            if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
  given = dict(given or {})
  bad = sorted(set(given) - set(params))
  if bad:
    raise ValueError(f"task {name!r} takes no option(s) {', '.join(bad)}; "
                     f"valid options: {', '.join(params) or 'none'}")
  if given.get("n_frames") is not None:
    n = given["n_frames"]
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
      raise ValueError(f"n_frames must be a positive integer, got {n!r}")
  for option, choices in getattr(cls, "option_choices", {}).items():
    if option in given and given[option] not in choices:
      raise ValueError(f"{option} must be one of {', '.join(choices)}, got {given[option]!r}")
  return {**params, **given}


def option_info(name: str) -> dict:
  """{option: (default, choices or None)} of task ``name``, the default as built (a frame
  skip of None is the task's own), for listings."""
  cls = _task_class(name)
  info = {}
  for option, default in options(name).items():
    if option == "n_frames" and default is None:
      default = cls.n_frames_default
    info[option] = (default, getattr(cls, "option_choices", {}).get(option))
  return info


def make(name: str, **options_):
  """Builds a task by name; unknown names or options raise ValueError naming the valid ones
  (see :func:`options`)."""
  return _task_class(name)(**options(name, options_))


__all__ = ["make", "names", "options", "option_info", "MJX_TASKS"]
