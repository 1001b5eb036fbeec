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

from detumble_jax import actuation, control, model as model_lib, observe, rewards, sensing
from detumble_jax.arrays import free_joint_qvel, xp_of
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

  @classmethod
  def from_model(cls, mj_model, cfg) -> "Scene":
    """The statics of a loaded scene (model.load_model) under an env config."""
    import mujoco  # pylint: disable=import-outside-toplevel
    idx = model_lib.scene_index(mj_model)
    data = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, data, idx.keyframe)
    mujoco.mj_forward(mj_model, data)
    return cls(idx=idx, nominal_inertia=model_lib.nominal_target_inertia(mj_model),
               nominal_ipos=np.array(mj_model.body_ipos[idx.target_body]),
               base_com=model_lib.base_com(mj_model), system_rate_map=system_rate_map(mj_model),
               key_qpos=np.array(data.qpos), key_ctrl=np.array(data.ctrl),
               sensing=sensing.active(cfg), actuation=actuation.active(cfg),
               policy_dt=cfg.timing.physics_dt * cfg.timing.substeps)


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


def first_observation(scene: Scene, kin, normals: Normals, episode: EpisodeNormals, cfg):
  """(the reset's observation, the sensor state): no earlier sample, no action yet."""
  xp = xp_of(kin.v_base, normals.target)
  lead = kin.v_base.shape[:-1]  # () for one episode, (B,) for a block
  no_action = xp.zeros(lead + (ACTION_SIZE,))
  if not scene.sensing:
    obs = observe.observation(kin, xp.zeros(lead + (6,)), normals.target, no_action, cfg)
    return observe.sanitize(obs), None
  meas, sensors = sensing.first_measurement(kin, episode.sensors, normals.sensors,
                                            normals.target, cfg)
  return observe.sanitize(observe.measured_observation(meas, no_action, cfg)), sensors


def next_observation(scene: Scene, kin, carry: "Carry", normals: Normals, a, cfg):
  """(the observation after a policy step, the sensor state); a is the action clipped to the
  unit range, as the physics received it."""
  if not scene.sensing:
    obs = observe.observation(kin, carry.base_twist, normals.target, a, cfg)
    return observe.sanitize(obs), None
  meas, sensors = sensing.measure(kin, carry.sensors, normals.sensors, normals.target, cfg)
  return observe.sanitize(observe.measured_observation(meas, a, cfg)), sensors


def begin(scene: Scene, kin, normals: Normals, episode: EpisodeNormals, cfg):
  """(first observation, Carry) at reset: no action yet, the episode's actuator errors drawn."""
  xp = xp_of(kin.v_base, normals.target)
  lead = kin.v_base.shape[:-1]
  obs, sensors = first_observation(scene, kin, normals, episode, cfg)
  actuators = delay = None
  if scene.actuation:
    actuators = actuation.actuator_draw(episode.actuators, cfg)
    delay = xp.zeros(lead + (cfg.actuation.wrench_delay_steps, control.N_WRENCH))
  carry = Carry(prev_action=xp.zeros(lead + (ACTION_SIZE,)),
                unit_wrench=xp.zeros(lead + (control.N_WRENCH,)), base_twist=twist(kin),
                sensors=sensors, actuators=actuators, wrench_delay=delay)
  return obs, carry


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
  obs, sensors = next_observation(scene, kin, carry, normals, xp.clip(action, -1.0, 1.0), cfg)
  reward = xp.where(bad, 0.0, rewards.total_reward(terms))
  carry = carry._replace(prev_action=action, base_twist=twist(kin), sensors=sensors)
  return Settled(obs, reward, terms, bad, carry)
