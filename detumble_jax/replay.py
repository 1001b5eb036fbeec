"""The MJX env's episode on C MuJoCo (NumPy only, no JAX): 200 Hz physics, 50 Hz policy.

run_episode plays one episode in one MjData: the reference that the episode engine
(episodes.py, which steps blocks of episodes together) is tested against.

One policy step is DetumbleEnv.step: actuator_controls, substeps mj_step, read_kinematics,
reward_terms, the unstable check and observation, all the same array functions; with the
config's sensing and actuation as flown, sensing.measure and control.flight_actuator_controls
as in the env, their random numbers from the episode's FlightNormals. The state
starts as DetumbleEnv.reset_from_draw: the capture keyframe, the target moving with the
draw's v0, w0 (world, at its CoM) and carrying the draw's mass, inertia and CoM.

Arrays of an episode (T = steps): states at t_0 .. t_T have T+1 rows, per-step quantities
(what acted during [t_k, t_k+1) and what the step returned) T rows. Rows after an unstable
stop are NaN.
"""

import contextlib
import types
from typing import NamedTuple

import mujoco
import numpy as np

from detumble_jax import actuation, control, initial, model as model_lib, observe, rewards, sensing
from detumble_jax.arrays import free_joint_qvel
from detumble_jax.momentum import system_rate_map

# MuJoCo resets the data (and warns) on a non-finite or huge qpos/qvel/qacc or ctrl;
# any of these in an episode marks it unstable, as a NaN state would in MJX.
BAD_STATE_WARNINGS = tuple(int(w) for w in (
    mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADCTRL))


def _namespace(d):
  return types.SimpleNamespace(**{k: _namespace(v) if isinstance(v, dict) else v
                                  for k, v in d.items()})


def plain(cfg):
  """An env config (ConfigDict or dict) as nested namespaces: fast reads in the step loop."""
  if isinstance(cfg, types.SimpleNamespace):
    return cfg
  return _namespace(cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg))


def subtree_masses(body_mass, parent):
  """Each body's subtree mass (kg), MuJoCo's body_subtreemass (parents precede children)."""
  total = np.array(body_mass, dtype=np.float64)
  for i in range(len(total) - 1, 0, -1):
    total[parent[i]] += total[i]
  return total


def _ignore(_message):
  pass


@contextlib.contextmanager
def quiet_warnings():
  """No MuJoCo warning printout or MUJOCO_LOG.TXT; d.warning still counts them."""
  old = mujoco.get_mju_user_warning()
  mujoco.set_mju_user_warning(_ignore)
  try:
    yield
  finally:
    mujoco.set_mju_user_warning(old)


class FlightNormals(NamedTuple):
  """One episode's standard normals of the sensors and actuators as flown (config sensing,
  actuation); they do not act where those groups are off."""
  sensor_episode: np.ndarray  # (sensing.N_EPISODE_NORMALS,): the gyro bias at reset
  sensor_steps: np.ndarray  # (steps + 1, sensing.N_STEP_NORMALS): one row per observation
  actuators: np.ndarray  # (actuation.N_EPISODE_NORMALS,): thrust errors and misalignments


def flight_normals(rng, steps) -> FlightNormals:
  """An episode's FlightNormals drawn from the generator rng."""
  return FlightNormals(rng.standard_normal(sensing.N_EPISODE_NORMALS),
                       rng.standard_normal((steps + 1, sensing.N_STEP_NORMALS)),
                       rng.standard_normal(actuation.N_EPISODE_NORMALS))


def zero_flight_normals(steps) -> FlightNormals:
  """FlightNormals of zeros: the sensors' and actuators' deterministic parts alone
  (quantization, latency, modulation, delay), no noise and no errors."""
  return FlightNormals(np.zeros(sensing.N_EPISODE_NORMALS),
                       np.zeros((steps + 1, sensing.N_STEP_NORMALS)),
                       np.zeros(actuation.N_EPISODE_NORMALS))


