"""The learned plant dynamics p(s' | s, a) of DATS and PETS: ensemble, normaliser and trainer.

Only the plant is learned; the delay buffer's shift is known and never modelled (Eq. 5 of the
paper). ``DynamicsModel`` fixes every size at construction (E, widths, S, A, batch, epochs) and
offers pure functions over an explicit ``ModelState``:

* ``init(key) -> ModelState``
* ``train(key, state, buffer) -> (state, metrics)``: one jitted call per trial; epochs x
  minibatches in ``lax`` loops, a bootstrap resample per member, optax Adam; optional hold-out
  split, early stopping with patience and elite selection.
* ``predict(key, state, obs, action, mode)`` and ``propagate(...)`` for the planner.

Inputs (pre-processed observation, action) are normalised with statistics refit at every
training call; targets are deltas s' - s (per-dimension absolute targets as an option).
Hyperparameter defaults are those of the paper's code (facts.md).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from dats_jax.models.ensemble import EnsembleMLP, layer_names
from dats_jax.models.replay import ReplayBuffer

PREDICTION_MODES = ("sample", "mean", "expectation", "single")


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
  """Static configuration of the ensemble and its trainer (all JSON-serialisable)."""

  ensemble_size: int = 5
  hidden_sizes: tuple[int, ...] = (200, 200, 200, 200)
  weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
  max_logvar_init: float = 0.5
  min_logvar_init: float = -10.0
  logvar_bound_coef: float = 0.01
  learning_rate: float = 1e-3
  batch_size: int = 32
  epochs: int = 5
  holdout_fraction: float = 0.0
  patience: int | None = None   # early stopping on the hold-out MSE (needs holdout_fraction)
  num_elites: int | None = None  # best k members by hold-out MSE (default: all)
  absolute_target_dims: tuple[int, ...] = ()

  def __post_init__(self):
    object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
    object.__setattr__(self, "weight_decays", tuple(float(w) for w in self.weight_decays))
    object.__setattr__(self, "absolute_target_dims",
                       tuple(int(d) for d in self.absolute_target_dims))
    if self.ensemble_size < 1:
      raise ValueError(f"ensemble_size must be >= 1, got {self.ensemble_size}")
    if not self.hidden_sizes or min(self.hidden_sizes) < 1:
      raise ValueError(f"hidden_sizes must be positive widths, got {self.hidden_sizes}")
    if len(self.weight_decays) != len(self.hidden_sizes) + 1:
      raise ValueError(f"weight_decays needs one value per layer ({len(self.hidden_sizes) + 1}"
                       f" incl. the output layer), got {len(self.weight_decays)}")
    if self.batch_size < 1 or self.epochs < 1:
      raise ValueError("batch_size and epochs must be >= 1")
    if not 0.0 < self.learning_rate < float("inf"):
      raise ValueError(f"learning_rate must be positive and finite, got {self.learning_rate}")
    if not 0.0 <= self.holdout_fraction < 1.0:
      raise ValueError(f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}")
    if self.patience is not None and (self.patience < 1 or self.holdout_fraction == 0.0):
      raise ValueError("patience must be >= 1 and needs holdout_fraction > 0")
    k = self.elites
    if not 1 <= k <= self.ensemble_size:
      raise ValueError(f"num_elites must be in [1, ensemble_size], got {self.num_elites}")
    if k < self.ensemble_size and self.holdout_fraction == 0.0:
      raise ValueError("num_elites < ensemble_size needs holdout_fraction > 0")

  @property
  def elites(self) -> int:
    return self.ensemble_size if self.num_elites is None else self.num_elites


class Normalizer(NamedTuple):
  mean: jax.Array  # [I]
  std: jax.Array   # [I]


class ModelState(NamedTuple):
  params: dict             # flax parameters, every leaf with a leading [E] axis
  opt_state: optax.OptState
  normalizer: Normalizer
  elites: jax.Array        # [K] int32 indices of the elite members


def fit_normalizer(x: jax.Array, mask: jax.Array) -> Normalizer:
  """Mean and std of the rows of x [C, I] where mask [C]; a constant column gets std 1."""
  w = mask.astype(x.dtype)[:, None]
  n = jnp.maximum(jnp.sum(w), 1.0)
  mean = jnp.sum(x * w, 0) / n
  std = jnp.sqrt(jnp.sum(jnp.square(x - mean) * w, 0) / n)
  return Normalizer(mean, jnp.where(std < 1e-6, 1.0, std))


def _rows_first(sample, key, rows, members, *args):
  """``sample(key, (rows, members), *args)`` transposed to [members, rows]. Under JAX's
  partitionable threefry (the default since 0.5) row j's values then do not depend on
  ``rows``; with ``jax_threefry_partitionable`` off they do."""
  return sample(key, (rows, members), *args).T


def _bootstrap_slots(key, valid, holdout_fraction):
  """Random order of the valid slots; (train slots [C], n_train, val mask [C])."""
  cap = valid.shape[0]
  size = jnp.sum(valid).astype(jnp.int32)
  order = jnp.argsort(jnp.where(valid, jax.random.uniform(key, (cap,)), 2.0))
  n_val = jnp.floor(holdout_fraction * size).astype(jnp.int32)
  if holdout_fraction > 0.0:
    n_val = jnp.clip(n_val, jnp.minimum(1, size - 1), size - 1)
  val = jnp.zeros(cap, bool).at[order].set(jnp.arange(cap) < n_val)
  return jnp.roll(order, -n_val), size - n_val, val


class DynamicsModel:
  """A probabilistic ensemble of p(s' | s, a) with static sizes.

  Args:
    config: the ensemble's :class:`EnsembleConfig`.
    obs_size: S. action_size: A.
    obs_preproc: optional pure function [..., S] -> [..., S'] applied to observations before
      they enter the network (e.g. angles to sin/cos). Not saved with the model: pass the same
      one to :func:`dats_jax.models.load_model`.
  """

  def __init__(self, config: EnsembleConfig, obs_size: int, action_size: int,
               obs_preproc: Callable[[jax.Array], jax.Array] | None = None):
    self.config = config
    self.obs_size = obs_size
    self.action_size = action_size
    self.obs_preproc = obs_preproc
    bad = [d for d in config.absolute_target_dims if not 0 <= d < obs_size]
    if bad:
      raise ValueError(f"absolute_target_dims {bad} outside [0, {obs_size})")
    pre = obs_size if obs_preproc is None else jax.eval_shape(
        obs_preproc, jax.ShapeDtypeStruct((1, obs_size), jnp.float32)).shape[-1]
    self.input_size = pre + action_size
    self.net = EnsembleMLP(config.ensemble_size, config.hidden_sizes, obs_size,
                           config.max_logvar_init, config.min_logvar_init)
    self.optimizer = optax.adam(config.learning_rate)
    absolute = jnp.zeros(obs_size, bool)
    if config.absolute_target_dims:
      absolute = absolute.at[jnp.array(config.absolute_target_dims)].set(True)
    self._absolute = absolute
    self.train = jax.jit(self._train)
    self.init = jax.jit(self._init)

  # ----------------------------------------------------------------- inputs and targets
  def inputs(self, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Network inputs before normalisation: [..., S], [..., A] -> [..., I]."""
    o = obs if self.obs_preproc is None else self.obs_preproc(obs)
    return jnp.concatenate([o, action], axis=-1)

  def targets(self, obs: jax.Array, next_obs: jax.Array) -> jax.Array:
    """Training targets: s' - s, or s' itself on the absolute dimensions."""
    return jnp.where(self._absolute, next_obs, next_obs - obs)

  @property
  def absolute_targets(self) -> jax.Array:
    """[S] bool: the target dimensions predicted outright (the others are deltas)."""
    return self._absolute

  def from_targets(self, obs: jax.Array, target: jax.Array) -> jax.Array:
    """Inverse of :meth:`targets`: the next observation from a predicted target."""
    return jnp.where(self._absolute, target, obs + target)

  # ----------------------------------------------------------------- init and forward pass
  def _init(self, key: jax.Array) -> ModelState:
    e = self.config.ensemble_size
    params = self.net.init(key, jnp.zeros((e, 1, self.input_size)))["params"]
    norm = Normalizer(jnp.zeros(self.input_size), jnp.ones(self.input_size))
    return ModelState(params, self.optimizer.init(params), norm,
                      jnp.arange(self.config.elites, dtype=jnp.int32))

  def apply(self, params, normalizer: Normalizer, x: jax.Array,
            compute_dtype: str = "float32"):
    """Gaussian over targets. x [E', B, I] un-normalised -> (mean, logvar) [E', B, S].

    E' is the leading size of ``params``: all members, the elites, or one. ``compute_dtype``
    ("bfloat16") runs the matmuls on bf16 operands with float32 accumulation (planning only;
    training always runs in float32).
    """
    k = params["max_logvar"].shape[0]
    net = self.net
    if k != self.config.ensemble_size or compute_dtype != "float32":
      net = net.clone(ensemble_size=k, compute_dtype=compute_dtype)
    return net.apply({"params": params}, (x - normalizer.mean) / normalizer.std)

  def elite_params(self, state: ModelState):
    """The parameters of the K elite members only (leading axis K)."""
    return jax.tree_util.tree_map(lambda p: p[state.elites], state.params)

  # ----------------------------------------------------------------- training
  def loss(self, params, normalizer, x, y):
    """Gaussian NLL (mean over batch and outputs, summed over members) + bounds + decay.

    x [E, B, I], y [E, B, S].
    """
    mean, logvar = self.apply(params, normalizer, x)
    nll = jnp.mean(jnp.square(mean - y) * jnp.exp(-logvar) + logvar, axis=(1, 2)).sum()
    bounds = self.config.logvar_bound_coef * (
        jnp.sum(params["max_logvar"]) - jnp.sum(params["min_logvar"]))
    decay = sum(wd * 0.5 * jnp.sum(jnp.square(params[name]["kernel"]))
                for wd, name in zip(self.config.weight_decays,
                                    layer_names(len(self.config.hidden_sizes))))
    return nll + bounds + decay, nll

  def _val_mse(self, params, normalizer, x, y, mask):
    """Per-member MSE of the mean on rows where mask; x [C, I], y [C, S] -> [E]."""
    e = self.config.ensemble_size
    mean, _ = self.apply(params, normalizer, jnp.broadcast_to(x, (e,) + x.shape))
    err = jnp.mean(jnp.square(mean - y), -1)
    return jnp.sum(err * mask, -1) / jnp.maximum(jnp.sum(mask), 1)

  def _train(self, key: jax.Array, state: ModelState, buffer: ReplayBuffer):
    """Fits the ensemble to the buffer's valid rows. Returns (state, metrics)."""
    cfg = self.config
    e, bsz, cap = cfg.ensemble_size, cfg.batch_size, buffer.capacity
    key_split, key_boot, key_epochs = jax.random.split(key, 3)
    valid = jnp.arange(cap) < buffer.size
    x = self.inputs(buffer.obs, buffer.action)
    y = self.targets(buffer.obs, buffer.next_obs)
    slots, n_train, val_mask = _bootstrap_slots(key_split, valid, cfg.holdout_fraction)
    train_mask = valid & ~val_mask
    norm = fit_normalizer(x, train_mask)
    # Each member's bootstrap resample of the training rows; [E, C + B] so every minibatch
    # slice is in bounds (the tail repeats resampled rows, harmless in a partial last batch).
    # Drawn row-major ([C + B, E], then transposed) so that, with JAX's partitionable threefry,
    # row j's draws do not depend on the capacity C: a run's first trials train the same
    # models whatever --trials sizes its buffer.
    boot = slots[_rows_first(jax.random.randint, key_boot, cap + bsz, e, 0,
                             jnp.maximum(n_train, 1))]
    steps = jnp.maximum((n_train + bsz - 1) // bsz, 1)
    grad_fn = jax.value_and_grad(self.loss, has_aux=True)

    def sgd_step(j, carry):
      params, opt_state, order, tot = carry
      idx = jax.lax.dynamic_slice_in_dim(order, j * bsz, bsz, axis=1)   # [E, B]
      (_, nll), g = grad_fn(params, norm, x[idx], y[idx])
      updates, opt_state = self.optimizer.update(g, opt_state, params)
      return optax.apply_updates(params, updates), opt_state, order, tot + nll

    def epoch(key, params, opt_state):
      u = _rows_first(jax.random.uniform, key, cap + bsz, e)
      u = jnp.where(jnp.arange(cap + bsz) < n_train, u, 2.0)
      order = jnp.take_along_axis(boot, jnp.argsort(u, axis=1), axis=1)
      params, opt_state, _, tot = jax.lax.fori_loop(
          0, steps, sgd_step, (params, opt_state, order, jnp.zeros(())))
      return params, opt_state, tot / (steps * e)

    keys = jax.random.split(key_epochs, cfg.epochs)
    if cfg.patience is None:
      def body(carry, k):
        params, opt_state = carry
        params, opt_state, nll = epoch(k, params, opt_state)
        return (params, opt_state), nll
      (params, opt_state), nlls = jax.lax.scan(body, (state.params, state.opt_state), keys)
      val = self._val_mse(params, norm, x, y, val_mask)
      n_epochs, train_nll = jnp.asarray(cfg.epochs), nlls[-1]
    else:
      params, opt_state, val, n_epochs, train_nll = self._train_early_stopping(
          keys, state, epoch, norm, x, y, val_mask)
    elites = jnp.argsort(val)[: cfg.elites].astype(jnp.int32)
    metrics = {"model/train_nll": train_nll, "model/epochs": n_epochs,
               "model/num_train": n_train, "model/num_holdout": jnp.sum(val_mask)}
    if cfg.holdout_fraction > 0:
      metrics["model/val_mse"] = jnp.mean(val[elites])
      metrics["model/val_mse_members"] = val
    return ModelState(params, opt_state, norm, elites), metrics

  def _train_early_stopping(self, keys, state, epoch, norm, x, y, val_mask):
    """Epochs until the hold-out MSE of no member improved by 1% for ``patience`` epochs;
    each member keeps its best parameters (as mbrl-lib does)."""
    cfg = self.config
    e = cfg.ensemble_size
    pick = lambda better, new, old: jax.tree_util.tree_map(
        lambda n, o: jnp.where(better.reshape((e,) + (1,) * (n.ndim - 1)), n, o), new, old)

    def cond(c):
      return (c["epoch"] < cfg.epochs) & (c["stale"] < cfg.patience)

    def body(c):
      params, opt_state, nll = epoch(keys[c["epoch"]], c["params"], c["opt_state"])
      val = self._val_mse(params, norm, x, y, val_mask)
      better = val < c["best_val"] * (1.0 - 0.01)
      return dict(params=params, opt_state=opt_state, epoch=c["epoch"] + 1,
                  best=pick(better, params, c["best"]),
                  best_val=jnp.where(better, val, c["best_val"]),
                  stale=jnp.where(jnp.any(better), 0, c["stale"] + 1), nll=nll)

    init = dict(params=state.params, opt_state=state.opt_state, epoch=jnp.zeros((), jnp.int32),
                best=state.params, best_val=jnp.full(e, jnp.inf), stale=jnp.zeros((), jnp.int32),
                nll=jnp.zeros(()))
    c = jax.lax.while_loop(cond, body, init)
    return c["best"], c["opt_state"], c["best_val"], c["epoch"], c["nll"]

  def evaluate(self, state: ModelState, obs: jax.Array, action: jax.Array,
               next_obs: jax.Array):
    """Held-out quality of the elites on [B, S], [B, A], [B, S] rows.

    Returns a dict: ``mse`` of the mean prediction and Gaussian ``nll`` (per output,
    constant dropped: mean of (mu - y)^2 / var + log var), both averaged over the elites.
    """
    params = self.elite_params(state)
    x = self.inputs(obs, action)
    k = self.config.elites
    mean, logvar = self.apply(params, state.normalizer, jnp.broadcast_to(x, (k,) + x.shape))
    y = self.targets(obs, next_obs)
    return {"mse": jnp.mean(jnp.square(mean - y)),
            "nll": jnp.mean(jnp.square(mean - y) * jnp.exp(-logvar) + logvar)}

  # ----------------------------------------------------------------- prediction
  def predict(self, key: jax.Array, state: ModelState, obs: jax.Array, action: jax.Array,
              mode: str = "sample", compute_dtype: str = "float32"):
    """Next observations from each elite member for the same inputs.

    Args:
      key: for ``sample``.
      obs, action: [B, S], [B, A].
      mode: ``sample`` (draw from each member's Gaussian), ``mean`` (each member's mean),
        ``expectation`` (mean over members of the means), ``single`` (first elite's mean).

    Returns:
      [K, B, S] for ``sample``/``mean``, [B, S] for ``expectation``/``single``.
    """
    if mode not in PREDICTION_MODES:
      raise ValueError(f"mode must be one of {PREDICTION_MODES}, got {mode!r}")
    params = self.elite_params(state)
    k = self.config.elites
    x = self.inputs(obs, action)
    if mode == "single":
      params = jax.tree_util.tree_map(lambda p: p[:1], params)
      k = 1
    mean, logvar = self.apply(params, state.normalizer, jnp.broadcast_to(x, (k,) + x.shape),
                              compute_dtype)
    if mode == "sample":
      mean = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
    nxt = self.from_targets(obs, mean)
    return nxt.mean(0) if mode == "expectation" else (nxt[0] if mode == "single" else nxt)

  def predict_grouped(self, key: jax.Array, state: ModelState, obs: jax.Array,
                      action: jax.Array, sample: bool = True, compute_dtype: str = "float32"):
    """Member k predicts group k: obs [K, B, S], action [K, B, A] -> [K, B, S].

    This is the trajectory-sampling workhorse: each of the K elite members sees only its own
    particles, so no member's work is wasted.
    """
    params = self.elite_params(state)
    mean, logvar = self.apply(params, state.normalizer, self.inputs(obs, action),
                              compute_dtype)
    if sample:
      mean = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
    return self.from_targets(obs, mean)


__all__ = ["EnsembleConfig", "DynamicsModel", "ModelState", "Normalizer",
                          "fit_normalizer", "PREDICTION_MODES"]
