"""The MJX environment: shapes, jit/vmap, physics against physics, limits, robustness."""

import jax
from jax import numpy as jp
import mujoco
import numpy as np
import pytest

from detumble_jax import config as config_lib, initial, model as model_lib
from detumble_jax.env import METRIC_KEYS

N_ENVS = 8  # the batch test_baseline steps too: one compile of vmap(step) serves both


def draw(env, v0, w0):
  """The nominal target moving with v0, w0 (world, at its CoM)."""
  return initial.nominal_draw(jp.asarray(v0, jp.float32), jp.asarray(w0, jp.float32),
                              env.scene.nominal_inertia, env.config)


def start(env, v0, w0, key=0, com=(0.0, 0.0, 0.0)):
  """A reset state with a chosen target motion (and CoM offset, m, target frame)."""
  k1, k2 = jax.random.split(jax.random.PRNGKey(key))
  d = draw(env, v0, w0)._replace(com=jp.asarray(com, jp.float32))
  return env.reset_from_draw(k1, d, 0, 1.0, k2)


def cpu_data(env, state):
  """C MuJoCo model/data holding the MJX state, with the episode's target inertia."""
  m = env.mj_model.__copy__()
  t = env.index.target_body
  m.body_mass[t] = float(state.info["target_mass"])
  m.body_inertia[t] = np.asarray(state.info["target_inertia"])
  m.body_ipos[t] = m.body_ipos[t] + np.asarray(state.info["target_com"])
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state.pipeline_state.qpos)
  d.qvel[:] = np.asarray(state.pipeline_state.qvel)
  mujoco.mj_forward(m, d)
  mujoco.mj_subtreeVel(m, d)
  return m, d


def linear_momentum(env, state):
  """Total linear momentum of the coupled system (N s, world), in float64."""
  m, d = cpu_data(env, state)
  return d.subtree_linvel[0] * m.body_subtreemass[0]


def test_sizes_and_dtypes(env, vreset, vstep):
  assert env.observation_size == 66 and env.action_size == 20
  s = vreset(jax.random.split(jax.random.PRNGKey(0), N_ENVS))
  assert s.obs.shape == (N_ENVS, 66) and s.obs.dtype == jp.float32
  s2 = vstep(s, jp.zeros((N_ENVS, 20)))
  assert s2.obs.shape == (N_ENVS, 66) and s2.reward.shape == (N_ENVS,)
  assert set(s2.metrics) == set(METRIC_KEYS) == set(s.metrics)
  assert jax.tree.structure(s2) == jax.tree.structure(s)  # the state never changes shape


def test_reset_is_pure_and_keyed(env):
  a = env.reset(jax.random.PRNGKey(3))
  b = env.reset(jax.random.PRNGKey(3))
  c = env.reset(jax.random.PRNGKey(4))
  np.testing.assert_array_equal(a.obs, b.obs)
  assert not np.allclose(a.pipeline_state.qvel, c.pipeline_state.qvel)


def test_initial_state_matches_draw(env):
  s = start(env, [0.01, -0.005, 0.002], [0.05, 0.0, -0.03])
  kin = env.kinematics(s.pipeline_state, s.info["target_com"])
  np.testing.assert_allclose(kin.v_deb, [0.01, -0.005, 0.002], atol=1e-7)
  np.testing.assert_allclose(kin.w_deb, [0.05, 0.0, -0.03], atol=1e-7)
  np.testing.assert_allclose(kin.v_base, 0.0, atol=1e-9)


def test_random_actions_at_three_times_max_velocity_stay_finite(env, vstep):
  cfg = env.config
  keys = jax.random.split(jax.random.PRNGKey(7), N_ENVS)
  signs = jp.asarray([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)],
                     jp.float32)  # every octant
  states = [start(env, 3 * cfg.initial.v_max * s, 3 * cfg.initial.w_max * s, key=i)
            for i, s in enumerate(signs)]
  state = jax.tree.map(lambda *x: jp.stack(x), *states)
  done = np.zeros(N_ENVS)
  for t in range(cfg.timing.episode_steps):
    a = jax.random.uniform(jax.random.fold_in(keys[0], t), (N_ENVS, 20), minval=-1, maxval=1)
    state = vstep(state, a)
    done = np.maximum(done, np.asarray(state.done))
  assert np.all(np.isfinite(np.asarray(state.pipeline_state.qpos)))
  assert np.all(np.isfinite(np.asarray(state.obs)))
  assert not done.any(), "an episode terminated as unstable"


