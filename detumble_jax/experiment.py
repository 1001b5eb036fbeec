"""Experiment configs: dotted --set overrides, validation, JSON round trip.

The configs themselves are built by the registry in the top-level `experiments` package.
"""

import ast
import json
import sys

from ml_collections import config_dict

from detumble_jax import config as config_lib
from detumble_jax import policy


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


# The kinds (config.is_kind) of the values outside env, whose kinds are default_config()'s.
# '?': may be None (Brax's default). A saved config may lack the OPTIONAL keys: the runs
# saved before they existed ran with Brax's defaults.
KINDS = {
    "name": "str",
    "network.policy_hidden": "ints", "network.value_hidden": "ints",
    "network.activation": "str", "network.distribution": "str",
    "network.init_noise_std": "float", "network.policy_head_init_scale": "float",
    "ppo.num_timesteps": "int", "ppo.num_envs": "int", "ppo.unroll_length": "int",
    "ppo.batch_size": "int", "ppo.num_minibatches": "int", "ppo.num_updates_per_batch": "int",
    "ppo.action_repeat": "int", "ppo.learning_rate": "float",
    "ppo.learning_rate_schedule": "str?", "ppo.desired_kl": "float",
    "ppo.learning_rate_schedule_min_lr": "float", "ppo.learning_rate_schedule_max_lr": "float",
    "ppo.entropy_cost": "float", "ppo.discounting": "float", "ppo.gae_lambda": "float",
    "ppo.clipping_epsilon": "float", "ppo.max_grad_norm": "float?",
    "ppo.normalize_observations": "bool", "ppo.reward_scaling": "float",
    "ppo.num_evals": "int", "ppo.num_eval_envs": "int", "ppo.deterministic_eval": "bool",
    "ppo.seed": "int",
    "run.keep_checkpoints": "int", "run.log_training_metrics": "bool",
}
OPTIONAL = ("ppo.learning_rate_schedule_min_lr", "ppo.learning_rate_schedule_max_lr",
            "run.log_training_metrics")
SECTIONS = ("env", "network", "ppo", "run")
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
  missing = sorted(set(KINDS) - set(values) - set(OPTIONAL))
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
  # configs saved before these keys existed ran with Brax's defaults
  lo = p.get("learning_rate_schedule_min_lr", 1e-5)
  hi = p.get("learning_rate_schedule_max_lr", 1e-2)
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


# Network keys added later, with the values that the runs saved before them used.
LEGACY_NETWORK = {"distribution": "tanh_normal", "init_noise_std": 0.5,
                  "policy_head_init_scale": 1.0}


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
  check_kinds(d)
  cfg = config_dict.ConfigDict(_floats_as_floats(d))
  for key, old in LEGACY_NETWORK.items():
    if key not in d["network"]:
      cfg.network[key] = old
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