class Replayer:
  """The scene in C MuJoCo (one MjModel and MjData) and the static data the loop reads."""

  def __init__(self, cfg):
    self.cfg = plain(cfg)
    self.sensing = sensing.active(self.cfg)  # sensors as flown (sensing.py)
    self.actuation = actuation.active(self.cfg)  # actuators as flown (actuation.py)
    self.model = model_lib.load_model(self.cfg)
    self.data = mujoco.MjData(self.model)
    self.idx = model_lib.scene_index(self.model)
    self.nominal_inertia = model_lib.nominal_target_inertia(self.model)
    self.nominal_ipos = np.array(self.model.body_ipos[self.idx.target_body])
    self.base_com = model_lib.base_com(self.model)
    self.system_rate_map = system_rate_map(self.model)
    self.policy_dt = self.cfg.timing.physics_dt * self.cfg.timing.substeps

  def draw(self, u, level=1.0):
    """initial.draw_target of 13 uniforms at a curriculum level."""
    return initial.draw_target(np.asarray(u, np.float64), level, self.nominal_inertia, self.cfg)

  def nominal(self, v0, w0):
    """initial.nominal_draw: the scene's target with the given initial velocities."""
    return initial.nominal_draw(np.asarray(v0, np.float64), np.asarray(w0, np.float64),
                                self.nominal_inertia, self.cfg)

  def kinematics(self, target_com):
    """observe.read_kinematics of the current C MuJoCo state."""
    d = self.data
    return observe.read_kinematics(d.qpos, d.qvel, self.idx, self.base_com,
                                   self.nominal_ipos + target_com)


# The model fields set_target writes.
TARGET_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_subtreemass")


def set_target(m, idx, nominal_ipos, draw):
  """Writes the draw's target mass, inertia and CoM into the model m, as DetumbleEnv.target_model.

  body_subtreemass follows the mass (MJX derives it from body_mass, C MuJoCo reads it for
  the subtree CoM), body_invweight0 stays, as in MJX.
  """
  t = idx.target_body
  m.body_mass[t] = draw.mass
  m.body_inertia[t] = draw.inertia
  m.body_ipos[t] = nominal_ipos + draw.com
  m.body_subtreemass[:] = subtree_masses(m.body_mass, m.body_parentid)


@contextlib.contextmanager
def target_params(rp, draw):
  """The model carries the draw's target mass, inertia and CoM (set_target); restored on exit."""
  m = rp.model
  saved = {name: np.array(getattr(m, name)) for name in TARGET_FIELDS}
  try:
    set_target(m, rp.idx, rp.nominal_ipos, draw)
    yield
  finally:
    for name, values in saved.items():
      getattr(m, name)[:] = values


def initial_data(m, d, idx, nominal_ipos, draw):
  """DetumbleEnv.initial_data in C data d: keyframe, target qvel from the draw, t = 0."""
  mujoco.mj_resetDataKeyframe(m, d, idx.keyframe)
  d.qvel[:] = 0.0
  d.time = 0.0
  quat = np.array(d.qpos[idx.target_qpos[3:7]])
  d.qvel[idx.target_qvel] = free_joint_qvel(
      np.asarray(draw.v0, np.float64), np.asarray(draw.w0, np.float64), quat,
      nominal_ipos + np.asarray(draw.com, np.float64))
  mujoco.mj_forward(m, d)


def initial_state(rp, draw):
  """initial_data in the replayer's own data."""
  initial_data(rp.model, rp.data, rp.idx, rp.nominal_ipos, draw)


def momentum(m, d):
  """Total linear momentum (kg m/s) and angular momentum about the system CoM (kg m^2/s)."""
  mujoco.mj_forward(m, d)
  mujoco.mj_subtreeVel(m, d)
  return d.subtree_linvel[0] * m.body_subtreemass[0], np.array(d.subtree_angmom[0])


def _bad_state(warnings):
  """True once MuJoCo has met (and reset) a non-finite state in this episode."""
  return any(w.number for w in warnings)


def _index(ix):
  """A contiguous index array as a slice (a view, no fancy-indexing copy)."""
  ix = np.asarray(ix)
  if len(ix) and np.array_equal(ix, np.arange(ix[0], ix[0] + len(ix))):
    return slice(int(ix[0]), int(ix[0]) + len(ix))
  return ix


def _substeps(m, d, n, arm_qvel, servo, dt):
  """n physics steps; returns the arm work sum_j |tau_j qdot_j| dt over them (J)."""
  work = 0.0
  for _ in range(n):
    qdot = np.abs(d.qvel[arm_qvel])  # a copy: the pre-step joint rates
    mujoco.mj_step(m, d)
    # actuator_force is computed from the same pre-step state as qdot
    work += np.abs(d.actuator_force[servo]) @ qdot
  return float(work) * dt


