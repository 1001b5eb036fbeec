"""Experiment configs: the network, PPO and run defaults, dotted --set overrides,
validation, JSON round trip.

A config holds `name`, `env` (config.default_config()), `network`, `ppo` and `run`
(default_network(), default_ppo(), default_run()): their keys and kinds are the defaults'
keys and kinds. The experiments themselves are built by the registry in `experiments`.

The defaults are the paper's experiment (section III-A and the appendix) mapped onto Brax
PPO. Isaac Lab's "2000 iterations" (rsl_rl): each iteration collects 24 steps from every
env, then runs 5 epochs of 4 minibatches. In Brax's terms, with the paper's 4096 envs:
  batch_size * num_minibatches = 1024 * 4 = 4096 unrolls = one 24-step unroll per env,
  so one Brax training step = 4096 x 24 = 98,304 env steps = one rsl_rl iteration;
  num_timesteps = 2000 x 98,304 = 196.6 M env steps; num_updates_per_batch = 5.
What the defaults run (faster on one GPU, the same budget): 16384 envs, batch_size 1024 x 16
  minibatches = one 24-step unroll per env per iteration = 393,216 env steps; 500
  iterations = 196.6 M env steps, 5 epochs each: the paper's env steps, its 40,000
  minibatch updates and its minibatch of 24,576 samples, in a quarter of the iterations.
  The paper's own mapping: `--set ppo.num_envs=4096 --set ppo.batch_size=1024
  --set ppo.num_minibatches=4`.
Where the paper is silent: rsl_rl's adaptive-KL learning rate (1e-3 start, desired KL 0.01)
and entropy cost 1e-3. The action distribution is rsl_rl's, the paper's ("normal": one
learned std per action, 0.5 at init, the sample clipped by the env).
"""

import ast
import copy
import json
import sys

from ml_collections import config_dict

from detumble_jax import config as config_lib
from detumble_jax import policy, switches


class ConfigError(ValueError):
  """An unknown experiment, an unknown key or a bad value."""


def _parse(text: str):
  """A Python literal if the text is one ('true' and 'false' too, as shells write them), else the text."""
  word = text.strip().lower()
  if word in ("true", "false"):
    return word == "true"
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def apply_override(cfg: config_dict.ConfigDict, assignment: str) -> None:
  """Applies one 'dotted.key=value' to cfg in place; raises ConfigError if invalid."""
  if "=" not in assignment:
    raise ConfigError(f"--set expects key=value, got {assignment!r}")
  key, text = assignment.split("=", 1)
  key = key.strip()
  parent, _, leaf = key.rpartition(".")
  try:
    node = config_lib.lookup(cfg, parent) if parent else cfg
  except KeyError:
    raise ConfigError(f"unknown config key {key!r}") from None
  if not isinstance(node, config_dict.ConfigDict) or leaf not in node:
    raise ConfigError(f"unknown config key {key!r}")
  if isinstance(node[leaf], config_dict.ConfigDict):
    raise ConfigError(f"config key {key!r} is a group, not a value")
  value = _parse(text)
  old = node[leaf]
  if isinstance(old, tuple) and isinstance(value, list):
    value = tuple(value)
  if isinstance(old, bool) != isinstance(value, bool):
    raise ConfigError(f"bad value for {key}: {text!r} (expected {type(old).__name__})")
  try:
    node[leaf] = value
  except (TypeError, ValueError) as e:
    raise ConfigError(f"bad value for {key}: {text!r} (expected {type(old).__name__})") from e


# The paper's budget in Brax's batches (the module docstring): 500 iterations of one
# 24-step unroll of 16384 envs, in 16 minibatches.
NUM_ENVS = 16384
UNROLL = 24
MINIBATCHES = 16
ITERATIONS = 500


def default_network() -> config_dict.ConfigDict:
  """The paper's policy and value MLPs (Brax's ppo_networks)."""
  return config_dict.ConfigDict(dict(
      policy_hidden=(256, 256, 256), value_hidden=(256, 256, 256), activation="tanh",
      # Brax's action distribution (policy.DISTRIBUTIONS). "tanh_normal": tanh of a Gaussian
      # whose std the MLP outputs (softplus + 0.001). "normal": rsl_rl's, the paper's: a
      # Gaussian with one learned std per action, independent of the state, starting at
      # init_noise_std; the env clips the sample to [-1, 1].
      distribution="normal",
      init_noise_std=0.5,  # "normal" only
      # the policy's output layer at init, times this: 1 is Brax's lecun_uniform; small
      # values start PPO at about the zero action (Andrychowicz et al. 2021 advise 0.01)
      policy_head_init_scale=1.0,
      # the networks' matmul precision (detumble_jax/switches.py; None: XLA's default)
      matmul_precision=None))


