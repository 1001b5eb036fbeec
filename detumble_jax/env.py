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
from detumble_jax import initial, model as model_lib, observe, rewards, sensing, task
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


def reset_normals(rng, k_noise, scene: task.Scene):
  """(rng, task.Normals, task.EpisodeNormals) that reset_from_draw draws from its keys: the
  target noise from k_noise; the sensors' and actuators' normals (as flown) from rng's split."""
  target = jax.random.normal(k_noise, (task.N_TARGET_NORMALS,))
  if not (scene.sensing or scene.actuation):
    return rng, task.Normals(target), task.EpisodeNormals()
  rng, k_episode, k_step, k_actuators = jax.random.split(rng, 4)
  normals, episode = task.Normals(target), task.EpisodeNormals()
  if scene.sensing:
    normals = normals._replace(sensors=jax.random.normal(k_step, (sensing.N_STEP_NORMALS,)))
    episode = episode._replace(
        sensors=jax.random.normal(k_episode, (sensing.N_EPISODE_NORMALS,)))
  if scene.actuation:
    episode = episode._replace(
        actuators=jax.random.normal(k_actuators, (actuation.N_EPISODE_NORMALS,)))
  return rng, normals, episode


def step_normals(rng, scene: task.Scene):
  """(rng, task.Normals) that step draws for the observation after the step."""
  if not scene.sensing:
    rng, k_noise = jax.random.split(rng)
    return rng, task.Normals(jax.random.normal(k_noise, (task.N_TARGET_NORMALS,)))
  rng, k_noise, k_sensor = jax.random.split(rng, 3)
  return rng, task.Normals(jax.random.normal(k_noise, (task.N_TARGET_NORMALS,)),
                           jax.random.normal(k_sensor, (sensing.N_STEP_NORMALS,)))


class ActionError(ValueError):
  """An action that is not the env's (task.ACTION_SIZE entries)."""