def records(steps, nq, nv):
  """NaN-filled arrays of one episode."""
  nan = lambda *shape: np.full(shape, np.nan)
  rec = {k: nan(steps + 1, 3) for k in ("v_deb", "w_deb", "v_base", "w_base")}
  rec.update(qpos=nan(steps + 1, nq), qvel=nan(steps + 1, nv),
             joint_velocity=nan(steps + 1, control.N_JOINTS),
             obs=nan(steps + 1, observe.OBS_SIZE),
             action=nan(steps, control.N_JOINTS + control.N_WRENCH),
             wrench=nan(steps, control.N_WRENCH), joint_torque=nan(steps, control.N_JOINTS),
             arm_work=nan(steps), reward=nan(steps), collisions=nan(steps),
             reward_terms=nan(steps, len(rewards.TERMS)), unstable=np.zeros(steps, bool))
  return rec


def _store_state(rec, k, d, kin, obs):
  """Row k of the state arrays."""
  rec["v_deb"][k], rec["w_deb"][k] = kin.v_deb, kin.w_deb
  rec["v_base"][k], rec["w_base"][k] = kin.v_base, kin.w_base
  rec["qpos"][k], rec["qvel"][k] = d.qpos, d.qvel
  rec["joint_velocity"][k] = kin.qdot
  rec["obs"][k] = obs


def _store_step(rec, k, action, ctrl, tau, work, terms, reward, n_col):
  """Row k of the per-step arrays."""
  rec["action"][k], rec["wrench"][k] = action, ctrl[control.N_JOINTS:]
  rec["joint_torque"][k], rec["arm_work"][k] = tau, work
  rec["reward"][k], rec["collisions"][k] = reward, n_col
  rec["reward_terms"][k] = [terms[name] for name in rewards.TERMS]


def first_observation(rp, kin, noise0, sensor_episode, sensor_step0):
  """The reset's observation and the sensor state (None with Table I's exact sensors); the
  arguments after kin are the reset's normals (FlightNormals' for the sensors)."""
  cfg = rp.cfg
  zeros = np.zeros(np.shape(noise0)[:-1] + (control.N_JOINTS + control.N_WRENCH,))
  if not rp.sensing:
    obs = observe.observation(kin, np.zeros_like(noise0), noise0, zeros, cfg)
    return observe.sanitize(obs), None
  meas, sensors = sensing.first_measurement(kin, sensor_episode, sensor_step0, noise0, cfg)
  return observe.sanitize(observe.measured_observation(meas, zeros, cfg)), sensors


def next_observation(rp, kin, base_twist, sensors, noise_k, step_normals, a):
  """The observation after a policy step and the new sensor state: DetumbleEnv.step's."""
  cfg = rp.cfg
  if sensors is None:
    return observe.sanitize(observe.observation(kin, base_twist, noise_k, a, cfg)), None
  meas, sensors = sensing.measure(kin, sensors, step_normals, noise_k, cfg)
  return observe.sanitize(observe.measured_observation(meas, a, cfg)), sensors


def first_actuators(rp, actuator_normals):
  """(the episode's actuation.ActuatorDraw, its empty delay line) from its FlightNormals'
  actuator normals, or None with the continuous, exact, immediate wrench."""
  if not rp.actuation:
    return None
  lead = np.shape(actuator_normals)[:-1]  # () for one episode, (B,) for a block
  delay = np.zeros(lead + (rp.cfg.actuation.wrench_delay_steps, control.N_WRENCH))
  return actuation.actuator_draw(actuator_normals, rp.cfg), delay


def controls(rp, q, action, unit_wrench, actuators):
  """(ctrl, new unit wrench, the unit wrench acting over the step, new actuator state):
  DetumbleEnv.step's controls."""
  if actuators is None:
    ctrl, unit_wrench = control.actuator_controls(q, action, unit_wrench, rp.cfg)
    return ctrl, unit_wrench, unit_wrench, None
  draw, delay = actuators
  ctrl, unit_wrench, applied, delay = control.flight_actuator_controls(
      q, action, unit_wrench, delay, draw, rp.cfg)
  return ctrl, unit_wrench, applied, (draw, delay)