def default_ppo() -> config_dict.ConfigDict:
  """The paper's PPO as brax ppo.train's arguments (the module docstring's mapping)."""
  return config_dict.ConfigDict(dict(
      num_timesteps=ITERATIONS * NUM_ENVS * UNROLL,
      num_envs=NUM_ENVS,
      unroll_length=UNROLL,
      batch_size=NUM_ENVS // MINIBATCHES,
      num_minibatches=MINIBATCHES,
      num_updates_per_batch=5,
      action_repeat=1,
      learning_rate=1e-3,
      learning_rate_schedule="ADAPTIVE_KL",
      desired_kl=0.01,
      # the adaptive rate's bounds (rsl_rl's and Brax's); it changes by 1.5x per minibatch
      learning_rate_schedule_min_lr=1e-5,
      learning_rate_schedule_max_lr=1e-2,
      entropy_cost=1e-3,
      discounting=0.99,
      gae_lambda=0.95,
      clipping_epsilon=0.2,
      max_grad_norm=1.0,
      normalize_observations=True,
      # Isaac Lab scales each step's reward by the policy dt (0.02 s).
      reward_scaling=0.02,
      # Brax's count, the start included: 10 eval points (checkpoint + evaluation), one per
      # tenth of the run; none at step 0 (runlog.Recorder evaluates after each interval)
      num_evals=11,
      num_eval_envs=256,
      deterministic_eval=True,
      seed=0,
  ))


def default_run() -> config_dict.ConfigDict:
  """Checkpointing and logging of a run."""
  # log_training_metrics: training-episode rows in metrics.jsonl. Off by default (Brax's
  # default too): Brax hands every step's (unroll x envs) episode metrics to a host callback,
  # 38 MB and (tools.bench, a 2-core CPU) 15 ms of host work per training step of
  # 393,216 env steps, while the GPU waits. The evaluation rows carry every reward term and
  # residual without it.
  # unroll_gae: Brax's GAE scan traced unrolled (detumble_jax/switches.py), off
  return config_dict.ConfigDict(dict(keep_checkpoints=3, log_training_metrics=False,
                                     unroll_gae=False))


SECTIONS = ("env", "network", "ppo", "run")
DEFAULTS = {"network": default_network, "ppo": default_ppo, "run": default_run}
# Values that may be None (Brax's default): kind '<kind>?'.
NULLABLE = ("ppo.learning_rate_schedule", "ppo.max_grad_norm", "network.matmul_precision")
# The kinds of the values whose default is None.
NONE_DEFAULT_KINDS = {"network.matmul_precision": "str"}


def section_kinds() -> dict:
  """{dotted key: kind} (config.is_kind) of the values outside env, from the defaults'
  values; env's kinds are default_config()'s."""
  kinds = {"name": "str"}
  for section, default in DEFAULTS.items():
    for key, value in config_lib.leaves(default()).items():
      dotted = f"{section}.{key}"
      kind = NONE_DEFAULT_KINDS[dotted] if value is None else config_lib.kind_of(value)
      kinds[dotted] = kind + ("?" if dotted in NULLABLE else "")
  return kinds


KINDS = section_kinds()
# ppo.learning_rate_schedule's values, those of Brax's ppo optimizer.LRSchedule (a test checks
# them): named here so that checking a config (the evaluator's first step) imports no Brax,
# which takes ~5 s
LR_SCHEDULES = ("NONE", "ADAPTIVE_KL")


def check_structure(d) -> None:
  """ConfigError unless d is a dict with a str name and dict sections env, network, ppo, run."""
  if not isinstance(d, dict):
    raise ConfigError(f"a config is a JSON object, not a {type(d).__name__}")
  for section in SECTIONS:
    if not isinstance(d.get(section), dict):
      what = "no" if section not in d else f"a {type(d[section]).__name__} as its"
      raise ConfigError(f"the config has {what} {section} section")
  if not isinstance(d.get("name"), str):
    raise ConfigError("the config has no name (a string)")


def check_kinds(d: dict) -> None:
  """ConfigError naming the first unknown or wrongly typed value of a config's dict form."""
  values = {k: v for k, v in config_lib.leaves(d).items() if not k.startswith("env.")}
  try:
    config_lib.check_kinds(config_lib.leaves(d["env"]), config_lib.env_kinds(), "env.")
    config_lib.check_kinds(values, KINDS)
  except ValueError as e:
    raise ConfigError(str(e)) from None


