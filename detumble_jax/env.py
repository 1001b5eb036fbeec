"""DetumbleEnv: the post-capture detumbling task on MJX, pure reset/step for jit and vmap."""

import copy

from brax.envs.base import Env, State
import jax
from jax import numpy as jp
import mujoco
from mujoco import mjx
from ml_collections import config_dict
import numpy as np

from detumble_jax import actuation, backend, compat
from detumble_jax import config as config_lib
from detumble_jax import control, initial, model as model_lib, observe, rewards, sensing
from detumble_jax.arrays import free_joint_qvel
from detumble_jax.momentum import system_rate_map
from detumble_jax.metrics import RESIDUALS

compat.ensure_device_put_replicated()  # for Brax's ppo.train on jax >= 0.10

METRIC_KEYS = (tuple(f"reward/{t}" for t in rewards.TERMS) + RESIDUALS
               + tuple(f"final/{r}" for r in RESIDUALS)
               + ("collisions", "broadphase_overflow", "unstable", "curriculum_level"))


def frozen(cfg) -> config_dict.FrozenConfigDict:
  """An immutable, validated copy of a config (default_config() when None)."""
  cfg = config_lib.default_config() if cfg is None else copy.deepcopy(cfg)
  config_lib.validate(cfg)
  return config_dict.FrozenConfigDict(cfg)


def penetrating_pairs(geom, dist, world, valid, pair_table, npair: int, nworld: int):
  """(nworld,) number of pairs whose closest valid contact is in penetration (dist < 0 m)."""
  pair = jp.asarray(pair_table)[jp.minimum(geom[:, 0], geom[:, 1]), jp.maximum(geom[:, 0], geom[:, 1])]
  segment = jp.where(valid, world * npair + pair, nworld * npair)  # invalid: out of range, dropped
  closest = jax.ops.segment_min(dist, segment, num_segments=nworld * npair)
  return jp.sum((closest < 0.0).reshape(nworld, npair), axis=1).astype(jp.float32)


def warp_collision_counter(pair_table: np.ndarray, npair: int):
  """n_C of one env from MJX-Warp's contact buffer: f(geom, dist, world, nacon, anchor).

  MJX-Warp keeps one contact buffer for all envs of a vmapped batch (contact__worldid says
  whose each contact is), so one env inside vmap cannot select its own contacts. Under vmap
  the count is one segment reduction over the shared buffer, one count per env; `anchor` is
  any per-env value (the time), through which vmap batches it.
  """
  table = jp.asarray(pair_table)

  @jax.custom_batching.custom_vmap
  def one_world(geom, dist, world, nacon, anchor):
    del world, anchor  # one env: every valid contact is its own
    valid = jp.arange(dist.shape[0]) < nacon[0]
    return penetrating_pairs(geom, dist, jp.zeros_like(geom[:, 0]), valid, table, npair, 1)[0]

  @one_world.def_vmap
  def batch(axis_size, in_batched, geom, dist, world, nacon, anchor):
    del anchor
    if any(in_batched[:4]):
      raise ValueError("MJX-Warp's contact buffer is batch-shared; it has no batch axis")
    valid = jp.arange(dist.shape[0]) < nacon[0]
    return penetrating_pairs(geom, dist, world, valid, table, npair, axis_size), True

  return one_world


