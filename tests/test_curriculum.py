"""Curriculum level over training, and fresh initial states across auto-resets."""

import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax import DetumbleEnv, default_config, initial, model as model_lib, observe
from detumble_jax import wrap_for_training


def schedule_config():
  c = default_config()
  c.curriculum.fixed_level = -1.0
  return c


@pytest.mark.parametrize("fraction, level", [(0.0, 0.0), (0.35, 0.5), (0.70, 1.0), (1.0, 1.0)])
def test_level_at_fractions_of_training(fraction, level):
  cfg, run = schedule_config(), initial.Schedule(total_steps_per_env=1000)
  assert float(initial.curriculum_level(fraction * 1000, cfg, run)) == pytest.approx(level)
  assert float(initial.curriculum_level(jp.asarray(fraction * 1000), cfg, run)) == pytest.approx(level)


def test_schedule_of_a_run_and_of_a_resume():
  """16 envs over 1600 env steps: 100 policy steps each; a resume at 400 env steps starts each
  env 25 steps in. A budget under one step per env still ramps over one step."""
  assert initial.schedule(1600, 16) == initial.Schedule(100, 0)
  assert initial.schedule(1600, 16, done_steps=400) == initial.Schedule(100, 25)
  assert initial.schedule(8, 16) == initial.Schedule(1, 0)


def test_fixed_level_overrides_schedule():
  cfg = default_config()
  cfg.curriculum.fixed_level = 0.25
  assert float(initial.curriculum_level(10**6, cfg)) == 0.25


@pytest.mark.parametrize("xp", [np, jp], ids=["numpy", "jax"])
def test_draw_maps_each_uniform_onto_its_symmetric_range(xp):
  """Uniforms 0, 0.25, 0.5, 0.75 and 0.9 on the axes give -1, -0.5, 0, 0.5 and 0.8 of each
  range (2u - 1), velocities scaled by the level: v0 = 0.5 x 0.01 m/s x those, w0 =
  0.5 x 0.05 rad/s x those; mass 30 kg x (1 + 0.2 x (-0.5)) = 27 kg; each principal inertia
  the nominal one x 27 / 30 x (1 + 0.2 s); the CoM 0.02 m x s."""
  cfg = default_config()
  u = np.array([0.0, 0.25, 0.5,  # v0
                0.75, 0.9, 0.0,  # w0
                0.25,  # mass
                0.5, 0.9, 0.0,  # inertia
                0.75, 0.25, 0.9])  # CoM
  nominal = np.array([0.8, 0.9, 1.1])  # kg m^2
  d = initial.draw_target(xp.asarray(u), 0.5, xp.asarray(nominal), cfg)
  np.testing.assert_allclose(d.v0, 0.5 * 0.01 * np.array([-1.0, -0.5, 0.0]), atol=1e-9)
  np.testing.assert_allclose(d.w0, 0.5 * 0.05 * np.array([0.5, 0.8, -1.0]), rtol=1e-6)
  assert float(d.mass) == pytest.approx(27.0, rel=1e-6)
  np.testing.assert_allclose(d.inertia, nominal * 0.9 * (1 + 0.2 * np.array([0.0, 0.8, -1.0])),
                             rtol=1e-6)
  np.testing.assert_allclose(d.com, 0.02 * np.array([0.5, -0.5, 0.8]), rtol=1e-6)


EPISODE, N_ENVS = 3, 4


@pytest.fixture(scope="module")
def auto_reset():
  """The env and its jitted training wrapper: episodes of 3 steps in 4 slots."""
  env = DetumbleEnv(schedule_config(), initial.Schedule(total_steps_per_env=20))
  wrapped = wrap_for_training(env, episode_length=EPISODE)
  state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), N_ENVS))
  return env, state, jax.jit(wrapped.step)


def drawn_velocities(env, state):
  """(v0, w0) of each slot's target (world, at its CoM), read from the physics state."""
  qpos, qvel = (np.asarray(x, np.float64) for x in (state.pipeline_state.qpos,
                                                    state.pipeline_state.qvel))
  nominal = env.mj_model.body_ipos[env.index.target_body]
  kin = observe.read_kinematics(qpos, qvel, env.index, model_lib.base_com(env.mj_model),
                                nominal + np.asarray(state.info["target_com"], np.float64))
  return kin.v_deb, kin.w_deb


