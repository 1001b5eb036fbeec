"""Table I observation (66 floats) and its noise (array functions for MJX and C MuJoCo).

Order and frames of the observation vector:
  [0:3]   v_deb estimate   target CoM linear velocity, base frame, m/s, noisy
  [3:6]   w_deb estimate   target angular velocity, base frame, rad/s, noisy
  [6:9]   v_b              base CoM linear velocity, base frame, m/s
  [9:12]  w_b              base angular velocity, base frame, rad/s
  [12:15] a_b              base linear acceleration over the last policy step, base frame, m/s^2
  [15:18] alpha_b          base angular acceleration over the last policy step, base frame, rad/s^2
  [18:32] q                arm joint positions, left J1-J7 then right J1-J7, rad
  [32:46] qdot             arm joint velocities, rad/s
  [46:66] a_{t-1}          previous policy action (14 joint deltas, 6 wrench), unit range
The base frame is the frame of an onboard sensor: the target estimate comes from the
servicer's own tracking and the rates from its IMU, so both are expressed there.
With cfg.sensing off (the default) the base rates and joints are exact (observation); with
it on they are sensing.py's measurements (measured_observation), same order and frames.
The rate entries [0:18] (and qdot [32:46] if encode_qdot) are encoded by cfg.observation
(asinh(x / scale) by default, see config.py); decode_rates gives back the SI values.
Every function takes one episode's arrays or a block of episodes (leading axes before the
vectors', as in arrays.py).
"""

from typing import NamedTuple

import numpy as np

from detumble_jax.arrays import (free_body_velocity, matvec, quat_to_mat, rotated_body_velocity,
                                 sq_norm, transpose, xp_of)

OBS_SIZE = 66
N_RATES = 18  # obs[0:18]: the base and target velocities and accelerations


class Kinematics(NamedTuple):
  """True state read from qpos/qvel: world-frame CoM velocities, joints, base rotation."""
  v_base: object  # m/s, world
  w_base: object  # rad/s, world
  v_deb: object  # m/s, world
  w_deb: object  # rad/s, world
  q: object  # rad
  qdot: object  # rad/s
  rot_base: object  # base-to-world rotation matrix


def read_kinematics(qpos, qvel, idx, base_com, target_com):
  """Kinematics from generalized coordinates; *_com are CoM positions in body frames (m)."""
  rot_base = quat_to_mat(qpos[..., idx.base_qpos[3:7]])
  v_base, w_base = rotated_body_velocity(qvel[..., idx.base_qvel], rot_base, base_com)
  v_deb, w_deb = free_body_velocity(
      qvel[..., idx.target_qvel], qpos[..., idx.target_qpos[3:7]], target_com)
  return Kinematics(v_base, w_base, v_deb, w_deb, qpos[..., idx.arm_qpos],
                    qvel[..., idx.arm_qvel], rot_base)


def raw_observation(kin: Kinematics, prev_base_twist, noise_unit, prev_action, cfg):
  """The 66-float observation in SI units (before encode_rates); prev_base_twist is (v_b,
  w_b) world at the last step."""
  xp = xp_of(kin.v_base, prev_base_twist, noise_unit, prev_action)
  rt = transpose(kin.rot_base)  # world -> base frame
  policy_dt = cfg.timing.physics_dt * cfg.timing.substeps
  twist = xp.concatenate([kin.v_base, kin.w_base], axis=-1)
  accel = (twist - prev_base_twist) / policy_dt
  sigma = xp.asarray([cfg.noise.v_deb] * 3 + [cfg.noise.w_deb] * 3)
  noisy = xp.concatenate([kin.v_deb, kin.w_deb], axis=-1) + sigma * noise_unit
  return xp.concatenate([
      matvec(rt, noisy[..., 0:3]), matvec(rt, noisy[..., 3:6]),
      matvec(rt, kin.v_base), matvec(rt, kin.w_base),
      matvec(rt, accel[..., 0:3]), matvec(rt, accel[..., 3:6]),
      kin.q, kin.qdot, prev_action,
  ], axis=-1)


