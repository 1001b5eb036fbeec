"""Action -> arm joint targets and the filtered, clipped base wrench (array functions).

actuator_controls is Table I's exact actuator; flight_actuator_controls adds actuation.py's
thrusters as flown (pulse-width modulation, delay, per-episode errors). Every function takes
one episode's arrays or a block of episodes (leading axes).
"""

from detumble_jax import actuation
from detumble_jax.arrays import xp_of
from detumble_jax.sensing import delay_line

N_JOINTS = 14  # 2 arms x 7 joints
N_WRENCH = 6  # base force (3) and torque (3), base frame


def split_action(action):
  """Clips the policy output to [-1, 1] (NaN as 0) and splits it into (joint deltas,
  wrench command): no non-finite value reaches the physics."""
  xp = xp_of(action)
  a = xp.clip(xp.where(xp.isnan(action), 0.0, action), -1.0, 1.0)
  return a[..., :N_JOINTS], a[..., N_JOINTS:]


def joint_targets(q, dq_unit, dq_max):
  """Servo targets q* = q + dq (rad), dq = dq_unit * dq_max."""
  return q + dq_unit * dq_max


def filter_wrench(command, previous, kappa):
  """First-order wrench dynamics F_t = kappa F* + (1 - kappa) F_{t-1}, in [-1, 1]^6."""
  xp = xp_of(command, previous)
  return xp.clip(kappa * command + (1.0 - kappa) * previous, -1.0, 1.0)


def wrench_scale(f_max, tau_max, xp):
  """Per-axis scale (N, N, N, N m, N m, N m) from a unit wrench to the base wrench."""
  return xp.asarray([f_max] * 3 + [tau_max] * 3)


def base_wrench(unit_wrench, f_max, tau_max):
  """Base wrench in N and N m (base frame, at the base CoM) from a unit wrench."""
  xp = xp_of(unit_wrench)
  return unit_wrench * wrench_scale(f_max, tau_max, xp)


def actuator_controls(q, action, previous_unit_wrench, cfg):
  """MuJoCo ctrl (14 servo targets then 6 wrench components) and the new unit wrench."""
  xp = xp_of(q, action, previous_unit_wrench)
  dq_unit, command = split_action(action)
  unit_wrench = filter_wrench(command, previous_unit_wrench, cfg.action.kappa)
  delivered = base_wrench(unit_wrench, cfg.platform.f_max, cfg.platform.tau_max)
  ctrl = xp.concatenate([
      joint_targets(q, dq_unit, cfg.action.dq_max),
      delivered * xp.asarray(cfg.platform.wrench_efficiency),
  ], axis=-1)
  return ctrl, unit_wrench


def flight_actuator_controls(q, action, previous_unit_wrench, wrench_delay, draw, cfg):
  """(ctrl, unit wrench, applied unit wrench, delay line) with the actuators as flown.

  The unit wrench is the first-order filter's new state (as actuator_controls returns it);
  the applied one is the modulated unit wrench acting over this step, pushed into the
  delay line (wrench_delay, (..., cfg.actuation.wrench_delay_steps, 6)) that many steps ago;
  draw is the episode's actuation.ActuatorDraw.
  """
  xp = xp_of(q, action, previous_unit_wrench)
  dq_unit, command = split_action(action)
  unit_wrench = filter_wrench(command, previous_unit_wrench, cfg.action.kappa)
  applied, wrench_delay = delay_line(wrench_delay, actuation.modulated(unit_wrench, cfg))
  ctrl = xp.concatenate([joint_targets(q, dq_unit, cfg.action.dq_max),
                         actuation.delivered_wrench(applied, draw, cfg)], axis=-1)
  return ctrl, unit_wrench, applied, wrench_delay