class DetumbleEnv(Env):
  """Dual-arm servicer holding a tumbling target; the policy drives the system to rest."""

  def __init__(self, config=None, schedule: initial.Schedule = initial.Schedule()):
    """config: the env config (default_config() when None); schedule: the curriculum's run
    state (initial.schedule of the training budget; unused at a fixed level)."""
    self._cfg = frozen(config)
    self._schedule = initial.Schedule(*schedule)
    self._mj_model = model_lib.load_model(self._cfg)
    self._scene = task.Scene.from_model(self._mj_model, self._cfg)
    self._idx = self._scene.idx
    self._impl = backend.resolve(self._cfg.solver.impl)
    self._device = backend.device(self._impl)
    self._mjx_model = mjx.put_model(self._mj_model, impl=self._impl, device=self._device)
    data0 = mujoco.MjData(self._mj_model)
    mujoco.mj_resetDataKeyframe(self._mj_model, data0, self._idx.keyframe)
    mujoco.mj_forward(self._mj_model, data0)
    self._data0 = self._initial_mjx_data(data0)
    self._pair_table = model_lib.pair_lookup(self._mj_model)
    self._warp_collisions = warp_collision_counter(self._pair_table, len(self._idx.pair_geoms))
    self._broadphase_groups = model_lib.broadphase_groups(self._mj_model)
    self._subtree_masses = model_lib.subtree_mass_map(self._mj_model, self._idx.target_body)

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
  def observation_size(self):
    """The policy's observation size (task.observation_size); with a privileged critic, the
    shapes of the observation dict's entries."""
    if not self._scene.critic:
      return task.observation_size(self._cfg)
    return {task.POLICY_KEY: (task.observation_size(self._cfg),),
            task.CRITIC_KEY: (task.critic_size(self._cfg),)}

  @property
  def action_size(self) -> int:
    return task.ACTION_SIZE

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
  def scene(self) -> task.Scene:
    """The statics the policy step reads (task.Scene)."""
    return self._scene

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
    draw = initial.draw_target(u, level, self._scene.nominal_inertia, self._cfg)
    return self.reset_from_draw(rng, draw, progress, level, k_noise)

  def reset_from_draw(self, rng, draw: initial.TargetDraw, progress, level, k_noise) -> State:
    """The state at the capture keyframe with the given target draw."""
    scene = self._scene
    data = self.initial_data(draw)
    kin = task.kinematics(scene, data.qpos, data.qvel, draw.com)
    rng, normals, episode = reset_normals(rng, k_noise, scene)
    noise_scale = jp.asarray(level, jp.float32) if scene.noise_curriculum else None
    obs, carry = task.begin(scene, kin, normals, episode, self._cfg, noise_scale)
    info = {
        "rng": rng,
        "progress": jp.asarray(progress, jp.int32),
        "t": jp.zeros((), jp.int32),
        **task.carry_fields(carry),
        "target_mass": jp.asarray(draw.mass, jp.float32),
        "target_inertia": jp.asarray(draw.inertia, jp.float32),
        "target_com": jp.asarray(draw.com, jp.float32),
    }
    if scene.critic:  # no step before: no twist, no action
      obs = self._with_critic(obs, kin, jp.zeros(6), jp.zeros(task.ACTION_SIZE), carry, info)
    metrics = {k: jp.zeros(()) for k in METRIC_KEYS}
    metrics["curriculum_level"] = jp.asarray(level, jp.float32)
    return State(data, obs, jp.zeros(()), jp.zeros(()), metrics, info)

  def step(self, state: State, action: jax.Array) -> State:
    """One 50 Hz policy step (task.actuate, 4 physics substeps, task.settle)."""
    cfg, scene, info = self._cfg, self._scene, state.info
    if jp.shape(action) != (task.ACTION_SIZE,):
      raise ActionError(f"action of shape {jp.shape(action)}: the env takes {task.ACTION_SIZE} "
                        f"entries (14 joint deltas, then the 6-D wrench), in [-1, 1]")
    data = state.pipeline_state
    ctrl, applied, carry = task.actuate(scene, data.qpos[scene.idx.arm_qpos], action,
                                        task.carry_of(info), cfg)
    data = data.replace(ctrl=ctrl)
    sys = self.target_model(info["target_mass"], info["target_inertia"], info["target_com"])
    data = jax.lax.fori_loop(0, cfg.timing.substeps, lambda _, d: mjx.step(sys, d), data)

    kin = task.kinematics(scene, data.qpos, data.qvel, info["target_com"])
    n_collisions = self.count_collisions(data)
    rng, normals = step_normals(info["rng"], scene)
    out = task.settle(scene, kin, data.actuator_force[scene.idx.servo_actuators], n_collisions,
                      data.qpos, data.qvel, action, applied, carry, normals, cfg)
    obs = out.obs
    if scene.critic:
      obs = self._with_critic(obs, kin, carry.base_twist, jp.clip(action, -1.0, 1.0),
                              out.carry, info)
    t = info["t"] + 1
    progress = info["progress"] + 1
    info = {**info, "rng": rng, "progress": progress, "t": t, **task.carry_fields(out.carry)}
    # merged, so keys a wrapper added at reset (Brax's eval 'reward') keep the structure
    metrics = {**state.metrics,
               **self._metrics(out.terms, kin, n_collisions, out.bad, t, progress, data)}
    return state.replace(pipeline_state=data, obs=obs, reward=out.reward,
                         done=out.bad.astype(jp.float32), metrics=metrics, info=info)

  def _with_critic(self, obs, kin, prev_base_twist, a, carry, info) -> dict:
    """The observation dict of an asymmetric actor-critic: the policy's and the critic's."""
    target = (info["target_mass"], info["target_inertia"], info["target_com"])
    critic = task.critic_observation(self._scene, obs, kin, prev_base_twist, a, carry, target,
                                     self._cfg)
    return {task.POLICY_KEY: obs, task.CRITIC_KEY: critic}

  # --- physics helpers ----------------------------------------------------------------
  def initial_data(self, draw: initial.TargetDraw) -> mjx.Data:
    """MJX data at the keyframe, the target moving with draw.v0, draw.w0 (world, at its CoM)."""
    scene = self._scene
    qpos = jp.asarray(scene.key_qpos)
    qvel6 = task.target_qvel(scene, qpos, jp.asarray(draw.v0), jp.asarray(draw.w0), draw.com)
    qvel = jp.zeros(self._mj_model.nv).at[scene.idx.target_qvel].set(qvel6)
    return self._data0.replace(
        qpos=qpos, qvel=qvel, ctrl=jp.asarray(scene.key_ctrl),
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
        body_ipos=m.body_ipos.at[t].set(jp.asarray(self._scene.nominal_ipos) + com),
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

  def kinematics(self, data, target_com) -> observe.Kinematics:
    """True kinematics of an MJX state; target_com the episode's CoM offset (m, target frame)."""
    return task.kinematics(self._scene, data.qpos, data.qvel, target_com)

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