def test_zero_wrench_conserves_linear_momentum(env, step):
  # the CoM offset at the corner of its range: the target must be a general body
  s = start(env, [0.01, 0.01, -0.01], [0.05, -0.05, 0.05], com=(0.02, -0.02, 0.02))
  p0 = linear_momentum(env, s)
  np.testing.assert_allclose(p0, float(s.info["target_mass"]) * np.array([0.01, 0.01, -0.01]),
                             rtol=1e-5)
  rng = np.random.default_rng(0)
  for _ in range(25):  # 0.5 s with random arm motion, no wrench
    a = np.concatenate([rng.uniform(-1, 1, 14), np.zeros(6)]).astype(np.float32)
    s = step(s, a)
  # float32 physics: the internal weld/servo forces cancel to float32 round-off, measured
  # 1.0e-5 of |p0| here (CPU, jax 0.9.2)
  np.testing.assert_allclose(linear_momentum(env, s), p0, atol=5e-5 * np.abs(p0).max())


def test_wrench_changes_momentum_by_the_filtered_clipped_impulse(env, step):
  cfg = env.config
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  command = np.array([3.0, -0.5, 0.25])  # the first axis is beyond the unit range: clipped
  action = np.concatenate([np.zeros(14), command, np.zeros(3)]).astype(np.float32)
  p = [linear_momentum(env, s)]
  rot = [np.eye(3)]
  unit = np.zeros(3)
  expected_unit = []
  dt = cfg.timing.physics_dt * cfg.timing.substeps
  for _ in range(10):
    s = step(s, action)
    unit = cfg.action.kappa * np.clip(command, -1, 1) + (1 - cfg.action.kappa) * unit
    expected_unit.append(unit.copy())
    p.append(linear_momentum(env, s))
    m, d = cpu_data(env, s)
    rot.append(d.xmat[env.index.base_body].reshape(3, 3))
  np.testing.assert_allclose(np.asarray(s.info["unit_wrench"][:3]), expected_unit[-1], rtol=1e-5)
  for k in range(10):
    force_body = cfg.platform.f_max * expected_unit[k]
    # the force acts in the base frame, which turns by < 1e-4 rad within a step here; the
    # mean of the step's end rotations leaves 2.1e-6 of the impulse (measured, float32)
    impulse = 0.5 * (rot[k] + rot[k + 1]) @ force_body * dt
    np.testing.assert_allclose(p[k + 1] - p[k], impulse, atol=1e-5 * np.abs(impulse).max())


def test_wrench_is_clipped_to_f_max_and_tau_max(env, step):
  cfg = env.config
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  action = np.concatenate([np.zeros(14), [5.0, -5.0, 2.0, -3.0, 9.0, 1.5]]).astype(np.float32)
  for _ in range(60):  # the filter converges to the clipped command
    s = step(s, action)
  applied = np.asarray(s.pipeline_state.actuator_force[14:])
  limits = np.array([cfg.platform.f_max] * 3 + [cfg.platform.tau_max] * 3)
  np.testing.assert_allclose(np.abs(applied), limits, rtol=1e-4)
  assert np.all(np.abs(applied) <= limits * (1 + 1e-6))


# The Gen3's torque limits (N m), J1-J4 and J5-J7 of each arm, and its servos' damping
# (N m s/rad, tools/build_scene.py): kv 30 asks 39 N m at 1.3 rad/s, kv 7.5 asks 9 N m at 1.2.
TORQUE_LIMITS = np.tile([39.0] * 4 + [9.0] * 3, 2)
SATURATING_RATE = 8.0  # rad/s on every arm joint, below termination.max_joint_speed (10)


def test_joint_torques_saturate_at_their_limits(env, step):
  """Every arm joint turning at 8 rad/s against its servo, the targets a step ahead: the
  servos ask for 1.9-4.7 times their limits at the step's last substep (J1-J4; C MuJoCo,
  the same state), and read exactly the limit; no servo reads more than its limit, and the
  torque term charges the torques as clipped."""
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  data = s.pipeline_state
  arm = env.index.arm_qvel
  s = s.replace(pipeline_state=data.replace(qvel=data.qvel.at[arm].set(SATURATING_RATE)))
  s2 = step(s, np.concatenate([np.ones(14), np.zeros(6)]).astype(np.float32))
  tau = np.abs(np.asarray(s2.pipeline_state.actuator_force[:14], np.float64))
  shoulders = np.tile(np.arange(7) < 4, 2)  # J1-J4, asked 1.9-4.7 times 39 N m
  np.testing.assert_allclose(tau[shoulders], TORQUE_LIMITS[shoulders], rtol=1e-6)
  assert np.all(tau <= TORQUE_LIMITS * (1 + 1e-6)), tau
  assert np.sum(np.isclose(tau, TORQUE_LIMITS, rtol=1e-6)) >= 12, tau  # 13 of 14 in C MuJoCo
  np.testing.assert_allclose(float(s2.metrics["reward/torque"]),
                             env.config.reward.w_torque * np.sum(tau ** 2), rtol=1e-5)


def test_joint_targets_are_q_plus_scaled_delta(env, step):
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  a = np.linspace(-1.5, 1.5, 20).astype(np.float32)
  q = np.asarray(s.pipeline_state.qpos[env.index.arm_qpos])
  s2 = step(s, a)
  expected = q + np.clip(a[:14], -1, 1) * env.config.action.dq_max
  np.testing.assert_allclose(np.asarray(s2.pipeline_state.ctrl[:14]), expected, atol=1e-6)


