"""A classical detumbling controller: momentum damping of the coupled system (array functions).

The law, all in the base frame (the frame of the observation):
  h = [P; L] = A x,  x = [v_b, w_b, dz(qdot)] (20 noise-free observed rates; dz: dead zone)
    P is the coupled system's linear momentum (N s), L its angular momentum about the combined
    CoM (N m s), and A (6 x 20) the free-floating system's momentum map at the capture
    posture: each body's CoM Jacobian weighted by its mass and inertia, with the target's
    twist that of the grippers (rigid grasp). Its base columns alone (A[:, :6], the
    rigid-body approximation) are [M 1, -M [r_c]x; 0, I_c].
  f = -sat(k_v P)                          thrust at the base CoM (N)
  tau = sat(-k_w L + r_c x f)              wheels (N m): the thrust's moment about the
                                           combined CoM, (-r_c) x f, is cancelled
  dq = clip((-k_q (q - q_capture) - d_q qdot) / dq_max)   unit joint deltas: the arms hold
                                           the capture posture compliantly
sat scales a vector down until its largest component meets the per-axis limit, keeping its
direction. In closed loop dP/dt = f and dL/dt = tau + (-r_c) x f = -k_w L: both momenta
decay at 1/k_v, 1/k_w seconds (until saturation), and a system with no momentum is at rest
once the servos have damped its internal (arm/grasp) motion.

Assumptions: the grasp is rigid (welds), the arms stay near the capture posture (the map is
evaluated there once), the target is nominal (30 kg, scene inertia, CoM at its origin;
the env randomises these by 20% and 2 cm, which moves the decay rates, not the rest point:
the map's rigid block is invertible, so h = 0 with the nominal map and the joints still
means every body at rest), and the wrench filter's 0.09 s
lag is fast next to the 1/k decay times (k = 2/s with the lag: damping ratio ~1.2). The noisy
target estimate (obs[0:6]) is not used: the base IMU and the joint encoders give the target's
motion through the arms' kinematics without noise. The accelerations and the previous action
are not used either: the law is static. Joint rates below RATE_DEADBAND are ignored: in
float32 MJX a joint held by a small constant servo torque keeps a "velocity" of up to
ulp(q) / (2 dt), 1e-5 to 5e-5 rad/s at |q| of 0.5 to 4 rad, that never moves it, and
fed into the map that phantom rate is thrust the base then carries; a real encoder's rate
noise asks for the same dead zone. The arms' posture term is a servo spring of k_q kp
(100 N m/rad on J1-J4, 25 on J5-J7) that saturates at kp dq_max (1 N m, 0.25 N m).
"""

from typing import NamedTuple

import numpy as np

from detumble_jax import model as model_lib
from detumble_jax.arrays import xp_of
from detumble_jax.momentum import (base_frame_inertia, base_frame_momentum_map, combined_com,
                                   keyframe_data)
from detumble_jax.observe import decode_rates

