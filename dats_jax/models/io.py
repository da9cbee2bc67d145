"""Saving and loading a trained dynamics model (parameters, normaliser, elites and config).

One msgpack file: a model trained at one delay can be loaded later to plan at another. The
optimiser state is not saved (checkpoints for resuming a run are the trainer's job). Files are
written to a temporary name and renamed, so an interrupted save never leaves half a file.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from dats_jax.models.dynamics import DynamicsModel, EnsembleConfig, ModelState, Normalizer

FORMAT = "dats-jax-model"
VERSION = 1


def save_model(path: str | os.PathLike, model: DynamicsModel, state: ModelState) -> None:
  """Writes the model's config, parameters, normaliser and elites to ``path``."""
  to_np = lambda t: jax.tree_util.tree_map(np.asarray, t)
  payload = {
      "format": FORMAT, "version": VERSION,
      "meta": json.dumps({"config": dataclasses.asdict(model.config),
                          "obs_size": model.obs_size, "action_size": model.action_size,
                          "has_obs_preproc": model.obs_preproc is not None}),
      "params": to_np(serialization.to_state_dict(state.params)),
      "normalizer": {"mean": np.asarray(state.normalizer.mean),
                     "std": np.asarray(state.normalizer.std)},
      "elites": np.asarray(state.elites),
  }
  data = serialization.msgpack_serialize(payload)
  tmp = f"{os.fspath(path)}.tmp"
  with open(tmp, "wb") as f:
    f.write(data)
  os.replace(tmp, path)


def load_model(path: str | os.PathLike, obs_preproc=None) -> tuple[DynamicsModel, ModelState]:
  """Reads a model saved by :func:`save_model`; a corrupt or mismatched file raises ValueError.

  Args:
    path: the file.
    obs_preproc: the observation hook the model was trained with, if any (hooks are code and
      are not stored in the file).
  """
  try:
    with open(path, "rb") as f:
      payload = serialization.msgpack_restore(f.read())
  except FileNotFoundError:
    raise
  except Exception as err:  # msgpack raises several unrelated types on garbage
    raise ValueError(f"{path} is not a readable dats-jax model file ({err})") from None
  if not isinstance(payload, dict) or payload.get("format") != FORMAT:
    raise ValueError(f"{path} is not a dats-jax model file")
  if payload.get("version") != VERSION:
    raise ValueError(f"{path} has model format version {payload.get('version')}, "
                     f"this dats-jax reads version {VERSION}")
  try:
    meta = json.loads(payload["meta"])
    cfg = dict(meta["config"])
    config = EnsembleConfig(**cfg)
  except (KeyError, TypeError, ValueError) as err:
    raise ValueError(f"{path} has an invalid model config ({err})") from None
  if meta.get("has_obs_preproc") and obs_preproc is None:
    raise ValueError(f"{path} was trained with an obs_preproc hook; pass the same hook")
  model = DynamicsModel(config, meta["obs_size"], meta["action_size"], obs_preproc)
  template = model.init(jax.random.key(0))
  try:
    params = serialization.from_state_dict(template.params, payload["params"])
  except (KeyError, ValueError, TypeError) as err:
    raise ValueError(f"{path}: parameters do not match its config ({err})") from None
  for a, b in zip(jax.tree_util.tree_leaves(template.params), jax.tree_util.tree_leaves(params)):
    if np.shape(a) != np.shape(b):
      raise ValueError(f"{path}: a parameter has shape {np.shape(b)}, "
                       f"its config implies {np.shape(a)}")
  params = jax.tree_util.tree_map(jnp.asarray, params)
  norm = Normalizer(jnp.asarray(payload["normalizer"]["mean"]),
                    jnp.asarray(payload["normalizer"]["std"]))
  if norm.mean.shape != (model.input_size,) or norm.std.shape != (model.input_size,):
    raise ValueError(f"{path}: normaliser shape does not match the model's inputs")
  elites = jnp.asarray(payload["elites"], jnp.int32)
  if elites.shape != (config.elites,):
    raise ValueError(f"{path}: elites shape {elites.shape} does not match num_elites")
  state = ModelState(params, model.optimizer.init(params), norm, elites)
  return model, state
