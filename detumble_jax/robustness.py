"""The robustness suites: every policy under off-nominal conditions, on the same seeds.

  python -m detumble_jax.eval --suite robustness|flight [--episodes N] [--checkpoint DIR]
                              [--seed S] [--conditions NAME ...]

robustness: the physics, the target and Table I's sensors off-nominal (SUITE); flight: the
sensors and actuators as flown, each alone and all together (FLIGHT_SUITE).

Each condition (episodes.Condition, data for the episode engine) changes the env config
(what the physics and sensors do; the policies are not told) or the drawn target; episode i
uses default_rng([seed, i]) for every policy.
"""

import copy
import functools
import sys

import numpy as np

from detumble_jax import (cli, config as config_lib, episodes, metrics, policy as policy_lib,
                          report)
from detumble_jax.metrics import RESIDUALS

POLICIES = policy_lib.KINDS
COM_OFFSET = 0.05  # m, the com_5cm condition's CoM offset (random direction)
NOMINAL_MASS = 30.0  # kg, the target mass the scene's inertia belongs to


# --- what the conditions change ---------------------------------------------------------------
def rates_times(k):
  """Env change: the initial linear and angular speed bounds times k."""
  def env(cfg):
    c = copy.deepcopy(cfg)
    c.initial.v_max, c.initial.w_max = k * cfg.initial.v_max, k * cfg.initial.w_max
    return c
  return env


def noise_times(k):
  """Env change: the target estimate's noise (both sigmas) times k."""
  def env(cfg):
    c = copy.deepcopy(cfg)
    c.noise.v_deb, c.noise.w_deb = k * cfg.noise.v_deb, k * cfg.noise.w_deb
    return c
  return env


def kappa_times(k):
  """Env change: the wrench filter's kappa times k (a slower thruster and wheel response)."""
  def env(cfg):
    c = copy.deepcopy(cfg)
    c.action.kappa = k * cfg.action.kappa
    return c
  return env


def thruster_x_efficiency(e):
  """Env change: the x thruster delivers e of its command."""
  def env(cfg):
    c = copy.deepcopy(cfg)
    c.platform.wrench_efficiency = (e,) + tuple(cfg.platform.wrench_efficiency[1:])
    return c
  return env


def target_mass(mass):
  """Target change: this mass (kg), the scene's inertia scaled with it."""
  def target(draw, rng, nominal_inertia):  # pylint: disable=unused-argument
    return draw._replace(mass=np.asarray(mass), inertia=nominal_inertia * mass / NOMINAL_MASS)
  return target


def com_offset(radius):
  """Target change: the CoM offset by radius (m) in a direction from the episode's rng."""
  def target(draw, rng, nominal_inertia):  # pylint: disable=unused-argument
    u = rng.standard_normal(3)
    return draw._replace(com=radius * u / np.linalg.norm(u))
  return target


def with_values(**groups):
  """Env change: the given values of config groups, e.g. with_values(sensing={...})."""
  def env(cfg):
    c = copy.deepcopy(cfg)
    for group, values in groups.items():
      c[group].update(values)
    return c
  return env


def flight_values(imu):
  """{group: values} of every sensor and actuator as flown, with IMU_PRESETS[imu]."""
  return {"sensing": {**config_lib.IMU_PRESETS[imu], **config_lib.FLIGHT_SENSING},
          "actuation": dict(config_lib.FLIGHT_ACTUATION)}


Condition = episodes.Condition
SUITE = (
    Condition("nominal", env=copy.deepcopy),
    Condition("rates_x2", env=rates_times(2.0)),
    Condition("rates_x3", env=rates_times(3.0)),
    Condition("mass_15kg", env=copy.deepcopy, target=target_mass(15.0)),
    Condition("mass_60kg", env=copy.deepcopy, target=target_mass(60.0)),
    Condition("com_5cm", env=copy.deepcopy, target=com_offset(COM_OFFSET)),
    Condition("noise_x3", env=noise_times(3.0)),
    Condition("kappa_half", env=kappa_times(0.5)),
    Condition("thruster_x_50pct", env=thruster_x_efficiency(0.5)),
)
CONDITIONS = tuple(c.name for c in SUITE)
_S, _A = config_lib.FLIGHT_SENSING, config_lib.FLIGHT_ACTUATION


def as_flown(sensing=None, actuation=None):
  """Env change for the flight suite: Table I's exact sensors and continuous wrench (the
  default groups, whatever the policy's config had), then the given sensor and actuator
  values; each condition means the same for a policy trained with or without them."""
  exact = config_lib.default_config()
  return with_values(sensing={**exact.sensing.to_dict(), **(sensing or {})},
                     actuation={**exact.actuation.to_dict(), **(actuation or {})})


