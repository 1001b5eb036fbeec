"""Policies for the CPU replayer, NumPy only: a PPO checkpoint's MLP, zero, the baseline hook.

A PPO action is Brax's deterministic one (make_inference_fn(..., deterministic=True)):
  x = (obs - mean) / std        running_statistics.normalize; ppo.train passes no
                                max_abs_value, so there is no clipping (identity when
                                ppo.normalize_observations is off)
  logits = MLP(x)               Dense layers hidden_0 .. hidden_n, the config's activation
                                after each but the last (networks.MLP)
  action = tanh(loc)            loc, scale = split(logits, 2): the mode of 'tanh_normal'
With network.distribution 'normal' (networks.PolicyModuleWithStd) the hidden layers sit
under MLP_0 (the activation after each), the mean layer is Dense_0, and the action is the
mean itself, which the env clips to [-1, 1] as it clips a sample.
"""

import numpy as np

from detumble_jax import config as config_lib, task

ACTION_SIZE = task.ACTION_SIZE
KINDS = ("ppo", "baseline", "zero")
DISTRIBUTIONS = ("tanh_normal", "normal")  # Brax's distribution_type values


class PolicyError(ValueError):
  """A policy that cannot be built (unknown kind, missing module, bad parameters)."""


def _relu(x):
  return np.maximum(x, 0.0)


def _elu(x):
  return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


def _sigmoid(x):
  return 0.5 * (1.0 + np.tanh(0.5 * x))


def _swish(x):
  return x * _sigmoid(x)


def _softplus(x):
  return np.logaddexp(x, 0.0)


def _gelu(x):
  # jax.nn.gelu's default, approximate=True
  return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x ** 3)))


def _leaky_relu(x):
  return np.where(x >= 0, x, 0.01 * x)


# jax.nn names, as the config's network.activation spells them
ACTIVATIONS = {"tanh": np.tanh, "relu": _relu, "elu": _elu, "sigmoid": _sigmoid,
               "swish": _swish, "silu": _swish, "softplus": _softplus, "gelu": _gelu,
               "leaky_relu": _leaky_relu}


def normalize(obs, mean, std):
  """Brax's running_statistics.normalize without max_abs_value: (obs - mean) / std."""
  return (obs - mean) / std


def mlp(x, layers, activation):
  """Dense layers (kernel, bias); the activation after every layer but the last."""
  for i, (kernel, bias) in enumerate(layers):
    x = x @ kernel + bias
    if i < len(layers) - 1:
      x = activation(x)
  return x


