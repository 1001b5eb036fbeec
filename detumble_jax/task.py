"""The detumbling task's policy step, written once for every physics driver.

A driver (the MJX env, env.py; the C MuJoCo replayer, replay.py; the episode engine,
episodes.py) owns its physics, its random numbers and its records; everything between an
action and the next observation is here, as pure array functions of NumPy or jax.numpy
arrays (arrays.xp_of; no JAX import), for one episode or a block of episodes (leading axes):

  begin     reset: the first observation and the Carry, from the true kinematics
  actuate   action -> MuJoCo controls, the unit wrench acting over the step, the Carry
  (the driver steps its physics cfg.timing.substeps times under the controls)
  settle    the physics' result -> reward terms, reward, the implausible-state verdict,
            the next observation, the Carry

Python `if`s branch on the config alone (Scene's flags): under jit each config is one program.
Random numbers come in as standard normals, one Normals per observation and one
EpisodeNormals per episode; FlightNormals holds an episode's for the replayer.
"""

from typing import NamedTuple

import numpy as np

from detumble_jax import actuation, baseline, control, model as model_lib, observe, rewards
from detumble_jax import sensing
from detumble_jax.arrays import free_joint_qvel, matvec, transpose, xp_of
from detumble_jax.momentum import system_rate_map

ACTION_SIZE = control.N_JOINTS + control.N_WRENCH
N_TARGET_NORMALS = 6  # the target estimate's noise (observe.observation), per observation


class Scene(NamedTuple):
  """What the step reads of the scene and the config: static, NumPy (float64 and int)."""
  idx: model_lib.SceneIndex
  nominal_inertia: np.ndarray  # (3,) kg m^2, the target's principal inertia
  nominal_ipos: np.ndarray  # (3,) m, the target's CoM in its body frame
  base_com: np.ndarray  # (3,) m, the base's CoM in its body frame
  system_rate_map: np.ndarray  # (6, 20) [v_b, w_b, qdot] -> (P / M, I_c^-1 L_c), base frame
  key_qpos: np.ndarray  # (nq,) the capture keyframe
  key_ctrl: np.ndarray  # (nu,) its controls
  sensing: bool  # sensors as flown (sensing.py)
  actuation: bool  # actuators as flown (actuation.py)
  policy_dt: float  # s
  history: int = 1  # observation frames the policy sees (cfg.observation.history)
  # the momentum filter of the policy's observation (cfg.observation.estimator):
  # (baseline.BaselineParams, baseline.FilterParams), or None
  estimator: object = None
  critic: bool = False  # the driver also builds the critic's privileged observation
  noise_curriculum: bool = False  # the sensors' noise scales with the episode's level

  @classmethod
  def from_model(cls, mj_model, cfg, critic=True) -> "Scene":
    """The statics of a loaded scene (model.load_model) under an env config; critic False:
    no privileged observation (a driver that runs the policy alone, as the replayer)."""
    import mujoco  # pylint: disable=import-outside-toplevel
    idx = model_lib.scene_index(mj_model)
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, idx.keyframe)
    mujoco.mj_forward(mj_model, data)
    o = cfg.observation
    return cls(idx=idx, nominal_inertia=model_lib.nominal_target_inertia(mj_model),
               nominal_ipos=np.array(mj_model.body_ipos[idx.target_body]),
               base_com=model_lib.base_com(mj_model), system_rate_map=system_rate_map(mj_model),
               key_qpos=np.array(data.qpos), key_ctrl=np.array(data.ctrl),
               sensing=sensing.active(cfg), actuation=actuation.active(cfg),
               policy_dt=cfg.timing.physics_dt * cfg.timing.substeps,
               history=int(o.history),
               estimator=estimator_params(cfg, mj_model) if o.estimator else None,
               critic=bool(critic and o.privileged_critic),
               noise_curriculum=bool(cfg.curriculum.sensor_noise))


def estimator_params(cfg, mj_model):
  """(baseline.BaselineParams, baseline.FilterParams) of the observation's momentum filter:
  the flight baseline's model of the system's momentum and of cfg's sensors and actuators."""
  params = baseline.baseline_params(cfg, mj_model)
  return params, baseline.filter_params(cfg, params)


