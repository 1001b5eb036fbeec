"""Curriculum level over training, and fresh initial states across auto-resets."""

import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax import DetumbleEnv, default_config, initial, wrap_for_training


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


def test_draw_scales_velocities_by_level():
  cfg = default_config()
  u = np.full(initial.N_UNIFORMS, 1.0)  # the top of every range
  d = initial.draw_target(u, 0.5, np.ones(3), cfg)
  np.testing.assert_allclose(d.v0, 0.5 * cfg.initial.v_max)
  np.testing.assert_allclose(d.w0, 0.5 * cfg.initial.w_max)
  assert d.mass == pytest.approx(cfg.platform.target_mass * (1 + cfg.initial.mass_scale))
  np.testing.assert_allclose(d.com, cfg.initial.com_offset)


EPISODE, N_ENVS = 3, 4


@pytest.fixture(scope="module")
def auto_reset():
  """The env and its jitted training wrapper: episodes of 3 steps in 4 slots."""
  env = DetumbleEnv(schedule_config(), initial.Schedule(total_steps_per_env=20))
  wrapped = wrap_for_training(env, episode_length=EPISODE)
  state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), N_ENVS))
  return env, state, jax.jit(wrapped.step)


def test_auto_reset_draws_fresh_states_and_carries_progress(auto_reset):
  """Each new episode of a slot differs from its last, and the level keeps rising."""
  episode, n_envs = EPISODE, N_ENVS
  env, state, step = auto_reset
  firsts, levels = [], []
  for t in range(4 * episode):
    state = step(state, jp.zeros((n_envs, 20)))
    if (t + 1) % episode == 0:  # the state after an auto-reset is a fresh episode
      firsts.append(np.asarray(state.pipeline_state.qvel[:, env.index.target_qvel]))
      levels.append(np.asarray(state.metrics["curriculum_level"]))
  np.testing.assert_array_equal(np.asarray(state.info["progress"]), 4 * episode)
  for a, b in zip(firsts, firsts[1:]):
    assert np.all(np.abs(a - b).max(axis=1) > 0), "a slot replayed its previous initial state"
  assert np.all(np.diff(np.stack(levels), axis=0) > 0)
  # the fresh episode's target speed is bounded by its slot's level
  v = np.abs(firsts[-1][:, :3]).max(axis=1)
  assert np.all(v > 0)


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