# --- default gains --------------------------------------------------------------------------
# Tuned on MJX env episodes at full ranges (seeds jax.random.split(PRNGKey(1000), n), not the
# evaluation's). Final residuals at t = 15 s, means over the episodes, in 1e-5 m/s (v) and
# 1e-5 rad/s (w); impulse sum |f| dt (N s), sum |tau| dt (N m s). Unlisted gains: defaults.
#   n=16, k_q 0.5, no dead zone  v_deb  v_base  w_deb   w_base  mean4  impulse f / tau
#   zero policy                  331    52.3    253     253     222    0     / 0
#   k_v = k_w = 0.25             7.89   1.19    5.95    5.97    5.25   0.276 / 0.288
#   k_v = k_w = 0.5              1.16   0.054   0.47    0.41    0.52   0.282 / 0.295
#   k_v = k_w = 1                0.97   0.038   0.31    0.29    0.40   0.283 / 0.295
#   k_v = k_w = 2                0.85   0.037   0.34    0.28    0.38   0.283 / 0.296
#   k_v = k_w = 4                0.95   0.032   0.24    0.22    0.36   0.289 / 0.301
#   k_v = k_w = 8                0.91   0.034   0.23    0.22    0.35   0.342 / 0.363
#   k = 1, k_q 0                 0.82   0.014   0.088   0.015   0.24   0.283 / 0.296
#   k = 1, k_q 0.1               0.87   0.042   0.35    0.31    0.39   0.283 / 0.296
#   k = 1, k_q 1                 0.99   0.038   0.30    0.28    0.40   0.283 / 0.295
#   k = 1, d_q 0.002 s           0.94   0.038   0.31    0.29    0.40   0.283 / 0.295
#   k = 1, d_q 0.01 s            0.97   0.038   0.35    0.29    0.41   0.283 / 0.295
#   k = 1, joint_rates 0         1.01   0.0008  0.064   0.0017  0.27   0.283 / 0.296
#   k = 2, k_q 0                 0.91   0.017   0.10    0.020   0.26   0.284 / 0.296
#   k = 2, joint_rates 0         0.89   0.0006  0.034   0.0019  0.23   0.285 / 0.298
#   k = 2, jr 0, k_q 0.05        0.96   0.0055  0.19    0.011   0.29   0.291 / 0.305
#   k = 2, jr 0, k_q 0           0.97   0.0004  0.046   0.0010  0.26   0.284 / 0.296
#   k = 1, jr 0, k_q 0           0.96   0.0008  0.072   0.0029  0.26   0.283 / 0.296
#   k = 4, jr 0, k_q 0           0.83   0.0005  0.059   0.0012  0.22   0.288 / 0.296
#   k_v 2, k_w 1, jr 0, k_q 0    0.80   0.0009  0.071   0.0022  0.22   0.284 / 0.296
#   k_v 1, k_w 2, jr 0, k_q 0    1.09   0.0006  0.058   0.0018  0.29   0.283 / 0.296
#   n=32, k_q 0.5
#   zero policy                  312    52.3    238     238     210    0     / 0
#   k = 2, joint_rates 0         0.91   0.0005  0.045   0.0018  0.24   0.275 / 0.278
#   k = 2, dead zone 5e-5 rad/s  0.92   0.0005  0.047   0.0014  0.24   0.273 / 0.276  (chosen)
#   k = 2, dead zone 2e-4 rad/s  0.85   0.0010  0.058   0.0025  0.23   0.274 / 0.277
#   k_v 2, k_w 1, joint_rates 0  0.77   0.0007  0.056   0.0020  0.21   0.275 / 0.276
#   k = 4, joint_rates 0         0.87   0.0004  0.050   0.0012  0.23   0.313 / 0.317
#   k = 1, joint_rates 0         1.00   0.0007  0.067   0.0016  0.27   0.273 / 0.276
# Every gain from 0.5/s to 8/s reaches the same floor, set by v_deb ~ 1e-5 m/s: a float32
# artifact of MJX, not motion. Over the last 2 s the target's velocity integrates to ~2e-5 m
# while its position moves < 2e-8 m (at x = 1.2 m an ulp is 1.2e-7 m, more than 2 v dt), and
# the same law in C MuJoCo (float64) ends at <= 2e-10 m/s (v) and <= 7e-9 rad/s (w). So the
# choice is by other criteria: k = 2/s (0.5 s decay; 4/s and more spend more impulse against
# the filter lag, 8/s 20% more), the joint rates with a dead zone (the full map for the
# capture transient, none of the phantom rates at rest), the posture held (k_q 0.5: the arms
# end within 6e-6 rad of the capture posture instead of drifting 2.6 mrad), no extra damping.
# The thrust impulse is the least possible, |P0|, within 0.2% (C MuJoCo, 16 episodes: 0.2942
# vs 0.2937 N s): the thrust does not overshoot.
# Held out (n=16, PRNGKey(3000)), the defaults: 0.86, 0.00054, 0.059, 0.0014, mean4 0.23,
# impulse 0.289 / 0.298; the zero policy there: 338, 53.1, 257, 257, mean4 226.
K_LINEAR = 2.0  # 1/s, linear-momentum decay rate: f = -K_LINEAR * P
K_ANGULAR = 2.0  # 1/s, angular-momentum decay rate about the combined CoM
K_POSTURE = 0.5  # 1 (rad per rad), share of the posture error commanded per policy step
D_POSTURE = 0.0  # s (rad per rad/s), joint delta per joint rate: damping beyond the servos' kv
JOINT_RATES = 1.0  # 1 uses the arm joint rates in the momentum map, 0 the rigid-body map
RATE_DEADBAND = 5e-5  # rad/s, joint rates within it are taken as zero (soft dead zone)


class BaselineParams(NamedTuple):
  """The controller's model and gains (numpy arrays and floats, or their jax forms)."""
  momentum_map: object  # (6, 20): [P (N s); L about the combined CoM (N m s)] from [v_b, w_b, qdot]
  r_c: object  # (3,) m, base CoM -> combined CoM, base frame
  q_capture: object  # (14,) rad, arm joints at the capture keyframe
  total_mass: object  # kg, nominal coupled system
  inertia_c: object  # (3, 3) kg m^2, rigid composite inertia about the combined CoM, base frame
  f_max: object  # N per axis
  tau_max: object  # N m per axis
  dq_max: object  # rad per policy step
  k_v: object = K_LINEAR
  k_w: object = K_ANGULAR
  k_q: object = K_POSTURE
  d_q: object = D_POSTURE
  joint_rates: object = JOINT_RATES
  rate_deadband: object = RATE_DEADBAND