def check_values(cfg: config_dict.ConfigDict) -> None:
  """ConfigError for a missing required key, a non-finite float or an unknown enum value."""
  values = config_lib.leaves(cfg)
  missing = sorted(set(KINDS) - set(values))
  if missing:
    raise ConfigError(f"the config has no {missing[0]}")
  bad = config_lib.non_finite(values)
  if bad is not None:
    raise ConfigError(f"config value not finite: {bad} = {values[bad]!r}")
  net, p = cfg.network, cfg.ppo
  # the NumPy policy (eval) must run what PPO trained
  _one_of("network.activation", net.activation, sorted(policy.ACTIVATIONS))
  _one_of("network.distribution", net.distribution, policy.DISTRIBUTIONS)
  _one_of("ppo.learning_rate_schedule", p.learning_rate_schedule, (None, *LR_SCHEDULES))
  _one_of("network.matmul_precision", net.matmul_precision, (None, *switches.PRECISIONS))


def _one_of(name, value, known):
  if value not in known:
    raise ConfigError(f"config value out of range: {name} = {value!r} "
                      f"(one of {', '.join(str(k) for k in known)})")


def validate(cfg: config_dict.ConfigDict) -> None:
  """Checks structure, types, finiteness, enums, the env values and the PPO batch
  arithmetic; raises ConfigError."""
  d = cfg.to_dict()
  check_structure(d)
  check_kinds(d)
  check_values(cfg)
  try:
    config_lib.validate(cfg.env)
  except ValueError as e:
    raise ConfigError(str(e)) from e
  p = cfg.ppo
  positive = ("num_timesteps", "num_envs", "unroll_length", "batch_size", "num_minibatches",
              "num_updates_per_batch", "num_evals", "num_eval_envs")
  for name in positive:
    if p[name] <= 0:
      raise ConfigError(f"config value out of range: ppo.{name} = {p[name]!r}")
  if (p.batch_size * p.num_minibatches) % p.num_envs:
    raise ConfigError("ppo.batch_size * ppo.num_minibatches must be a multiple of ppo.num_envs")
  if not 0.0 < p.discounting <= 1.0:
    raise ConfigError(f"config value out of range: ppo.discounting = {p.discounting!r}")
  if p.learning_rate <= 0:
    raise ConfigError(f"config value out of range: ppo.learning_rate = {p.learning_rate!r}")
  if p.action_repeat < 1:
    raise ConfigError(f"config value out of range: ppo.action_repeat = {p.action_repeat!r}")
  if cfg.run.keep_checkpoints < 1:  # 0 would keep none: a run that cannot resume
    raise ConfigError("config value out of range: run.keep_checkpoints = "
                      f"{cfg.run.keep_checkpoints!r} (at least 1)")
  net = cfg.network
  for name in ("policy_hidden", "value_hidden"):
    if not all(n >= 1 for n in net[name]):
      raise ConfigError(f"config value out of range: network.{name} = {list(net[name])!r}")
  if not net.policy_head_init_scale >= 0:
    raise ConfigError("config value out of range: network.policy_head_init_scale = "
                      f"{net.policy_head_init_scale!r}")
  if not net.init_noise_std > 0:
    raise ConfigError(f"config value out of range: network.init_noise_std = {net.init_noise_std!r}")
  lo, hi = p.learning_rate_schedule_min_lr, p.learning_rate_schedule_max_lr
  if not 0.0 < lo <= hi:
    raise ConfigError(f"config value out of range: ppo.learning_rate_schedule_min_lr = {lo!r}"
                      f" (must be positive and at most the max, {hi!r})")


def to_json(cfg: config_dict.ConfigDict) -> str:
  """The config as indented JSON."""
  return json.dumps(json.loads(cfg.to_json()), indent=2, sort_keys=True)


# Env keys whose default changed behaviour when they were added: a config saved before a
# key existed gets the value that reproduces what it ran with, not today's default.
LEGACY_VALUES = {
    "observation.rate_encoding": "linear",  # Table I's raw rates
    "observation.encode_qdot": False,
    "solver.max_geom_pairs": -1,  # every pair
}


# Env keys of configs saved before they left the config, dropped on reading: the
# curriculum's run state, now initial.Schedule (the training budget and resume point set it).
RETIRED_VALUES = ("curriculum.total_steps_per_env", "curriculum.start_steps_per_env")