def test_auto_reset_draws_fresh_states_at_the_slots_level(auto_reset):
  """Each new episode of a slot differs from its last, progress carries over, and the target
  speeds drawn at each auto-reset lie within the level of that slot's progress: level x
  v_max, level x w_max per axis (uniform within), the level rising 3/14, 6/14, 9/14, 12/14
  over the four resets (the ramp ends at 0.7 of 20 steps)."""
  episode, n_envs = EPISODE, N_ENVS
  env, state, step = auto_reset
  ini = env.config.initial
  firsts, levels = [], []
  for t in range(4 * episode):
    state = step(state, jp.zeros((n_envs, 20)))
    if (t + 1) % episode == 0:  # the state after an auto-reset is a fresh episode
      firsts.append(drawn_velocities(env, state))
      levels.append(float(initial.curriculum_level(t + 1, env.config, env.schedule)))
  np.testing.assert_array_equal(np.asarray(state.info["progress"]), 4 * episode)
  np.testing.assert_allclose(levels, np.arange(1, 5) * episode / 14.0, rtol=1e-6)
  for (a, _), (b, _) in zip(firsts, firsts[1:]):
    assert np.all(np.abs(a - b).max(axis=1) > 0), "a slot replayed its previous initial state"
  for level, (v0, w0) in zip(levels, firsts):
    # float32 state: 1e-6 of a bound (1e-8 m/s, 5e-8 rad/s) for the free joint's rounding
    v_unit, w_unit = v0 / (level * ini.v_max), w0 / (level * ini.w_max)
    assert np.abs(v_unit).max() <= 1 + 1e-5 and np.abs(w_unit).max() <= 1 + 1e-5, (
        f"level {level:.3f}: drawn beyond the level's range, v0 / (level v_max) up to "
        f"{np.abs(v_unit).max():.3f}, w0 / (level w_max) up to {np.abs(w_unit).max():.3f}")
    # 4 slots x 6 axes uniform in [-1, 1]: these keys give 0.85 to 0.998 at the four resets
    assert np.abs(np.concatenate([v_unit, w_unit], axis=1)).max() > 0.5, level


def test_auto_reset_replaces_only_the_finished_envs(auto_reset):
  """Slots out of phase: the finished ones restart at the keyframe, the others step on."""
  env, state, step = auto_reset
  action = jp.full((N_ENVS, env.action_size), 0.3, jp.float32)  # strong: the step compiled above serves
  def after_steps(steps):
    return state.replace(info={**state.info, "steps": jp.asarray(steps, state.info["steps"].dtype)})
  mixed = step(after_steps([0, EPISODE - 1, 0, EPISODE - 1]), action)  # slots 1, 3 end now
  none = step(after_steps([0, 0, 0, 0]), action)
  np.testing.assert_array_equal(np.asarray(mixed.done), [0, 1, 0, 1])
  np.testing.assert_array_equal(np.asarray(none.done), 0)
  for a, b in ((mixed.pipeline_state.qvel, none.pipeline_state.qvel), (mixed.obs, none.obs),
               (mixed.info["rng"], none.info["rng"])):
    np.testing.assert_array_equal(np.asarray(a)[::2], np.asarray(b)[::2])
  qpos, qvel = np.asarray(mixed.pipeline_state.qpos), np.asarray(mixed.pipeline_state.qvel)
  key = env.mj_model.key_qpos[env.index.keyframe].astype(qpos.dtype)  # the capture keyframe
  arm = np.asarray(env.index.arm_qpos)
  np.testing.assert_array_equal(qpos[1::2], np.broadcast_to(key, qpos[1::2].shape))
  assert not np.any(qpos[::2][:, arm] == key[arm]), "a running slot was reset"
  assert np.all(np.abs(qvel[1::2][:, env.index.target_qvel]).max(axis=1) > 0)
  np.testing.assert_array_equal(np.asarray(mixed.info["t"]), [1, 0, 1, 0])
  np.testing.assert_array_equal(np.asarray(mixed.info["progress"]), 1)