def observation(kin: Kinematics, prev_base_twist, noise_unit, prev_action, cfg):
  """The 66-float observation (raw_observation, encoded)."""
  return encode_rates(raw_observation(kin, prev_base_twist, noise_unit, prev_action, cfg), cfg)


def raw_measured_observation(meas, prev_action):
  """The 66-float observation in SI units from a sensing.Measurement (base frame)."""
  xp = xp_of(meas.twist, prev_action)
  return xp.concatenate([meas.target, meas.twist, meas.accel, meas.q, meas.qdot, prev_action],
                        axis=-1)


def measured_observation(meas, prev_action, cfg):
  """The 66-float observation from a sensing.Measurement (base frame, SI units), encoded."""
  return encode_rates(raw_measured_observation(meas, prev_action), cfg)


def rate_scales(cfg, xp):
  """Per-entry scale of the 66 entries: the rates' scales, 1 where an entry is not a rate.

  Rates: (v, w) of the target, (v, w) of the base, (a, alpha) in obs[0:18], qdot in
  obs[32:46] (encoded only with cfg.observation.encode_qdot). The target estimate is scaled
  by its noise where that is coarser than the scale: finer than the noise there is nothing
  to resolve, and the noise reads as about +-1.
  """
  o, n = cfg.observation, cfg.noise
  v_deb, w_deb = max(o.v_scale, n.v_deb), max(o.w_scale, n.w_deb)
  return xp.asarray([v_deb] * 3 + [w_deb] * 3 + [o.v_scale] * 3 + [o.w_scale] * 3
                    + [o.a_scale] * 3 + [o.alpha_scale] * 3 + [1.0] * 14
                    + [o.qdot_scale] * 14 + [1.0] * 20)


def rate_mask(cfg, xp):
  """True at the encoded entries of the 66: obs[0:18], and qdot (obs[32:46]) if encode_qdot."""
  qdot = bool(cfg.observation.encode_qdot)
  return xp.asarray([True] * N_RATES + [False] * 14 + [qdot] * 14 + [False] * 20)


def _at_rates(x, encode, cfg):
  """x with encode(x_i, scale_i) at its encoded entries (rate_mask), the others as they are."""
  xp = xp_of(x)
  mask, scales = rate_mask(cfg, xp), rate_scales(cfg, xp)
  if xp is np:  # the encoded entries alone: arcsinh of all 66 costs a block 6 times more
    at = np.flatnonzero(mask)
    out = np.array(x, dtype=np.result_type(x, scales))
    out[..., at] = encode(out[..., at], scales[at])
    return out
  return xp.where(mask, encode(x, scales), x)


def encode_rates(raw, cfg):
  """The 66-float observation with SI rates as the policy sees it (cfg.observation)."""
  if cfg.observation.rate_encoding == "linear":
    return raw
  return _at_rates(raw, lambda x, scale: xp_of(x).arcsinh(x / scale), cfg)


def decode_rates(obs, cfg):
  """The observation with its rates back in SI units (m/s, rad/s, m/s^2, rad/s^2)."""
  if cfg.observation.rate_encoding == "linear":
    return obs
  return _at_rates(obs, lambda x, scale: xp_of(x).sinh(x) * scale, cfg)


def sanitize(obs):
  """Replaces non-finite entries by zero so that no NaN reaches the policy."""
  xp = xp_of(obs)
  return xp.where(xp.isfinite(obs), obs, 0.0)


def implausible(qpos, qvel, kin: Kinematics, idx, term):
  """True where the physics state is non-finite or implausibly fast (term: the limits)."""
  xp = xp_of(qpos, qvel)
  finite = xp.all(xp.isfinite(qpos), axis=-1) & xp.all(xp.isfinite(qvel), axis=-1)
  speed2 = xp.maximum(sq_norm(kin.v_base), sq_norm(kin.v_deb))
  rate2 = xp.maximum(sq_norm(kin.w_base), sq_norm(kin.w_deb))
  too_fast = ((speed2 > term.max_body_speed ** 2) | (rate2 > term.max_body_rate ** 2)
              | (xp.max(xp.abs(qvel[..., idx.arm_qvel]), axis=-1) > term.max_joint_speed))
  return ~finite | too_fast