# --- sizes -----------------------------------------------------------------------------------
FRAME_SIZE = observe.OBS_SIZE  # one observation (Table I's 66 floats, or as measured)
ESTIMATE_SIZE = 12  # the filter's (v_c, w_c) estimate and their 1-sigma, base frame
# the critic's privileged entries after the policy's observation: the exact frame, the exact
# system rates (v_c, w_c), the target's mass, inertia and CoM (relative), the gyro bias and
# the thrust magnitude factors
PRIVILEGED_SIZE = FRAME_SIZE + 6 + 7 + 3 + 3
POLICY_KEY, CRITIC_KEY = "state", "privileged_state"  # Brax's policy_obs_key, value_obs_key


def observation_size(cfg) -> int:
  """The policy's observation size: history frames, then the estimate (if any)."""
  o = cfg.observation
  return int(o.history) * FRAME_SIZE + (ESTIMATE_SIZE if o.estimator else 0)


def critic_size(cfg) -> int:
  """The critic's privileged observation size: the policy's, then PRIVILEGED_SIZE."""
  return observation_size(cfg) + PRIVILEGED_SIZE


# --- random numbers --------------------------------------------------------------------------
class Normals(NamedTuple):
  """One observation's standard normals."""
  target: object  # (..., 6): the target estimate's noise
  sensors: object = None  # (..., sensing.N_STEP_NORMALS), with the sensors as flown


class EpisodeNormals(NamedTuple):
  """One episode's standard normals of the sensors and actuators as flown."""
  sensors: object = None  # (..., sensing.N_EPISODE_NORMALS): the gyro bias at reset
  actuators: object = None  # (..., actuation.N_EPISODE_NORMALS): thrust errors, misalignments


class FlightNormals(NamedTuple):
  """One episode's standard normals of the sensors and actuators as flown (config sensing,
  actuation), for a replayed episode; they do not act where those groups are off."""
  sensor_episode: np.ndarray  # (sensing.N_EPISODE_NORMALS,): the gyro bias at reset
  sensor_steps: np.ndarray  # (steps + 1, sensing.N_STEP_NORMALS): one row per observation
  actuators: np.ndarray  # (actuation.N_EPISODE_NORMALS,): thrust errors and misalignments


def flight_normals(rng, steps) -> FlightNormals:
  """An episode's FlightNormals drawn from the NumPy generator rng."""
  return FlightNormals(rng.standard_normal(sensing.N_EPISODE_NORMALS),
                       rng.standard_normal((steps + 1, sensing.N_STEP_NORMALS)),
                       rng.standard_normal(actuation.N_EPISODE_NORMALS))


def zero_flight_normals(steps) -> FlightNormals:
  """FlightNormals of zeros: the sensors' and actuators' deterministic parts alone
  (quantization, latency, modulation, delay), no noise and no errors."""
  return FlightNormals(np.zeros(sensing.N_EPISODE_NORMALS),
                       np.zeros((steps + 1, sensing.N_STEP_NORMALS)),
                       np.zeros(actuation.N_EPISODE_NORMALS))


def episode_normals(flight: FlightNormals) -> EpisodeNormals:
  """The EpisodeNormals of an episode's FlightNormals."""
  return EpisodeNormals(flight.sensor_episode, flight.actuators)


def step_normals(noise, flight: FlightNormals, k) -> Normals:
  """Observation k's Normals of an episode: its target noise (noise[..., k, :], noise of
  shape (..., steps + 1, 6)) and its sensors' row of the FlightNormals."""
  return Normals(noise[..., k, :], flight.sensor_steps[..., k, :])


# --- the carried state -----------------------------------------------------------------------
class Carry(NamedTuple):
  """What the step carries from one policy step to the next (None where the config has it not)."""
  prev_action: object  # (..., 20) the policy's last action as it sent it
  unit_wrench: object  # (..., 6) the first-order wrench filter's state, unit range
  base_twist: object  # (..., 6) the true (v_b m/s, w_b rad/s), world, at the last step
  sensors: object = None  # sensing.SensorState, with the sensors as flown
  actuators: object = None  # actuation.ActuatorDraw: the episode's errors, actuators as flown
  wrench_delay: object = None  # (..., delay, 6) the unit wrenches not yet applied, oldest first
  history: object = None  # (..., history - 1, 66) the earlier frames, newest first
  estimate: object = None  # Estimate: the momentum filter's, with cfg.observation.estimator
  noise_scale: object = None  # (...) the episode's sensor noise factor (curriculum.sensor_noise)