def _loop(rp, draw, policy, noise, flight, steps, rec):
  """The policy steps of DetumbleEnv.step; returns the number done."""
  cfg, m, d, idx = rp.cfg, rp.model, rp.data, rp.idx
  com = np.asarray(draw.com, np.float64)
  dt, n_sub = cfg.timing.physics_dt, cfg.timing.substeps
  arm_qpos, arm_qvel, servo = (_index(i) for i in (idx.arm_qpos, idx.arm_qvel, idx.servo_actuators))
  warnings = [d.warning[w] for w in BAD_STATE_WARNINGS]  # live views of the counters
  kin = rp.kinematics(com)
  prev_action = np.zeros(control.N_JOINTS + control.N_WRENCH)
  unit_wrench = np.zeros(control.N_WRENCH)
  base_twist = np.concatenate([kin.v_base, kin.w_base])
  obs, sensors = first_observation(rp, kin, noise[0], flight.sensor_episode,
                                   flight.sensor_steps[0])
  actuators = first_actuators(rp, flight.actuators)
  _store_state(rec, 0, d, kin, obs)
  for k in range(steps):
    action = np.asarray(policy(obs), np.float64)
    ctrl, unit_wrench, applied, actuators = controls(rp, d.qpos[arm_qpos], action, unit_wrench,
                                                     actuators)
    d.ctrl[:] = ctrl
    work = _substeps(m, d, n_sub, arm_qvel, servo, dt)
    sim_bad = _bad_state(warnings)
    kin = rp.kinematics(com)
    a = np.clip(action, -1.0, 1.0)
    n_col = model_lib.colliding_pairs_cpu(m, d)
    tau = np.array(d.actuator_force[servo])
    terms = rewards.reward_terms(kin, tau, action, prev_action, applied, n_col, cfg.reward,
                                 rp.system_rate_map)
    bad = sim_bad or bool(observe.implausible(d.qpos, d.qvel, kin, idx, cfg.termination))
    obs, sensors = next_observation(rp, kin, base_twist, sensors, noise[k + 1],
                                    flight.sensor_steps[k + 1], a)
    reward = 0.0 if bad else float(rewards.total_reward(terms))
    _store_step(rec, k, action, ctrl, tau, work, terms, reward, n_col)
    if not sim_bad:
      _store_state(rec, k + 1, d, kin, obs)
    if bad:
      rec["unstable"][k] = True
      return k + 1
    prev_action, base_twist = action, np.concatenate([kin.v_base, kin.w_base])
  return steps


def is_stateful(policy) -> bool:
  """Whether policy carries an episode's state (baseline.FlightBaseline: reset() before each
  episode)."""
  return callable(getattr(policy, "reset", None))


def run_episode(rp, draw, policy, noise, steps=None, flight=None):
  """One episode from a TargetDraw; noise is (steps+1, 6) standard normals, one per observation
  (the target estimate's), flight the FlightNormals of the sensors and actuators as flown
  (None: zero_flight_normals).

  policy maps the 66-float observation to 20 actions. Returns the arrays described in the
  module docstring plus time (s), steps done, the draw, and the coupled system's momentum
  at the start and the end (p0, L0, p_final, L_final, v_com_final; NaN when unstable).
  """
  steps = rp.cfg.timing.episode_steps if steps is None else int(steps)
  noise = np.asarray(noise, np.float64)
  if noise.shape != (steps + 1, 6):
    raise ValueError(f"noise has shape {noise.shape}, expected {(steps + 1, 6)}")
  flight = zero_flight_normals(steps) if flight is None else flight
  if is_stateful(policy):  # a fresh episode
    policy.reset()
  m, d = rp.model, rp.data
  rec = records(steps, m.nq, m.nv)
  with quiet_warnings(), target_params(rp, draw):
    initial_state(rp, draw)
    p0, l0 = momentum(m, d)
    mass_total = float(m.body_subtreemass[0])
    done = _loop(rp, draw, policy, noise, flight, steps, rec)
    stable = not rec["unstable"].any()
    p1, l1 = momentum(m, d) if stable else (np.full(3, np.nan), np.full(3, np.nan))
  rec.update({f"reward/{t}": rec["reward_terms"][:, i] for i, t in enumerate(rewards.TERMS)})
  rec.update(
      time=np.arange(steps + 1) * rp.policy_dt, steps=done, mass_total=mass_total,
      p0=p0, L0=l0, p_final=p1, L_final=l1, v_com_final=p1 / mass_total,
      v0=np.asarray(draw.v0, np.float64), w0=np.asarray(draw.w0, np.float64),
      target_mass=float(draw.mass), target_inertia=np.asarray(draw.inertia, np.float64),
      target_com=np.asarray(draw.com, np.float64))
  return rec


def open_loop(actions):
  """A policy that plays a fixed (T, 20) action sequence, ignoring the observation."""
  it = iter(np.asarray(actions, np.float64))
  return lambda obs: next(it)
