"""Sensors as flown: gyro, navigation filter, joint encoders, a lagging target estimate.

Pure array functions (numpy or jax.numpy, arrays.xp_of) shared by the MJX env and the C
MuJoCo replayer, on one episode's arrays or a block of episodes (leading axes). Every random
number comes in as an array of standard normals; the state that a sensor carries from one
policy step to the next is a SensorState. Per episode:
N_EPISODE_NORMALS normals (the gyro's initial bias); per policy step, the reset's
observation included: N_STEP_NORMALS normals (layout in STEP_*) and the 6 normals of the
target estimate that observe.observation takes today.

What the sensors measure, all in the base frame at each policy step (dt = policy step, s):
  w_b   gyro: w + b + (arw / sqrt(dt)) n; b a first-order Gauss-Markov bias (sigma, tau)
  v_b   navigation filter: v + sigma_v n, white
  a_b, alpha_b  finite differences of the measured (v_b, w_b) over dt
  q     joint position sensors: q + sigma_q n, rounded to 2 pi / counts
  qdot  finite difference of the measured q over dt (both exact without an encoder model)
  target (v_deb, w_deb) estimate: observe's noisy estimate, latency policy steps old
config.py's sensing group holds the constants; all zero is today's exact observation.
"""

import math
from typing import NamedTuple

from detumble_jax.arrays import matvec, transpose, xp_of

N_EPISODE_NORMALS = 3  # the gyro bias at reset
N_STEP_NORMALS = 23
STEP_GYRO = slice(0, 3)  # gyro white noise (angle random walk)
STEP_BIAS = slice(3, 6)  # gyro bias drive
STEP_VELOCITY = slice(6, 9)  # navigation filter
STEP_ENCODERS = slice(9, 23)  # 14 joint position sensors


class SensorState(NamedTuple):
  """What the sensors carry between policy steps (base frame)."""
  gyro_bias: object  # (3,) rad/s
  twist: object  # (6,) measured v_b (m/s) and w_b (rad/s) at the last step
  q: object  # (14,) measured joint angles at the last step, rad
  target: object  # (..., latency, 6) target estimates (m/s, rad/s) not yet delivered, oldest first


class Measurement(NamedTuple):
  """One policy step's measurements, base frame, SI units: the observation's rates and joints."""
  target: object  # (6,) v_deb (m/s), w_deb (rad/s) estimate
  twist: object  # (6,) v_b (m/s), w_b (rad/s)
  accel: object  # (6,) a_b (m/s^2), alpha_b (rad/s^2)
  q: object  # (14,) rad
  qdot: object  # (14,) rad/s


def active(cfg) -> bool:
  """Whether any sensor departs from Table I's exact base rates, joints and target timing."""
  s = cfg.sensing
  return bool(s.gyro_arw > 0 or s.gyro_bias_sigma > 0 or s.base_velocity_sigma > 0
              or s.encoder_counts > 0 or s.encoder_noise > 0 or s.target_latency_steps > 0)


def encoders_active(cfg) -> bool:
  """Whether the joint angles are measured (noise, counts); if not, q and qdot are exact."""
  return bool(cfg.sensing.encoder_counts > 0 or cfg.sensing.encoder_noise > 0)


def policy_dt(cfg) -> float:
  """The policy step, s."""
  return cfg.timing.physics_dt * cfg.timing.substeps


def gauss_markov_coefficients(tau, dt):
  """(phi, drive) of x' = phi x + drive sigma n: a first-order Gauss-Markov process with
  correlation time tau (s), sampled every dt (s), whose stationary 1-sigma is sigma."""
  phi = math.exp(-dt / tau)
  return phi, math.sqrt(1.0 - phi * phi)


def gauss_markov_step(x, unit, sigma, tau, dt):
  """One dt step of a first-order Gauss-Markov process of stationary std sigma (x's unit)."""
  phi, drive = gauss_markov_coefficients(tau, dt)
  return phi * x + (drive * sigma) * unit


def white_rate_sigma(arw, dt):
  """1-sigma (rad/s) of a rate averaged over dt (s) under angle random walk arw (rad/sqrt(s))."""
  return arw / math.sqrt(dt)


def gyro_rate(w, bias, unit, arw, dt):
  """Measured angular rate (rad/s): true w plus bias plus white noise of angle random walk arw."""
  return w + bias + white_rate_sigma(arw, dt) * unit


def quantize(x, step):
  """x rounded to the nearest multiple of step (halves up): error within [-step/2, step/2)."""
  xp = xp_of(x)
  return step * xp.floor(x / step + 0.5)


def encoder_step(counts):
  """Angle of one count (rad) of a sensor with `counts` counts per revolution."""
  return 2.0 * math.pi / counts