class Estimate(NamedTuple):
  """The momentum filter's state (baseline.py): base frame, combined CoM."""
  momentum: object  # (..., 6) [P (N s); L_c (N m s)]
  covariance: object  # (..., 6, 6) its error covariance


def carry_fields(carry: Carry) -> dict:
  """{field: value} of a Carry, without the fields the config has not (None)."""
  return {k: v for k, v in carry._asdict().items() if v is not None}


def carry_of(fields) -> Carry:
  """The Carry of a mapping holding carry_fields' keys (extra keys ignored)."""
  return Carry(**{k: fields.get(k) for k in Carry._fields})


# --- the step ----------------------------------------------------------------------------------
def kinematics(scene: Scene, qpos, qvel, target_com):
  """observe.Kinematics of a state; target_com is the draw's CoM offset (m, target frame)."""
  xp = xp_of(qpos, qvel, target_com)
  return observe.read_kinematics(qpos, qvel, scene.idx, xp.asarray(scene.base_com),
                                 xp.asarray(scene.nominal_ipos) + target_com)


def target_qvel(scene: Scene, qpos, v0, w0, target_com):
  """The target's free-joint qvel (6,) moving with v0 (m/s), w0 (rad/s), world, at its CoM."""
  xp = xp_of(qpos, v0, w0, target_com)
  quat = qpos[..., scene.idx.target_qpos[3:7]]
  return free_joint_qvel(v0, w0, quat, xp.asarray(scene.nominal_ipos) + target_com)


def twist(kin):
  """(..., 6) the true base twist (v_b, w_b), world."""
  xp = xp_of(kin.v_base, kin.w_base)
  return xp.concatenate([kin.v_base, kin.w_base], axis=-1)


def first_measurement(scene: Scene, kin, normals: Normals, episode: EpisodeNormals, cfg):
  """(the reset's observation in SI units, the sensor state): no earlier sample, no action."""
  xp = xp_of(kin.v_base, normals.target)
  lead = kin.v_base.shape[:-1]  # () for one episode, (B,) for a block
  no_action = xp.zeros(lead + (ACTION_SIZE,))
  if not scene.sensing:
    return observe.raw_observation(kin, xp.zeros(lead + (6,)), normals.target, no_action,
                                   cfg), None
  meas, sensors = sensing.first_measurement(kin, episode.sensors, normals.sensors,
                                            normals.target, cfg)
  return observe.raw_measured_observation(meas, no_action), sensors


def next_measurement(scene: Scene, kin, carry: "Carry", normals: Normals, a, cfg):
  """(the observation after a policy step in SI units, the sensor state); a is the action
  clipped to the unit range, as the physics received it."""
  if not scene.sensing:
    return observe.raw_observation(kin, carry.base_twist, normals.target, a, cfg), None
  meas, sensors = sensing.measure(kin, carry.sensors, normals.sensors, normals.target, cfg)
  return observe.raw_measured_observation(meas, a), sensors


def frame(raw, cfg):
  """One observation as the policy reads it: rates encoded (cfg.observation), no NaN."""
  return observe.sanitize(observe.encode_rates(raw, cfg))


def scaled(normals, scale):
  """Normals (or EpisodeNormals' sensor part) times the episode's noise factor (...,)."""
  if scale is None:
    return normals
  times = lambda x: None if x is None else x * scale[..., None]
  if isinstance(normals, EpisodeNormals):
    return normals._replace(sensors=times(normals.sensors))
  return Normals(times(normals.target), times(normals.sensors))


# --- the momentum filter in the observation ----------------------------------------------------
def update_estimate(scene: Scene, estimate: Estimate, raw, applied):
  """The filter's Estimate after the measurement raw (SI, sanitized) of the state that the
  acting unit wrench `applied` led to (baseline.filter_update)."""
  params, fp = scene.estimator
  prior = baseline.FilterState(estimate.momentum, estimate.covariance, None, None, applied)
  z = baseline.measured_momentum(raw, params)
  return Estimate(*baseline.filter_update(prior, z, raw[..., 9:12], params, fp))


def prior_estimate(scene: Scene, lead, xp) -> Estimate:
  """The filter before an episode's first measurement: zero momentum, the wide prior."""
  _, fp = scene.estimator
  return Estimate(xp.zeros(lead + (6,)), xp.zeros(lead + (6, 6)) + xp.asarray(fp.prior_cov))