class DetumbleEnv(Env):
  """Dual-arm servicer holding a tumbling target; the policy drives the system to rest."""

  def __init__(self, config=None, schedule: initial.Schedule = initial.Schedule()):
    """config: the env config (default_config() when None); schedule: the curriculum's run
    state (initial.schedule of the training budget; unused at a fixed level)."""
    self._cfg = frozen(config)
    self._schedule = initial.Schedule(*schedule)
    self._mj_model = model_lib.load_model(self._cfg)
    self._idx = model_lib.scene_index(self._mj_model)
    self._impl = backend.resolve(self._cfg.solver.impl)
    self._device = backend.device(self._impl)
    self._mjx_model = mjx.put_model(self._mj_model, impl=self._impl, device=self._device)
    data0 = mujoco.MjData(self._mj_model)
    mujoco.mj_resetDataKeyframe(self._mj_model, data0, self._idx.keyframe)
    mujoco.mj_forward(self._mj_model, data0)
    self._data0 = self._initial_mjx_data(data0)
    self._key_qpos = np.array(data0.qpos)
    self._key_ctrl = np.array(data0.ctrl)
    self._nominal_inertia = model_lib.nominal_target_inertia(self._mj_model)
    self._nominal_ipos = np.array(self._mj_model.body_ipos[self._idx.target_body])
    self._base_com = model_lib.base_com(self._mj_model)
    self._system_rate_map = system_rate_map(self._mj_model)
    self._pair_table = model_lib.pair_lookup(self._mj_model)
    self._warp_collisions = warp_collision_counter(self._pair_table, len(self._idx.pair_geoms))
    self._broadphase_groups = model_lib.broadphase_groups(self._mj_model)
    self._subtree_masses = model_lib.subtree_mass_map(self._mj_model, self._idx.target_body)
    # sensors and actuators as flown (config sensing, actuation): off, reset and step are
    # Table I's, key for key
    self._sensing = sensing.active(self._cfg)
    self._actuation = actuation.active(self._cfg)

  def _initial_mjx_data(self, data0: mujoco.MjData) -> mjx.Data:
    """MJX data of the C state data0 for this implementation.

    Warp's data carries its contact and constraint buffers (solver.naconmax contacts shared
    by the batch, solver.njmax rows per env); reset replaces its state fields inside vmap,
    which leaves those shared buffers unbatched.
    """
    if self._impl == "jax":
      return mjx.put_data(self._mj_model, data0, device=self._device)
    s = self._cfg.solver
    data = mjx.make_data(self._mj_model, impl="warp", device=self._device, naconmax=s.naconmax,
                         njmax=s.njmax)
    return data.replace(qpos=jp.asarray(data0.qpos), qvel=jp.asarray(data0.qvel),
                        ctrl=jp.asarray(data0.ctrl))

  # --- Brax Env interface -------------------------------------------------------------
  @property
  def observation_size(self) -> int:
    return observe.OBS_SIZE

  @property
  def action_size(self) -> int:
    return control.N_JOINTS + control.N_WRENCH

  @property
  def backend(self) -> str:
    return "mjx"

  @property
  def config(self) -> config_dict.FrozenConfigDict:
    return self._cfg

  @property
  def schedule(self) -> initial.Schedule:
    """The curriculum's run state that reset and the level metric read."""
    return self._schedule

  @property
  def mj_model(self) -> mujoco.MjModel:
    return self._mj_model

  @property
  def index(self) -> model_lib.SceneIndex:
    return self._idx

  @property
  def data_template(self) -> mjx.Data:
    """One env's MJX data at the capture keyframe (unbatched; its structure is every state's)."""
    return self._data0

  @property
  def impl(self) -> str:
    """The MJX implementation stepping the physics: "jax" or "warp"."""
    return self._impl

  def reset(self, rng: jax.Array) -> State:
    """A fresh episode at the curriculum level of the run's start."""
    start = jp.asarray(self._schedule.start_steps_per_env, jp.int32)
    return self.reset_with_progress(rng, start)

  def reset_with_progress(self, rng: jax.Array, progress: jax.Array) -> State:
    """A fresh episode at the curriculum level of `progress` policy steps into the run."""
    rng, k_draw, k_noise = jax.random.split(rng, 3)
    level = initial.curriculum_level(progress, self._cfg, self._schedule)
    u = jax.random.uniform(k_draw, (initial.N_UNIFORMS,))
    draw = initial.draw_target(u, level, self._nominal_inertia, self._cfg)
    return self.reset_from_draw(rng, draw, progress, level, k_noise)

  def reset_from_draw(self, rng, draw: initial.TargetDraw, progress, level, k_noise) -> State:
    """The state at the capture keyframe with the given target draw."""
    data = self.initial_data(draw)
    kin = self._kinematics(data, draw.com)
    zeros_action = jp.zeros(self.action_size)
    noise = jax.random.normal(k_noise, (6,))
    info = {
        "rng": rng,
        "progress": jp.asarray(progress, jp.int32),
        "t": jp.zeros((), jp.int32),
        "prev_action": zeros_action,
        "unit_wrench": jp.zeros(control.N_WRENCH),
        "base_twist": jp.concatenate([kin.v_base, kin.w_base]),
        "target_mass": jp.asarray(draw.mass, jp.float32),
        "target_inertia": jp.asarray(draw.inertia, jp.float32),
        "target_com": jp.asarray(draw.com, jp.float32),
    }
    if self._sensing or self._actuation:
      rng, k_sensor_episode, k_sensor_step, k_actuator = jax.random.split(rng, 4)
      info["rng"] = rng
    if self._actuation:
      info.update(self._actuator_info(k_actuator))
    if self._sensing:
      meas, info["sensors"] = sensing.first_measurement(
          kin, jax.random.normal(k_sensor_episode, (sensing.N_EPISODE_NORMALS,)),
          jax.random.normal(k_sensor_step, (sensing.N_STEP_NORMALS,)), noise, self._cfg)
      obs = observe.measured_observation(meas, zeros_action, self._cfg)
    else:
      obs = observe.observation(kin, jp.zeros(6), noise, zeros_action, self._cfg)
    metrics = {k: jp.zeros(()) for k in METRIC_KEYS}
    metrics["curriculum_level"] = jp.asarray(level, jp.float32)
    return State(data, observe.sanitize(obs), jp.zeros(()), jp.zeros(()), metrics, info)

  def _actuator_info(self, key) -> dict:
    """state.info of the actuators as flown at reset: the episode's errors, no command yet."""
    unit = jax.random.normal(key, (actuation.N_EPISODE_NORMALS,))
    delay = jp.zeros((self._cfg.actuation.wrench_delay_steps, control.N_WRENCH))
    return {"actuators": actuation.actuator_draw(unit, self._cfg), "wrench_delay": delay}

  def step(self, state: State, action: jax.Array) -> State:
    """One 50 Hz policy step: servo targets and filtered wrench, 4 physics substeps.

    The energy terms of the reward charge the unit wrench that acts over the step: the
    filtered command, or with cfg.actuation on the modulated, delayed one.
    """
    cfg, idx, info = self._cfg, self._idx, state.info
    data = state.pipeline_state
    flight = {}  # the info of the sensors and actuators as flown
    if self._actuation:
      ctrl, unit_wrench, applied, flight["wrench_delay"] = control.flight_actuator_controls(
          data.qpos[idx.arm_qpos], action, info["unit_wrench"], info["wrench_delay"],
          info["actuators"], cfg)
    else:
      ctrl, unit_wrench = control.actuator_controls(
          data.qpos[idx.arm_qpos], action, info["unit_wrench"], cfg)
      applied = unit_wrench
    data = data.replace(ctrl=ctrl)
    sys = self.target_model(info["target_mass"], info["target_inertia"], info["target_com"])
    data = jax.lax.fori_loop(0, cfg.timing.substeps, lambda _, d: mjx.step(sys, d), data)

    kin = self._kinematics(data, info["target_com"])
    a = jp.clip(action, -1.0, 1.0)
    n_collisions = self.count_collisions(data)
    terms = rewards.reward_terms(kin, data.actuator_force[idx.servo_actuators], action,
                                 info["prev_action"], applied, n_collisions, cfg.reward,
                                 jp.asarray(self._system_rate_map, jp.float32))
    bad = observe.implausible(data.qpos, data.qvel, kin, idx, cfg.termination)
    if self._sensing:
      rng, k_noise, k_sensor = jax.random.split(info["rng"], 3)
      noise = jax.random.normal(k_noise, (6,))
      meas, flight["sensors"] = sensing.measure(
          kin, info["sensors"], jax.random.normal(k_sensor, (sensing.N_STEP_NORMALS,)), noise, cfg)
      obs = observe.sanitize(observe.measured_observation(meas, a, cfg))
    else:
      rng, k_noise = jax.random.split(info["rng"])
      noise = jax.random.normal(k_noise, (6,))
      obs = observe.sanitize(observe.observation(kin, info["base_twist"], noise, a, cfg))
    reward = jp.where(bad, 0.0, rewards.total_reward(terms))

    t = info["t"] + 1
    progress = info["progress"] + 1
    info = {**info, "rng": rng, "progress": progress, "t": t, "prev_action": action,
            "unit_wrench": unit_wrench, "base_twist": jp.concatenate([kin.v_base, kin.w_base]),
            **flight}
    # merged, so keys a wrapper added at reset (Brax's eval 'reward') keep the structure
    metrics = {**state.metrics, **self._metrics(terms, kin, n_collisions, bad, t, progress, data)}
    return state.replace(pipeline_state=data, obs=obs, reward=reward,
                         done=bad.astype(jp.float32), metrics=metrics, info=info)

  # --- physics helpers ----------------------------------------------------------------
  def initial_data(self, draw: initial.TargetDraw) -> mjx.Data:
    """MJX data at the keyframe, the target moving with draw.v0, draw.w0 (world, at its CoM)."""
    idx = self._idx
    qpos = jp.asarray(self._key_qpos)
    quat = qpos[idx.target_qpos[3:7]]
    qvel6 = free_joint_qvel(jp.asarray(draw.v0), jp.asarray(draw.w0), quat,
                            jp.asarray(self._nominal_ipos) + draw.com)
    qvel = jp.zeros(self._mj_model.nv).at[idx.target_qvel].set(qvel6)
    return self._data0.replace(
        qpos=qpos, qvel=qvel, ctrl=jp.asarray(self._key_ctrl),
        qacc_warmstart=jp.zeros(self._mj_model.nv), time=jp.zeros(()))

  def target_model(self, mass, inertia, com) -> mjx.Model:
    """The MJX model with this episode's target mass (kg), inertia (kg m^2) and CoM (m).

    body_subtreemass follows the mass: Warp reads it for the subtree CoMs (MJX-JAX
    derives them from body_mass), as C MuJoCo does in the replayer.
    """
    m, t = self._mjx_model, self._idx.target_body
    base, per_kg = self._subtree_masses
    return m.replace(
        body_mass=m.body_mass.at[t].set(mass),
        body_inertia=m.body_inertia.at[t].set(inertia),
        body_ipos=m.body_ipos.at[t].set(jp.asarray(self._nominal_ipos) + com),
        body_subtreemass=jp.asarray(base) + jp.asarray(per_kg) * mass)

  def count_collisions(self, data: mjx.Data) -> jax.Array:
    """n_C: number of counted contact pairs in penetration (distance < 0)."""
    impl = data._impl  # pylint: disable=protected-access
    npair = len(self._idx.pair_geoms)
    if self._impl == "warp":
      return self._warp_collisions(impl.contact__geom, impl.contact__dist,
                                   impl.contact__worldid, impl.nacon, data.time)
    contact = impl.contact
    if contact.dist.shape[0] == 0:
      return jp.zeros(())
    return penetrating_pairs(contact.geom, contact.dist, jp.zeros_like(contact.dist, jp.int32),
                             jp.ones_like(contact.dist, bool), self._pair_table, npair, 1)[0]

  def broadphase_overflow(self, data: mjx.Data) -> jax.Array:
    """Contacts lost to a full buffer: pairs that may touch beyond MJX-JAX's broad phase
    (solver.max_geom_pairs), or on Warp 1 when the batch's contact buffer is full."""
    if self._impl == "warp":
      nacon = data._impl.nacon  # pylint: disable=protected-access
      return (jp.max(nacon) >= self._cfg.solver.naconmax).astype(jp.float32)
    gaps = model_lib.sphere_gaps(data.geom_xpos, self._idx.pair_geoms,
                                 jp.asarray(self._mj_model.geom_rbound), jp)
    return jp.asarray(model_lib.broadphase_overflow(
        gaps, self._broadphase_groups, self._cfg.solver.max_geom_pairs, jp), jp.float32)

  def _kinematics(self, data, target_com):
    """True kinematics of an MJX state."""
    return observe.read_kinematics(data.qpos, data.qvel, self._idx, jp.asarray(self._base_com),
                                   jp.asarray(self._nominal_ipos) + target_com)

  def _metrics(self, terms, kin, n_collisions, bad, t, progress, data):
    """Metrics under the keys fixed at reset (METRIC_KEYS); non-finite values read 0."""
    clean = lambda x: jp.where(jp.isfinite(x), x, 0.0)
    res = {"v_deb": jp.linalg.norm(kin.v_deb), "v_base": jp.linalg.norm(kin.v_base),
           "w_deb": jp.linalg.norm(kin.w_deb), "w_base": jp.linalg.norm(kin.w_base)}
    last = (t >= self._cfg.timing.episode_steps).astype(jp.float32)
    metrics = {f"reward/{k}": clean(v) for k, v in terms.items()}
    metrics.update({k: clean(v) for k, v in res.items()})
    metrics.update({f"final/{k}": clean(v) * last for k, v in res.items()})
    metrics["collisions"] = n_collisions
    metrics["broadphase_overflow"] = self.broadphase_overflow(data)
    metrics["unstable"] = bad.astype(jp.float32)
    metrics["curriculum_level"] = jp.asarray(
        initial.curriculum_level(progress, self._cfg, self._schedule), jp.float32)
    return metrics