FLIGHT_SUITE = (
    Condition("table_i", env=as_flown()),  # the exact sensors, the continuous wrench
    Condition("gyro_tactical", env=as_flown(sensing=config_lib.IMU_PRESETS["tactical"])),
    Condition("gyro_navigation", env=as_flown(sensing=config_lib.IMU_PRESETS["navigation"])),
    Condition("base_velocity", env=as_flown(
        sensing={"base_velocity_sigma": _S["base_velocity_sigma"]})),
    Condition("encoders", env=as_flown(sensing={
        "encoder_counts": _S["encoder_counts"], "encoder_noise": _S["encoder_noise"]})),
    Condition("target_latency", env=as_flown(
        sensing={"target_latency_steps": _S["target_latency_steps"]})),
    Condition("thrusters_pwm", env=as_flown(
        actuation={"thruster_min_on_time": _A["thruster_min_on_time"]})),
    Condition("thruster_errors", env=as_flown(actuation={
        "thruster_scale_sigma": _A["thruster_scale_sigma"],
        "misalignment_sigma": _A["misalignment_sigma"]})),
    Condition("wrench_delay", env=as_flown(
        actuation={"wrench_delay_steps": _A["wrench_delay_steps"]})),
    Condition("flight_navigation", env=as_flown(**flight_values("navigation"))),
    Condition("flight_all", env=as_flown(**flight_values("tactical"))),  # experiments/flight.py's
)
SUITES = {"robustness": SUITE, "flight": FLIGHT_SUITE}


class SuiteError(ValueError):
  """A condition that the suite does not have."""


def condition(name, suite=SUITE) -> Condition:
  """The suite's condition of a name; SuiteError if there is none."""
  for c in suite:
    if c.name == name:
      return c
  raise SuiteError(f"unknown condition {name!r}; this suite has {', '.join(c.name for c in suite)}")


def chosen(suite, names=None) -> tuple:
  """The suite's conditions of the given names, in the suite's order (all for None);
  ValueError names an unknown one."""
  if not names:
    return tuple(suite)
  wanted = {condition(n, suite).name for n in names}
  return tuple(c for c in suite if c.name in wanted)


def condition_config(cfg, name, suite=SUITE):
  """A copy of the env config under a condition."""
  return condition(name, suite).env(cfg)


def adjust_draw(name, draw, rng, nominal_inertia):
  """The episode's target under a condition (mass and inertia scale together)."""
  return condition(name).target(draw, rng, nominal_inertia)


# --- the suite --------------------------------------------------------------------------------
def run_condition(cfg, cond, mlp, n, seed, workers, steps=None, bar=None):
  """{policy kind: summary of its n episodes} under one condition (the policies' episodes
  stepped together, on the same draws)."""
  from ml_collections import config_dict  # pylint: disable=import-outside-toplevel
  c = cond.env(cfg)
  steps = steps or c.timing.episode_steps
  frozen = config_dict.FrozenConfigDict(c)
  with episodes.Engine(c, min(workers, n)) as engine:
    makers = {kind: functools.partial(policy_lib.make_policy, kind, frozen, engine.rp.model,
                                      mlp if kind == "ppo" else None)
              for kind in POLICIES}
    cols = episodes.compare(engine, makers, n, seed, steps, condition=cond, bar=bar)
  return {kind: metrics.summarize(cols[kind]) for kind in POLICIES}


def run_suite(cfg, mlp, n, seed, workers, steps=None, suite=SUITE):
  """{condition: {policy kind: summary}} over a suite's conditions (one progress bar)."""
  total = len(suite) * len(POLICIES) * n
  with cli.progress(total, steps or cfg.timing.episode_steps) as bar:
    return {c.name: run_condition(cfg, c, mlp, n, seed, workers, steps, bar) for c in suite}


def table_lines(results):
  """A terminal table: the four residual means, success, time to detumble, impulse ratios."""
  head = (f"{'condition':18}{'policy':10}" + "".join(f"{k:>10}" for k in RESIDUALS)
          + f"{'success':>9}{'t_det s':>9}{'f ratio':>9}{'tau ratio':>10}")
  lines = [head]
  for name, per_policy in results.items():
    for kind, r in per_policy.items():
      res = "".join(f"{r['residuals'][k]['mean']:>10.2e}" for k in RESIDUALS)
      t = r["time_to_detumble"]
      t_txt = f"{t['mean']:>9.2f}" if t["n"] else f"{'-':>9}"
      lines.append(f"{name:18}{kind:10}{res}{100 * r['success_rate']:>8.0f}%{t_txt}"
                   f"{r['impulse_ratio']['thrust']['median']:>9.2f}"
                   f"{r['impulse_ratio']['wheel']['median']:>10.2f}")
  return lines


def figure(results, path):
  """One PNG: the mean of the four residuals and the success rate, per condition and policy."""
  from detumble_jax import plots  # pylint: disable=import-outside-toplevel
  names = list(results)
  kinds = list(next(iter(results.values())))
  mean4 = {k: [np.mean([results[c][k]["residuals"][r]["mean"] for r in RESIDUALS])
               for c in names] for k in kinds}
  success = {k: [results[c][k]["success_rate"] for c in names] for k in kinds}
  plots.robustness_figure(names, mean4, success, path)


def write(out, summary):
  """robustness.json and robustness.png (a warning where the figure cannot be drawn)."""
  report.write_json(out / "robustness.json", summary)
  try:
    report.atomic(out / "robustness.png", lambda tmp: figure(summary["results"], tmp))
  except (ImportError, OSError, ValueError) as e:
    print(f"warning: figure not written: {e}", file=sys.stderr)