def estimate_entries(scene: Scene, estimate: Estimate, cfg):
  """(..., 12) the estimate as the policy reads it: (v_c, w_c) = (P / M, I_c^-1 L_c) and their
  1-sigma, base frame, encoded as the rates (observe.encode_rates' scales)."""
  params, _ = scene.estimator
  xp = xp_of(estimate.momentum)
  inv_mass = 1.0 / params.total_mass
  inv_inertia = xp.asarray(np.linalg.inv(np.asarray(params.inertia_c)))
  v_c = estimate.momentum[..., 0:3] * inv_mass
  w_c = matvec(inv_inertia, estimate.momentum[..., 3:6])
  cov_l = estimate.covariance[..., 3:6, 3:6]
  var_v = xp.diagonal(estimate.covariance[..., 0:3, 0:3], axis1=-2, axis2=-1) * inv_mass ** 2
  var_w = xp.diagonal(inv_inertia @ cov_l @ transpose(inv_inertia), axis1=-2, axis2=-1)
  sigma = lambda var: xp.sqrt(xp.maximum(var, 0.0))
  o = cfg.observation
  scale = xp.asarray([o.v_scale] * 3 + [o.w_scale] * 3 + [o.v_scale] * 3 + [o.w_scale] * 3)
  return encoded(xp.concatenate([v_c, w_c, sigma(var_v), sigma(var_w)], axis=-1) / scale, cfg)


def encoded(x, cfg):
  """Rates in units of their scale as the observation encodes them (asinh, or linear)."""
  return x if cfg.observation.rate_encoding == "linear" else xp_of(x).arcsinh(x)


def policy_observation(scene: Scene, now, history, estimate, cfg):
  """The policy's observation: the frame now, the earlier frames (history, newest first),
  then the estimate's entries; with every extra off, the frame itself."""
  if scene.history == 1 and scene.estimator is None:
    return now
  xp = xp_of(now)
  parts = [now]
  if scene.history > 1:
    parts.append(history.reshape(history.shape[:-2] + (-1,)))
  if scene.estimator is not None:
    parts.append(observe.sanitize(estimate_entries(scene, estimate, cfg)))
  return xp.concatenate(parts, axis=-1)


def pushed(history, now):
  """The history (..., k - 1, 66) with the frame now first and the oldest dropped."""
  xp = xp_of(history, now)
  return xp.concatenate([now[..., None, :], history[..., :-1, :]], axis=-2)


def begin(scene: Scene, kin, normals: Normals, episode: EpisodeNormals, cfg, noise_scale=None):
  """(first observation, Carry) at reset: no action yet, the episode's actuator errors drawn.
  noise_scale (...,): the sensors' noise factor of the episode (with curriculum.sensor_noise;
  None is 1)."""
  xp = xp_of(kin.v_base, normals.target)
  lead = kin.v_base.shape[:-1]
  carry = Carry(prev_action=xp.zeros(lead + (ACTION_SIZE,)),
                unit_wrench=xp.zeros(lead + (control.N_WRENCH,)), base_twist=twist(kin))
  if scene.noise_curriculum:
    scale = xp.ones(lead) if noise_scale is None else xp.zeros(lead) + noise_scale
    normals, episode = scaled(normals, scale), scaled(episode, scale)
    carry = carry._replace(noise_scale=scale)
  raw, sensors = first_measurement(scene, kin, normals, episode, cfg)
  now = frame(raw, cfg)
  if scene.actuation:
    carry = carry._replace(
        actuators=actuation.actuator_draw(episode.actuators, cfg),
        wrench_delay=xp.zeros(lead + (cfg.actuation.wrench_delay_steps, control.N_WRENCH)))
  if scene.history > 1:
    carry = carry._replace(history=sensing.filled_delay_line(now, scene.history - 1))
  if scene.estimator is not None:
    no_wrench = xp.zeros(lead + (control.N_WRENCH,))
    carry = carry._replace(estimate=update_estimate(
        scene, prior_estimate(scene, lead, xp), observe.sanitize(raw), no_wrench))
  obs = policy_observation(scene, now, carry.history, carry.estimate, cfg)
  return obs, carry._replace(sensors=sensors)