def baseline_params(cfg, mj_model, **gains) -> BaselineParams:
  """The controller of a scene's capture keyframe; gains override the defaults by name."""
  idx = model_lib.scene_index(mj_model)
  d = keyframe_data(mj_model)
  rt = d.xmat[idx.base_body].reshape(3, 3).T
  mass, com = combined_com(mj_model, d)
  return BaselineParams(
      momentum_map=base_frame_momentum_map(mj_model, d, idx),
      r_c=rt @ (com - d.xipos[idx.base_body]),
      # rounded to float32, the precision of MJX's qpos: the float32 (jax) form then takes
      # q - q_capture exactly, as the numpy form does (the posture gain amplifies it 100 times)
      q_capture=np.asarray(d.qpos[idx.arm_qpos], np.float32).astype(np.float64),
      total_mass=float(mass),
      inertia_c=base_frame_inertia(mj_model, d, idx),
      f_max=float(cfg.platform.f_max), tau_max=float(cfg.platform.tau_max),
      dq_max=float(cfg.action.dq_max), **gains)


def saturate(x, limit):
  """x scaled down, direction kept, until no component exceeds limit."""
  xp = xp_of(x)
  return x / xp.maximum(1.0, xp.max(xp.abs(x)) / limit)


def dead_zone(x, width):
  """x shrunk towards zero by width, zero inside it (continuous)."""
  xp = xp_of(x, width)
  return xp.sign(x) * xp.maximum(xp.abs(x) - width, 0.0)


def momentum_estimate(obs, p: BaselineParams):
  """Base-frame P (N s) and L about the combined CoM (N m s) from the decoded observation."""
  xp = xp_of(obs, *p)
  qdot = p.joint_rates * dead_zone(obs[32:46], p.rate_deadband)
  rates = xp.concatenate([obs[6:12], qdot])
  h = xp.asarray(p.momentum_map) @ rates
  return h[:3], h[3:]


def wrench_command(momentum, angular_momentum, p: BaselineParams):
  """Unit wrench [f / f_max, tau / tau_max] damping both momenta, base frame."""
  xp = xp_of(momentum, angular_momentum, *p)
  f = saturate(-p.k_v * momentum, p.f_max)
  # the thrust acts at the base CoM, -r_c from the combined CoM: cancel its moment
  tau = saturate(-p.k_w * angular_momentum + xp.cross(xp.asarray(p.r_c), f), p.tau_max)
  return xp.concatenate([f / p.f_max, tau / p.tau_max])


def posture_command(q, qdot, p: BaselineParams):
  """Unit joint deltas pulling the arms back to the capture posture."""
  xp = xp_of(q, qdot, *p)
  dq = -p.k_q * (q - xp.asarray(p.q_capture)) - p.d_q * qdot  # rad
  return xp.clip(dq / p.dq_max, -1.0, 1.0)


def baseline_action(obs, p: BaselineParams):
  """The 20-float action in [-1, 1] from the 66-float observation, rates decoded (SI)."""
  xp = xp_of(obs, *p)
  momentum, angular = momentum_estimate(obs, p)
  action = xp.concatenate([posture_command(obs[18:32], obs[32:46], p),
                           wrench_command(momentum, angular, p)])
  return xp.clip(action, -1.0, 1.0)


def as_jax(p: BaselineParams) -> BaselineParams:
  """The same parameters as float32 jax arrays (for jit, vmap over gains)."""
  from jax import numpy as jp  # pylint: disable=import-outside-toplevel
  return BaselineParams(*(jp.asarray(v, jp.float32) for v in p))


def make_baseline(cfg, mj_model, **gains):
  """A numpy obs (66,) -> action (20,) callable (the replayer's policy)."""
  p = baseline_params(cfg, mj_model, **gains)
  return lambda obs: baseline_action(decode_rates(np.asarray(obs, np.float64), cfg), p)


def make_baseline_jax(cfg, mj_model, **gains):
  """A jit-able (and vmap-able) jax obs (66,) -> action (20,) function for the MJX env."""
  p = as_jax(baseline_params(cfg, mj_model, **gains))
  return lambda obs: baseline_action(decode_rates(obs, cfg), p)
