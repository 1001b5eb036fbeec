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

With cfg's sensors or actuators as flown (sensing.py, actuation.py), FlightBaseline and
make_flight_baseline_jax apply the same law to a Kalman filter's estimate of h, with the
thrust shaped for the on/off thrusters (below, "sensors and actuators as flown").

The array functions take one observation or a block of them (leading axes before the
vectors' and matrices'), the filter state with the same leading axes; filter_init makes
one episode's.
"""

from typing import NamedTuple

import numpy as np

from detumble_jax import actuation, control, model as model_lib, sensing
from detumble_jax.arrays import matvec, transpose, xp_of
from detumble_jax.momentum import (base_frame_inertia, base_frame_momentum_map, combined_com,
                                   keyframe_data, skew)
from detumble_jax.observe import OBS_SIZE, decode_rates

# --- default gains (how they were chosen: docs/experiments.md, "Baseline gains") ---------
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


def decoded_frame(obs, cfg):
  """The observation's current frame (its first 66 floats: the policy may see more,
  task.observation_size) with the rates decoded to SI units."""
  return decode_rates(obs[..., :OBS_SIZE], cfg)


def saturate(x, limit):
  """x scaled down, direction kept, until no component exceeds limit."""
  xp = xp_of(x)
  return x / xp.maximum(1.0, xp.max(xp.abs(x), axis=-1, keepdims=True) / limit)


def dead_zone(x, width):
  """x shrunk towards zero by width, zero inside it (continuous)."""
  xp = xp_of(x, width)
  return xp.sign(x) * xp.maximum(xp.abs(x) - width, 0.0)


def momentum_estimate(obs, p: BaselineParams):
  """Base-frame P (N s) and L about the combined CoM (N m s) from the decoded observation."""
  xp = xp_of(obs, *p)
  qdot = p.joint_rates * dead_zone(obs[..., 32:46], p.rate_deadband)
  rates = xp.concatenate([obs[..., 6:12], qdot], axis=-1)
  h = matvec(xp.asarray(p.momentum_map), rates)
  return h[..., :3], h[..., 3:]


def wrench_command(momentum, angular_momentum, p: BaselineParams):
  """Unit wrench [f / f_max, tau / tau_max] damping both momenta, base frame."""
  xp = xp_of(momentum, angular_momentum, *p)
  f = saturate(-p.k_v * momentum, p.f_max)
  # the thrust acts at the base CoM, -r_c from the combined CoM: cancel its moment
  tau = saturate(-p.k_w * angular_momentum + xp.cross(xp.asarray(p.r_c), f), p.tau_max)
  return xp.concatenate([f / p.f_max, tau / p.tau_max], axis=-1)


def posture_command(q, qdot, p: BaselineParams):
  """Unit joint deltas pulling the arms back to the capture posture."""
  xp = xp_of(q, qdot, *p)
  dq = -p.k_q * (q - xp.asarray(p.q_capture)) - p.d_q * qdot  # rad
  return xp.clip(dq / p.dq_max, -1.0, 1.0)


def baseline_action(obs, p: BaselineParams):
  """The 20-float action in [-1, 1] from the 66-float observation, rates decoded (SI)."""
  xp = xp_of(obs, *p)
  momentum, angular = momentum_estimate(obs, p)
  action = xp.concatenate([posture_command(obs[..., 18:32], obs[..., 32:46], p),
                           wrench_command(momentum, angular, p)], axis=-1)
  return xp.clip(action, -1.0, 1.0)


def as_jax(p: BaselineParams) -> BaselineParams:
  """The same parameters as float32 jax arrays (for jit, vmap over gains)."""
  from jax import numpy as jp  # pylint: disable=import-outside-toplevel
  return BaselineParams(*(jp.asarray(v, jp.float32) for v in p))


def flight_active(cfg) -> bool:
  """Whether the sensors or actuators are as flown, so the baseline needs its filter."""
  return sensing.active(cfg) or actuation.active(cfg)


def make_baseline(cfg, mj_model, **gains):
  """A numpy obs (66,) -> action (20,) callable (the replayer's policy), which also maps a
  block (B, 66) -> (B, 20) (its `batched` attribute says so to episodes.block_policy).

  With cfg's sensors or actuators as flown it is a FlightBaseline, whose reset() the
  replayer calls before each episode.
  """
  if flight_active(cfg):
    return FlightBaseline(cfg, mj_model, **gains)
  p = baseline_params(cfg, mj_model, **gains)

  def act(obs):
    return baseline_action(decoded_frame(np.asarray(obs, np.float64), cfg), p)
  act.batched = True
  return act


def make_baseline_jax(cfg, mj_model, **gains):
  """A jit-able (and vmap-able) jax obs (66,) -> action (20,) function for the MJX env:
  the law on the observation as it comes (make_flight_baseline_jax adds the filter)."""
  p = as_jax(baseline_params(cfg, mj_model, **gains))
  return lambda obs: baseline_action(decoded_frame(obs, cfg), p)


# --- sensors and actuators as flown: a Kalman filter of the system's momentum ---------------
# The law above damps h = A x, x the observed [v_b, w_b, qdot]. With cfg.sensing on, x is
# noisy (navigation filter, gyro white noise, finite differences of quantized encoders), so
# the flight baseline damps a Kalman estimate of h instead. Its model, base frame, per
# policy step dt:
#   h_k = F_k h_{k-1} + G u_{k-1} + process noise,  F_k = I - dt blockdiag([w]x, [w]x)
#   z_k = A x_k = h_k + measurement noise (covariance R = A Sigma_x A^T)
# Momentum changes only by the wrench, G u: u is the unit wrench that acted over the last
# step, which the controller knows, since it replicates the env's filter, modulation and
# delay from its own actions (control.filter_wrench, actuation.modulated, sensing.delay_line);
# F turns h with the base (w: the gyro's rate). The process noise is what the controller
# cannot know: each episode's thrust magnitude and misalignment errors on the impulse G u
# (cfg.actuation), and a floor that keeps the gain near dt / FILTER_MEMORY at rest, because
# the map is exact only at the capture posture with the nominal target (+-20 % mass), so old
# measurements of h grow stale. The gyro bias is not estimated: no attitude reference is
# observed, so a constant rate error is indistinguishable from a constant momentum, and it
# sets a floor of the bias on the base rate. The joint rates go in without the dead zone:
# the filter averages them, and the average of quantized finite differences is unbiased.
PRIOR_MOMENTUM = 10.0  # N s and N m s, 1-sigma of the prior: uninformative next to |h0| < 1
FILTER_MEMORY = 5.0  # s, the filter's averaging time at rest (its gain ~ dt / FILTER_MEMORY)
MIN_RATE_SIGMA = 1e-6  # m/s, rad/s: the least noise a measured rate is modelled with
# A minimum pulse fires only against momentum beyond this many of the estimate's 1-sigma:
# nearer rest the estimate's noise, not the momentum, would decide it
PULSE_CONFIDENCE = 2.0


class FilterParams(NamedTuple):
  """The flight baseline's filter model and its actuator replica (numpy or jax)."""
  meas_cov: object  # (6, 6) R, (N s, N m s)^2
  input_map: object  # (6, 6) G: momentum change (N s, N m s) over one step per unit wrench
  floor_cov: object  # (6, 6) process-noise floor per step
  prior_cov: object  # (6, 6) covariance of the prior (zero momentum)
  thrust_error_var: object  # 1, variance of the thrust magnitude error per axis
  tilt_var: object  # rad^2, variance of each misalignment angle
  dt: object  # s, the policy step


class FilterState(NamedTuple):
  """What the flight baseline carries between policy steps (base frame)."""
  momentum: object  # (6,) estimate of [P (N s); L_c (N m s)]
  covariance: object  # (6, 6) its error covariance
  unit_wrench: object  # (6,) replica of the env's wrench filter state
  delay: object  # (wrench_delay_steps, 6) replica of the env's delay line
  applied: object  # (6,) the unit wrench that acts over the coming step


def rate_sigmas(cfg):
  """(20,) 1-sigma of the measured [v_b (m/s), w_b (rad/s), qdot (rad/s)], white part.

  The encoders' rate is the difference of two readings over dt, each off by a uniform
  quantization error (variance step^2 / 12) and the noise.
  """
  s, dt = cfg.sensing, sensing.policy_dt(cfg)
  step = sensing.encoder_step(s.encoder_counts) if s.encoder_counts > 0 else 0.0
  qdot = np.sqrt(2.0 * (step ** 2 / 12.0 + s.encoder_noise ** 2)) / dt
  qdot = qdot if sensing.encoders_active(cfg) else 0.0
  sigmas = np.array([s.base_velocity_sigma] * 3 + [sensing.white_rate_sigma(s.gyro_arw, dt)] * 3
                    + [qdot] * 14)
  return np.maximum(sigmas, MIN_RATE_SIGMA)


def input_map(p: BaselineParams, dt):
  """(6, 6) G: [dP; dL_c] over dt (N s, N m s) per unit wrench; the thrust acts at the base
  CoM, -r_c from the combined CoM, so it also turns L_c by (-r_c) x f."""
  g = np.zeros((6, 6))
  g[:3, :3] = p.f_max * dt * np.eye(3)
  g[3:, :3] = -skew(np.asarray(p.r_c)) * p.f_max * dt
  g[3:, 3:] = p.tau_max * dt * np.eye(3)
  return g


def filter_params(cfg, p: BaselineParams) -> FilterParams:
  """The filter model for cfg's sensors and actuators and the controller's map."""
  dt = sensing.policy_dt(cfg)
  a = np.asarray(p.momentum_map)
  meas_cov = a @ np.diag(rate_sigmas(cfg) ** 2) @ a.T
  return FilterParams(
      meas_cov=meas_cov, input_map=input_map(p, dt),
      floor_cov=(dt / FILTER_MEMORY) ** 2 * meas_cov,
      prior_cov=PRIOR_MOMENTUM ** 2 * np.eye(6),
      thrust_error_var=float(cfg.actuation.thruster_scale_sigma) ** 2,
      tilt_var=float(cfg.actuation.misalignment_sigma) ** 2, dt=dt)


def filter_init(fp: FilterParams, cfg) -> FilterState:
  """The state before an episode's first observation: the prior, no command yet."""
  xp = xp_of(*fp)
  return FilterState(xp.zeros(6), xp.asarray(fp.prior_cov) * 1.0, xp.zeros(6),
                     xp.zeros((cfg.actuation.wrench_delay_steps, 6)), xp.zeros(6))


def tilt_cov(v, tilt_var):
  """(3, 3) covariance of dtheta x v for a rotation vector dtheta ~ N(0, tilt_var I)."""
  xp = xp_of(v, tilt_var)
  outer = v[..., :, None] * v[..., None, :]
  return tilt_var * (xp.sum(v * v, axis=-1)[..., None, None] * xp.eye(3) - outer)


def actuator_noise(applied, p: BaselineParams, fp: FilterParams):
  """(6, 6) covariance of the impulse error of one step of the unit wrench `applied`: the
  episode's unknown thrust magnitude and force and torque misalignments."""
  xp = xp_of(applied, *fp)
  f = applied[..., 0:3] * (p.f_max * fp.dt)  # N s
  t = applied[..., 3:6] * (p.tau_max * fp.dt)  # N m s
  cov_f = fp.thrust_error_var * diagonal_matrix(f * f) + tilt_cov(f, fp.tilt_var)
  arm = -xp.asarray(skew_of(p.r_c))  # the force error's moment about the combined CoM
  return xp.concatenate([
      xp.concatenate([cov_f, cov_f @ arm.T], axis=-1),
      xp.concatenate([arm @ cov_f, arm @ cov_f @ arm.T + tilt_cov(t, fp.tilt_var)], axis=-1)],
      axis=-2)


def diagonal_matrix(d):
  """The diagonal matrices (..., n, n) of vectors d (..., n)."""
  xp = xp_of(d)
  eye = xp.eye(d.shape[-1], dtype=bool)
  return xp.where(eye, d[..., :, None], xp.zeros((), d.dtype))


def skew_of(r):
  """[r]x of a numpy or jax 3-vector."""
  xp = xp_of(r)
  x, y, z = r[..., 0], r[..., 1], r[..., 2]
  o = xp.zeros_like(x)
  return xp.stack([xp.stack([o, -z, y], axis=-1), xp.stack([z, o, -x], axis=-1),
                   xp.stack([-y, x, o], axis=-1)], axis=-2)


def rotation_transition(w, dt):
  """(6, 6) F = I - dt blockdiag([w]x, [w]x): base-frame momenta over dt at base rate w."""
  xp = xp_of(w)
  turn = xp.eye(3) - dt * skew_of(w)
  zero = xp.zeros_like(turn)
  return xp.concatenate([xp.concatenate([turn, zero], axis=-1),
                         xp.concatenate([zero, turn], axis=-1)], axis=-2)


def filter_update(state: FilterState, z, w, p: BaselineParams, fp: FilterParams):
  """(momentum, covariance) after one step: predicted with the wrench that acted over it
  and the base rate w (rad/s), then corrected by the measured momentum z (Joseph form)."""
  xp = xp_of(state.momentum, z, w, *fp)
  f = rotation_transition(w, fp.dt)
  h = matvec(f, state.momentum) + matvec(xp.asarray(fp.input_map), state.applied)
  cov = (f @ state.covariance @ transpose(f) + actuator_noise(state.applied, p, fp)
         + xp.asarray(fp.floor_cov))
  r = xp.asarray(fp.meas_cov)
  gain = transpose(xp.linalg.solve(cov + r, cov))  # cov (cov + R)^-1, both symmetric
  keep = xp.eye(6) - gain
  return (h + matvec(gain, z - h),
          keep @ cov @ transpose(keep) + gain @ r @ transpose(gain))


def measured_momentum(obs, p: BaselineParams):
  """z = A x (N s, N m s) of the decoded observation's rates, joint rates without dead zone."""
  xp = xp_of(obs, *p)
  return matvec(xp.asarray(p.momentum_map),
                xp.concatenate([obs[..., 6:12], obs[..., 32:46]], axis=-1))


def pulse_floor(unit_force, momentum, threshold, quantum):
  """Thrust on-fractions that the modulation would drop (below half a quantum) raised to one
  quantum against momentum (N s) of at least threshold (N s, per axis): the last pulses then
  leave |P| within the threshold instead of the law's dead band (f_max quantum / (2 k_v))."""
  xp = xp_of(unit_force, momentum, threshold)
  lost = (xp.abs(unit_force) < 0.5 * quantum) & (xp.abs(momentum) >= threshold)
  return xp.where(lost, -xp.sign(momentum) * quantum, unit_force)


def pulse_threshold(covariance, impulse_bit):
  """(3,) N s: the linear momentum a minimum pulse is fired against, half an impulse bit
  (what one pulse corrects) or PULSE_CONFIDENCE times the estimate's 1-sigma if larger."""
  xp = xp_of(covariance)
  sigma = xp.sqrt(xp.maximum(xp.diagonal(covariance, axis1=-2, axis2=-1)[..., 0:3], 0.0))
  return xp.maximum(0.5 * impulse_bit, PULSE_CONFIDENCE * sigma)


def invert_filter(target, previous, kappa):
  """The command that brings the first-order wrench filter from previous to target, in [-1, 1]."""
  xp = xp_of(target, previous)
  return xp.clip((target - (1.0 - kappa) * previous) / kappa, -1.0, 1.0)


def flight_wrench(momentum, covariance, state: FilterState, p: BaselineParams, fp: FilterParams,
                  cfg):
  """The wrench command (unit) damping the momentum estimate (covariance: its error's) as it
  will be once the impulses already in the delay line have acted; with modulated thrusters it
  sets the thrust that the wrench filter then reaches."""
  xp = xp_of(momentum, *fp)
  pending = momentum + matvec(xp.asarray(fp.input_map), xp.sum(state.delay, axis=-2))
  wrench = wrench_command(pending[..., :3], pending[..., 3:], p)
  t_min = cfg.actuation.thruster_min_on_time
  if t_min <= 0:
    return wrench
  quantum = t_min / fp.dt
  threshold = pulse_threshold(covariance, p.f_max * t_min)
  thrust = pulse_floor(wrench[..., 0:3], pending[..., 0:3], threshold, quantum)
  return xp.concatenate([invert_filter(thrust, state.unit_wrench[..., 0:3], cfg.action.kappa),
                         wrench[..., 3:6]], axis=-1)


def flight_baseline_step(obs, state: FilterState, p: BaselineParams, fp: FilterParams, cfg):
  """(action (20,), next FilterState) from the decoded observation (SI rates)."""
  xp = xp_of(obs, *p)
  momentum, cov = filter_update(state, measured_momentum(obs, p), obs[..., 9:12], p, fp)
  action = xp.clip(xp.concatenate([posture_command(obs[..., 18:32], obs[..., 32:46], p),
                                   flight_wrench(momentum, cov, state, p, fp, cfg)], axis=-1),
                   -1.0, 1.0)
  # the env's actuator chain on this action: what acts over the coming step
  unit_wrench = control.filter_wrench(action[..., control.N_JOINTS:], state.unit_wrench,
                                      cfg.action.kappa)
  applied, delay = sensing.delay_line(state.delay, actuation.modulated(unit_wrench, cfg))
  return action, FilterState(momentum, cov, unit_wrench, delay, applied)


class FlightBaseline:
  """The NumPy flight baseline: obs (66,) -> action (20,), its filter state held between
  calls; reset() before each episode. initial_state() and step() are the same law as pure
  functions, for one episode or a block (a leading episode axis in obs and the state)."""

  def __init__(self, cfg, mj_model, **gains):
    self.cfg = cfg
    self.params = baseline_params(cfg, mj_model, **gains)
    self.filter = filter_params(cfg, self.params)
    self.state = self.initial_state()

  def initial_state(self) -> FilterState:
    """One episode's state before its first observation: the prior, no command."""
    return filter_init(self.filter, self.cfg)

  def step(self, obs, state: FilterState):
    """(action (..., 20), next FilterState) from encoded observations (..., 66)."""
    obs = decoded_frame(np.asarray(obs, np.float64), self.cfg)
    return flight_baseline_step(obs, state, self.params, self.filter, self.cfg)

  def reset(self):
    """Forgets the episode: the prior, no command."""
    self.state = self.initial_state()

  def __call__(self, obs):
    action, self.state = self.step(obs, self.state)
    return action


def make_flight_baseline_jax(cfg, mj_model, **gains):
  """(init() -> FilterState, step(obs, state) -> (action, state)): the flight baseline for
  the MJX env, jit- and vmap-able (the state batched like the observation)."""
  params = baseline_params(cfg, mj_model, **gains)
  p = as_jax(params)
  fp = FilterParams(*(jp_f32(v) for v in filter_params(cfg, params)))
  init = lambda: filter_init(fp, cfg)
  step = lambda obs, state: flight_baseline_step(decoded_frame(obs, cfg), state, p, fp, cfg)
  return init, step


def jp_f32(v):
  """v as a float32 jax array."""
  from jax import numpy as jp  # pylint: disable=import-outside-toplevel
  return jp.asarray(v, jp.float32)