def actuate(scene: Scene, q_arm, action, carry: Carry, cfg):
  """(MuJoCo ctrl, the unit wrench acting over the step, Carry): the servo targets and the
  filtered wrench, through the thrusters as flown where the config has them. The energy
  terms of the reward charge the acting unit wrench."""
  if not scene.actuation:
    ctrl, unit_wrench = control.actuator_controls(q_arm, action, carry.unit_wrench, cfg)
    return ctrl, unit_wrench, carry._replace(unit_wrench=unit_wrench)
  ctrl, unit_wrench, applied, delay = control.flight_actuator_controls(
      q_arm, action, carry.unit_wrench, carry.wrench_delay, carry.actuators, cfg)
  return ctrl, applied, carry._replace(unit_wrench=unit_wrench, wrench_delay=delay)


class Settled(NamedTuple):
  """A policy step's outcome."""
  obs: object  # the next observation
  reward: object  # the total reward, 0 where bad
  terms: dict  # the reward terms by name (rewards.TERMS)
  bad: object  # implausible (or, as the driver says, a non-finite physics state): terminate
  carry: Carry


def settle(scene: Scene, kin, tau, n_collisions, qpos, qvel, action, applied, carry: Carry,
           normals: Normals, cfg, sim_bad=False) -> Settled:
  """After the physics: the reward terms (tau the servo torques applied, N m; applied the
  acting unit wrench of actuate), the verdict (observe.implausible, or sim_bad: the driver's
  physics failed), the next observation and the Carry. The reward is 0 on a bad step."""
  xp = xp_of(kin.v_base, action)
  terms = rewards.reward_terms(kin, tau, action, carry.prev_action, applied, n_collisions,
                               cfg.reward, scene.system_rate_map)
  bad = observe.implausible(qpos, qvel, kin, scene.idx, cfg.termination) | sim_bad
  raw, sensors = next_measurement(scene, kin, carry, scaled(normals, carry.noise_scale),
                                  xp.clip(action, -1.0, 1.0), cfg)
  now = frame(raw, cfg)
  estimate = carry.estimate
  if scene.estimator is not None:
    estimate = update_estimate(scene, estimate, observe.sanitize(raw), applied)
  obs = policy_observation(scene, now, carry.history, estimate, cfg)
  reward = xp.where(bad, 0.0, rewards.total_reward(terms))
  carry = carry._replace(prev_action=action, base_twist=twist(kin), sensors=sensors,
                         estimate=estimate)
  if scene.history > 1:
    carry = carry._replace(history=pushed(carry.history, now))
  return Settled(obs, reward, terms, bad, carry)


# --- the critic's privileged observation -----------------------------------------------------
def critic_observation(scene: Scene, obs, kin, prev_base_twist, a, carry: Carry, target, cfg):
  """The value network's observation: the policy's obs, then the exact state (PRIVILEGED_SIZE
  entries): Table I's frame without noise (a: the action as the physics took it, unit range;
  prev_base_twist the true twist a step ago, world), the system's exact (v_c, w_c), the
  target's draw (mass, inertia, CoM offset: initial.TargetDraw fields relative to the
  nominal ones and the offset bound), the gyro bias and the thrust magnitude factors."""
  xp = xp_of(kin.v_base, obs)
  lead = kin.v_base.shape[:-1]
  exact = frame(observe.raw_observation(kin, prev_base_twist, xp.zeros(lead + (6,)), a, cfg),
                cfg)
  v_c, w_c = rewards.system_rates(kin, scene.system_rate_map)
  o, ini = cfg.observation, cfg.initial
  rates = encoded(xp.concatenate([v_c / o.v_scale, w_c / o.w_scale], axis=-1), cfg)
  mass, inertia, com = target
  draw = xp.concatenate([
      (mass / cfg.platform.target_mass - 1.0)[..., None],
      inertia / xp.asarray(scene.nominal_inertia) - 1.0,
      com / max(ini.com_offset, 1e-6)], axis=-1)
  bias = carry.sensors.gyro_bias if scene.sensing else xp.zeros(lead + (3,))
  thrust = carry.actuators.thrust_scale - 1.0 if scene.actuation else xp.zeros(lead + (3,))
  privileged = xp.concatenate([exact, rates, draw, encoded(bias / o.w_scale, cfg), thrust],
                              axis=-1)
  return xp.concatenate([obs, observe.sanitize(privileged)], axis=-1)