def tanh_mode(logits):
  """The mode of Brax's tanh_normal distribution: tanh of the loc half of the logits."""
  return np.tanh(logits[..., : logits.shape[-1] // 2])


# OpenBLAS's float32 product, on the 2-core CPU machine of bench/README.md, multiplied the
# policy's (128, 256) x (256, 256) blocks 2-4 times slower until one product of the process
# had packed a large right-hand panel (384 x 4096 floats, 6 MB); the slowdown then stayed gone.
_PRIME_PANEL = (384, 4096)
_blas_primed = False


def prime_blas():
  """Runs one float32 product with a large packed panel, once per process (~10 ms)."""
  global _blas_primed  # pylint: disable=global-statement
  if not _blas_primed:
    k, n = _PRIME_PANEL
    np.ones((64, k), np.float32) @ np.ones((k, n), np.float32)
    _blas_primed = True


class MlpPolicy:
  """A deterministic Brax PPO policy held as float32 NumPy arrays (picklable); maps one
  observation (n,) or a block of them (B, n), n its config's task.observation_size."""

  def __init__(self, layers, mean, std, activation, step=None, distribution="tanh_normal"):
    if activation not in ACTIVATIONS:
      raise PolicyError(f"activation {activation!r} has no NumPy version; "
                        f"known: {', '.join(sorted(ACTIVATIONS))}")
    prime_blas()
    self.layers = [(np.asarray(k, np.float32), np.asarray(b, np.float32)) for k, b in layers]
    self.mean = np.asarray(mean, np.float32)
    self.std = np.asarray(std, np.float32)
    self.activation = activation
    self.step = step
    self.distribution = distribution

  def __call__(self, obs):
    x = normalize(np.asarray(obs, np.float32), self.mean, self.std)
    out = mlp(x, self.layers, ACTIVATIONS[self.activation])
    return tanh_mode(out) if self.distribution == "tanh_normal" else out


class ZeroPolicy:
  """All-zero actions: servos hold the current joint angles, no base wrench; (66,) -> (20,),
  or a block (B, 66) -> (B, 20) (batched)."""

  batched = True

  def __call__(self, obs):
    return np.zeros(np.shape(obs)[:-1] + (ACTION_SIZE,))


def _setting(cfg, dotted):
  """A config value by dotted name; PolicyError if the saved config lacks it."""
  try:
    return config_lib.lookup(cfg, dotted)
  except KeyError:
    raise PolicyError(f"the run's config has no {dotted}") from None


def output_layer(distribution, n_hidden):
  """The key path, under the policy's params, of the layer that outputs the action mean."""
  return (f"hidden_{n_hidden}",) if distribution == "tanh_normal" else ("Dense_0",)


def _dense_layers(policy_tree, hidden, distribution):
  """(name, params) of the policy's Dense layers in order, the output width, and whether a
  layer beyond the config's sizes is present, in the distribution's parameter layout."""
  params = policy_tree.get("params", {}) if isinstance(policy_tree, dict) else {}
  n = len(hidden)
  head = output_layer(distribution, n)[0]
  if distribution == "tanh_normal":  # one MLP; its last layer gives loc and scale
    named = [(f"hidden_{i}", params.get(f"hidden_{i}")) for i in range(n)]
    return named + [(head, params.get(head))], 2 * ACTION_SIZE, f"hidden_{n + 1}" in params
  trunk = params.get("MLP_0", {})  # the hidden layers, then the mean layer
  named = [(f"MLP_0/hidden_{i}", trunk.get(f"hidden_{i}")) for i in range(n)]
  return named + [(head, params.get(head))], ACTION_SIZE, f"hidden_{n}" in trunk


def _layers(policy_tree, hidden, distribution="tanh_normal", obs_size=task.FRAME_SIZE):
  """[(kernel, bias)] of the policy's layers, checked against the config's layer sizes."""
  named, out_size, extra = _dense_layers(policy_tree, hidden, distribution)
  sizes = [obs_size] + list(hidden) + [out_size]
  layers = []
  for i, (name, layer) in enumerate(named):
    if not isinstance(layer, dict) or "kernel" not in layer or "bias" not in layer:
      raise PolicyError(f"policy parameters lack layer {name} (network.distribution = "
                        f"{distribution!r})")
    kernel, bias = np.asarray(layer["kernel"]), np.asarray(layer["bias"])
    if kernel.shape != (sizes[i], sizes[i + 1]) or bias.shape != (sizes[i + 1],):
      raise PolicyError(f"policy layer {name} has shape {kernel.shape}, the config "
                        f"says {(sizes[i], sizes[i + 1])}")
    layers.append((kernel, bias))
  if extra:
    raise PolicyError(f"policy has more layers than network.policy_hidden = {list(hidden)}")
  return layers


def from_tree(tree, cfg, step=None):
  """An MlpPolicy from a checkpoint tree (checkpoints.params_to_tree) and the run config."""
  distribution = _setting(cfg, "network.distribution")
  if distribution not in DISTRIBUTIONS:
    raise PolicyError(f"network.distribution {distribution!r} has no NumPy policy; "
                      f"known: {', '.join(DISTRIBUTIONS)}")
  obs_size = task.observation_size(_setting(cfg, "env"))
  layers = _layers(tree.get("policy"), _setting(cfg, "network.policy_hidden"), distribution,
                   obs_size)
  if _setting(cfg, "ppo.normalize_observations"):
    norm = tree.get("normalizer") or {}
    if "mean" not in norm or "std" not in norm:
      raise PolicyError("checkpoint has no observation normaliser mean/std")
    mean, std = (policy_entry(norm[k]) for k in ("mean", "std"))
    if mean.shape != (obs_size,) or std.shape != (obs_size,):
      raise PolicyError(f"normaliser has shape {mean.shape}, expected ({obs_size},)")
  else:
    mean, std = np.zeros(obs_size), np.ones(obs_size)
  return MlpPolicy(layers, mean, std, _setting(cfg, "network.activation"), step, distribution)


def policy_entry(stat):
  """The policy's part of a normaliser statistic: the observation's own, or with a
  privileged critic (a dict of observations) its task.POLICY_KEY entry."""
  if isinstance(stat, dict):
    if task.POLICY_KEY not in stat:
      raise PolicyError(f"normaliser has no {task.POLICY_KEY!r} entry: {sorted(stat)}")
    stat = stat[task.POLICY_KEY]
  return np.asarray(stat)


def _baseline(cfg, mj_model):
  """The classical controller of detumble_jax.baseline (written separately)."""
  try:
    from detumble_jax import baseline  # pylint: disable=import-outside-toplevel
  except ModuleNotFoundError as e:
    if e.name != "detumble_jax.baseline":
      raise
    raise PolicyError("--policy baseline needs detumble_jax/baseline.py with "
                      "make_baseline(cfg, mj_model), which this checkout does not have") from e
  return baseline.make_baseline(cfg, mj_model)


def make_policy(kind, cfg, mj_model, ppo=None):
  """The obs -> action callable of a kind; 'ppo' returns the loaded MlpPolicy `ppo`."""
  if kind == "ppo":
    if ppo is None:
      raise PolicyError("--policy ppo needs a checkpoint")
    return ppo
  if kind == "zero":
    return ZeroPolicy()
  if kind == "baseline":
    return _baseline(cfg, mj_model)
  raise PolicyError(f"unknown policy {kind!r}; choose from {', '.join(KINDS)}")
