"""Actuators as flown: on/off thrusters, their errors, a command delay (array functions).

Pure functions of numpy or jax.numpy arrays, of one episode or a block of episodes (leading
axes), shared by the MJX env and the C MuJoCo replayer. The chain from the env's filtered
unit wrench (control.filter_wrench) to the wrench on the base, per policy step of dt seconds:
  1. thrusters: pulse-width modulation. Each axis's valve is open for |u| dt, rounded to
     a multiple of the minimum on-time t_min (the minimum impulse bit is f_max t_min); the
     step's average force is f_max times that on-fraction. The wheels stay continuous.
  2. delay: the modulated unit wrench acts delay_steps policy steps later (delay_line).
  3. errors fixed per episode: each thruster axis's force scaled by its magnitude factor
     (and platform.wrench_efficiency), then the force and the torque each turned by a
     small fixed rotation (the thruster cluster's and the wheel assembly's misalignment).
Per episode it takes N_EPISODE_NORMALS standard normals (layout EPISODE_*).
"""

import math
from typing import NamedTuple

from detumble_jax.arrays import matvec, quat_to_mat, xp_of

N_EPISODE_NORMALS = 9
EPISODE_SCALE = slice(0, 3)  # thrust magnitude error per axis
EPISODE_FORCE_TILT = slice(3, 6)  # rotation vector of the force direction
EPISODE_TORQUE_TILT = slice(6, 9)  # rotation vector of the torque direction


class ActuatorDraw(NamedTuple):
  """One episode's actuator errors (base frame)."""
  thrust_scale: object  # (3,) delivered / nominal force per thruster axis
  force_rotation: object  # (3, 3) nominal -> delivered force direction
  torque_rotation: object  # (3, 3) nominal -> delivered torque direction


def active(cfg) -> bool:
  """Whether any actuator departs from the continuous, exact, immediate wrench."""
  a = cfg.actuation
  return bool(a.thruster_min_on_time > 0 or a.thruster_scale_sigma > 0
              or a.misalignment_sigma > 0 or a.wrench_delay_steps > 0)


def rotation_matrix(rotvec):
  """The rotation (..., 3, 3) by |rotvec| rad about rotvec's direction (exact, orthonormal)."""
  xp = xp_of(rotvec)
  angle = xp.sqrt(xp.sum(rotvec * rotvec, axis=-1))[..., None]
  # sin(angle / 2) / angle, finite at 0: numpy's and jax's sinc(x) = sin(pi x) / (pi x)
  half_sinc = 0.5 * xp.sinc(angle / (2.0 * math.pi))
  return quat_to_mat(xp.concatenate([xp.cos(0.5 * angle), half_sinc * rotvec], axis=-1))


def actuator_draw(unit, cfg) -> ActuatorDraw:
  """The episode's errors from N_EPISODE_NORMALS standard normals."""
  a = cfg.actuation
  return ActuatorDraw(1.0 + a.thruster_scale_sigma * unit[..., EPISODE_SCALE],
                      rotation_matrix(a.misalignment_sigma * unit[..., EPISODE_FORCE_TILT]),
                      rotation_matrix(a.misalignment_sigma * unit[..., EPISODE_TORQUE_TILT]))


def pwm_on_fraction(u, dt, min_on_time):
  """Signed on-fraction in [-1, 1] of a valve commanded to the average u in [-1, 1] over dt (s).

  The on-time |u| dt is rounded to the nearest multiple of min_on_time (s), halves up, and
  capped at dt: a command shorter than half the minimum on-time fires nothing.
  """
  xp = xp_of(u)
  pulses = xp.floor(xp.abs(u) * (dt / min_on_time) + 0.5)
  return xp.sign(u) * xp.minimum(pulses * (min_on_time / dt), 1.0)


def modulated(unit_wrench, cfg):
  """The unit wrench with its thrust entries pulse-width modulated (the wheels unchanged)."""
  xp = xp_of(unit_wrench)
  a = cfg.actuation
  if a.thruster_min_on_time <= 0:
    return unit_wrench
  dt = cfg.timing.physics_dt * cfg.timing.substeps
  return xp.concatenate([pwm_on_fraction(unit_wrench[..., 0:3], dt, a.thruster_min_on_time),
                         unit_wrench[..., 3:6]], axis=-1)


def delivered_wrench(unit_wrench, draw: ActuatorDraw, cfg):
  """Base wrench (N, N m; base frame, at the base CoM) from the unit wrench that acts."""
  xp = xp_of(unit_wrench, *draw)
  p = cfg.platform
  eff = xp.asarray(p.wrench_efficiency)
  force = draw.thrust_scale * eff[0:3] * p.f_max * unit_wrench[..., 0:3]
  torque = eff[3:6] * p.tau_max * unit_wrench[..., 3:6]
  return xp.concatenate([matvec(draw.force_rotation, force),
                         matvec(draw.torque_rotation, torque)], axis=-1)