def encoder_angles(q, unit, noise, counts):
  """Measured joint angles (rad): q plus noise (1-sigma, rad), rounded to one count (0: not)."""
  noisy = q + noise * unit
  return quantize(noisy, encoder_step(counts)) if counts > 0 else noisy


def finite_difference(x, x_previous, dt):
  """(x - x_previous) / dt."""
  return (x - x_previous) / dt


def delay_line(buffer, value):
  """(the value pushed n steps ago, the buffer with `value` pushed).

  buffer (..., n, k) holds the last n values (..., k), oldest first; n = 0 is no delay
  (value itself).
  """
  if buffer.shape[-2] == 0:
    return value, buffer
  xp = xp_of(buffer, value)
  return buffer[..., 0, :], xp.concatenate([buffer[..., 1:, :], value[..., None, :]], axis=-2)


def filled_delay_line(value, n):
  """A delay line (..., n, k) of n copies of value (..., k): for n steps it returns value."""
  xp = xp_of(value)
  shape = value.shape[:-1] + (n,) + value.shape[-1:]
  return xp.broadcast_to(value[..., None, :], shape) * 1.0


def target_estimate(kin, unit, cfg):
  """observe's noisy target estimate (v_deb m/s, w_deb rad/s), base frame, now (unit: 6 normals)."""
  xp = xp_of(kin.v_deb, unit)
  rt = transpose(kin.rot_base)  # world -> base frame
  sigma = xp.asarray([cfg.noise.v_deb] * 3 + [cfg.noise.w_deb] * 3)
  noisy = xp.concatenate([kin.v_deb, kin.w_deb], axis=-1) + sigma * unit
  return xp.concatenate([matvec(rt, noisy[..., 0:3]), matvec(rt, noisy[..., 3:6])], axis=-1)


def base_twist(kin, bias, step_unit, cfg):
  """Measured (v_b m/s, w_b rad/s), base frame: navigation filter and gyro."""
  xp = xp_of(kin.v_base, bias, step_unit)
  s, rt = cfg.sensing, transpose(kin.rot_base)
  v = matvec(rt, kin.v_base) + s.base_velocity_sigma * step_unit[..., STEP_VELOCITY]
  w = gyro_rate(matvec(rt, kin.w_base), bias, step_unit[..., STEP_GYRO], s.gyro_arw,
                policy_dt(cfg))
  return xp.concatenate([v, w], axis=-1)


def joint_angles(kin, step_unit, cfg):
  """Measured joint angles (rad); exact without an encoder model."""
  s = cfg.sensing
  if not encoders_active(cfg):
    return kin.q
  return encoder_angles(kin.q, step_unit[..., STEP_ENCODERS], s.encoder_noise, s.encoder_counts)


def joint_rates(kin, q, q_previous, cfg):
  """Joint rates (rad/s): the measured angles' finite difference, exact without an encoder model."""
  if not encoders_active(cfg):
    return kin.qdot
  return finite_difference(q, q_previous, policy_dt(cfg))


def initial_bias(episode_unit, cfg):
  """The gyro bias at reset (rad/s, base frame): drawn from the stationary distribution."""
  return cfg.sensing.gyro_bias_sigma * episode_unit[..., 0:3]


def first_measurement(kin, episode_unit, step_unit, target_unit, cfg):
  """(Measurement, SensorState) at reset: no earlier sample, so the accelerations and the
  encoders' joint rates read 0 and the target estimate is the reset's for the first
  latency steps."""
  xp = xp_of(kin.v_base, episode_unit, step_unit, target_unit)
  bias = initial_bias(episode_unit, cfg)
  twist = base_twist(kin, bias, step_unit, cfg)
  q = joint_angles(kin, step_unit, cfg)
  target = target_estimate(kin, target_unit, cfg)
  qdot = kin.qdot if not encoders_active(cfg) else xp.zeros_like(q)
  meas = Measurement(target, twist, xp.zeros_like(twist), q, qdot)
  state = SensorState(bias, twist, q, filled_delay_line(target, cfg.sensing.target_latency_steps))
  return meas, state


def measure(kin, state: SensorState, step_unit, target_unit, cfg):
  """(Measurement, SensorState) one policy step after `state`; kin is the true state now."""
  s, dt = cfg.sensing, policy_dt(cfg)
  bias = gauss_markov_step(state.gyro_bias, step_unit[..., STEP_BIAS], s.gyro_bias_sigma,
                           s.gyro_bias_tau, dt)
  twist = base_twist(kin, bias, step_unit, cfg)
  q = joint_angles(kin, step_unit, cfg)
  delivered, buffer = delay_line(state.target, target_estimate(kin, target_unit, cfg))
  meas = Measurement(delivered, twist, finite_difference(twist, state.twist, dt), q,
                     joint_rates(kin, q, state.q, cfg))
  return meas, SensorState(bias, twist, q, buffer)