# Keys outside env added later, with the values that the runs saved before them ran with
# (Brax's defaults for the learning rate's bounds; training-episode rows were logged).
LEGACY_SETTINGS = {"network.distribution": "tanh_normal", "network.init_noise_std": 0.5,
                   "network.policy_head_init_scale": 1.0,
                   "ppo.learning_rate_schedule_min_lr": 1e-5,
                   "ppo.learning_rate_schedule_max_lr": 1e-2,
                   "run.log_training_metrics": True,
                   "network.matmul_precision": None, "run.unroll_gae": False}


# Env groups added after runs were saved, with what a run saved before one ran with: the
# group's defaults (LEGACY_VALUES where those changed). A saved env without any other group
# is refused: today's defaults need not be what it ran with (a 20-step run would replay as
# 750-step episodes without env.timing).
LEGACY_GROUPS = {
    "observation": "Table I's raw rates (observation.rate_encoding 'linear', LEGACY_VALUES)",
    "sensing": "exact sensors (every sensing value 0)",
    "actuation": "exact, immediate actuators (every actuation value 0)",
}
_noted = set()  # the migration lines printed by this process, each printed once


def from_dict(d: dict, source: str = "the saved config") -> config_dict.ConfigDict:
  """A config rebuilt from its JSON form; env keys added since it was saved get defaults,
  and env groups added since (LEGACY_GROUPS) what it ran with, said in one line on stderr.

  ConfigError (one line) for a dict without the config's sections, without an env group
  that has no migration, or with an unknown or wrongly typed value; validate() checks the
  values themselves. source names the config in those lines.
  """
  check_structure(d)
  d = {**d, "env": _without(d["env"], RETIRED_VALUES)}
  check_kinds(d)
  cfg = config_dict.ConfigDict(_floats_as_floats(d))
  for dotted, old in LEGACY_SETTINGS.items():
    section, key = dotted.split(".")
    if key not in d[section]:
      cfg[section][key] = old
  env = config_lib.default_config()
  migrate_groups(d["env"], env, source)
  for dotted, old in LEGACY_VALUES.items():
    if not _has(d["env"], dotted):
      group, leaf = dotted.rsplit(".", 1)
      config_lib.lookup(env, group)[leaf] = old
  _merge(env, d["env"])
  cfg.env = env
  return cfg


def migrate_groups(saved_env: dict, env: config_dict.ConfigDict, source: str) -> list:
  """The env groups that saved_env lacks (each with a migration, LEGACY_GROUPS, said in one
  line); ConfigError for a group lacking without one."""
  groups = [k for k, v in env.items() if isinstance(v, config_dict.ConfigDict)]
  missing = [g for g in groups if g not in saved_env]
  refused = [g for g in missing if g not in LEGACY_GROUPS]
  if refused:
    raise ConfigError(
        f"{source} has no env.{refused[0]} group: a saved config keeps every group it ran "
        "with (today's defaults need not be what it ran with); restore the group")
  if missing:
    line = (f"note: {source} predates env.{', env.'.join(missing)}: migrated to what it ran "
            f"with, {'; '.join(LEGACY_GROUPS[g] for g in missing)}")
    if line not in _noted:
      _noted.add(line)
      print(line, file=sys.stderr, flush=True)
  return missing


def _floats_as_floats(d: dict) -> dict:
  """d with the float values outside env that JSON holds as ints (1 for 1.0) as floats,
  so that a later --set of a fraction is not refused as a change of type."""
  out = {k: dict(v) if k in SECTIONS else v for k, v in d.items()}
  for dotted, kind in KINDS.items():
    section, _, key = dotted.partition(".")
    if kind.startswith("float") and key and isinstance(out[section].get(key), int):
      out[section][key] = float(out[section][key])
  return out


def _without(saved: dict, dotted_keys) -> dict:
  """A copy of a saved (JSON) dict without the dotted keys it holds."""
  out = copy.deepcopy(saved)
  for dotted in dotted_keys:
    parent, _, leaf = dotted.rpartition(".")
    try:
      node = config_lib.lookup(out, parent) if parent else out
    except KeyError:
      continue
    if isinstance(node, dict):
      node.pop(leaf, None)
  return out


def _has(saved: dict, dotted: str) -> bool:
  """Whether a saved (JSON) dict holds a dotted key."""
  try:
    config_lib.lookup(saved, dotted)
  except KeyError:
    return False
  return True


def _merge(node: config_dict.ConfigDict, saved: dict) -> None:
  """Writes saved values over a default config (JSON lists back into tuples)."""
  for key, value in saved.items():
    if key in node and isinstance(node[key], config_dict.ConfigDict) and isinstance(value, dict):
      _merge(node[key], value)
    elif key in node and isinstance(node[key], tuple) and isinstance(value, list):
      node[key] = tuple(value)
    else:
      node[key] = value