def test_action_penalties_take_the_raw_action_the_physics_the_clipped(env, step):
  """Jitter and arm energy on the action as sent (Isaac Lab's convention); the servo targets
  and the observed previous action use it clipped to [-1, 1]."""
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  a = np.linspace(-1.5, 1.5, 20).astype(np.float32)
  rw = env.config.reward
  s2 = step(s, a)  # previous action: zero
  np.testing.assert_allclose(s2.metrics["reward/arms"], rw.w_arms * np.sum(a[:14] ** 2), rtol=1e-5)
  np.testing.assert_allclose(s2.metrics["reward/jitter"], rw.w_jitter * np.sum(a ** 2), rtol=1e-5)
  np.testing.assert_allclose(s2.obs[46:66], np.clip(a, -1.0, 1.0), atol=1e-6)
  s3 = step(s2, jp.zeros(20))  # back to zero: the jitter of the raw step again
  np.testing.assert_allclose(s3.metrics["reward/jitter"], rw.w_jitter * np.sum(a ** 2), rtol=1e-5)


def test_non_finite_state_terminates_with_finite_observation(env, step):
  s = start(env, [0.01, 0.0, 0.0], [0.0, 0.0, 0.0])
  bad = s.pipeline_state.replace(qvel=s.pipeline_state.qvel.at[3].set(jp.nan))
  s2 = step(s.replace(pipeline_state=bad), jp.zeros(20))
  assert float(s2.done) == 1.0 and float(s2.metrics["unstable"]) == 1.0
  assert np.all(np.isfinite(np.asarray(s2.obs))) and np.isfinite(float(s2.reward))
  assert all(np.isfinite(float(v)) for v in s2.metrics.values())


def test_implausibly_fast_state_terminates(env, step):
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  fast = s.pipeline_state.replace(qvel=s.pipeline_state.qvel.at[0].set(5.0))  # base at 5 m/s
  s2 = step(s.replace(pipeline_state=fast), jp.zeros(20))
  assert float(s2.done) == 1.0


def test_collisions_are_counted(env, step):
  """n_C, the pairs in penetration, as C MuJoCo counts them on the same state: none at the
  keyframe; three with the target pushed 10 cm into the base face and 10 cm to the side,
  into the left arm's shoulder and first half-arm (C MuJoCo from that state: those three 6 to
  10 cm deep through the step's four substeps, every other pair clear)."""
  s = start(env, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
  rest = step(s, jp.zeros(20))
  assert float(rest.metrics["collisions"]) == 0.0
  assert model_lib.colliding_pairs_cpu(*cpu_data(env, rest)) == 0
  qpos = s.pipeline_state.qpos
  tx, ty = env.index.target_qpos[0], env.index.target_qpos[1]
  base_face, target_half = 0.5, 0.2  # m: the base is a 1 m cube, the target a 0.4 m cube
  inside = qpos.at[tx].set(base_face + target_half - 0.02)  # 2 cm into the base
  deep = qpos.at[tx].set(base_face + target_half - 0.1).at[ty].set(0.1)
  aside = step(s.replace(pipeline_state=s.pipeline_state.replace(qpos=deep)), jp.zeros(20))
  assert float(aside.metrics["collisions"]) == model_lib.colliding_pairs_cpu(
      *cpu_data(env, aside)) == 3
  assert float(aside.metrics["reward/collision"]) == pytest.approx(
      3 * env.config.reward.w_collision)
  s2 = step(s.replace(pipeline_state=s.pipeline_state.replace(qpos=inside)), jp.zeros(20))
  # 6 capsule-box pairs are within bounding-sphere reach here: k = 8 keeps them, k = 1 not
  m, idx = env.mj_model, env.index
  gaps = model_lib.sphere_gaps(np.asarray(s2.pipeline_state.geom_xpos), idx.pair_geoms, m.geom_rbound)
  groups = model_lib.broadphase_groups(m)
  overflow = lambda k: model_lib.broadphase_overflow(gaps, groups, k)
  assert float(s2.metrics["broadphase_overflow"]) == overflow(env.config.solver.max_geom_pairs)
  assert overflow(config_lib.BROADPHASE_PAIRS) == 0 and overflow(1) > 0


def test_an_action_of_the_wrong_width_names_the_expected_size(env, step):
  """Refused while tracing, before any compile, with the size the env takes."""
  from detumble_jax.env import ActionError  # pylint: disable=import-outside-toplevel
  state = env.reset(jax.random.PRNGKey(0))
  for bad in (jp.zeros(19), jp.zeros(21), jp.zeros((2, 20))):
    with pytest.raises(ActionError, match=r"takes 20 entries"):
      env.step(state, bad)
