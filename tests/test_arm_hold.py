"""The arm-hold probe: what it zeroes, and its bad input."""

import numpy as np

from detumble_jax import config as config_lib, control, episodes, policy as policy_lib
from tools import arm_hold


def test_arms_zeroed_from_the_given_step_and_wrench_kept():
  act = arm_hold.with_arms_zeroed(lambda obs: np.arange(1.0, 21.0), from_step=2)
  before, _, after = act(None), act(None), act(None)
  np.testing.assert_array_equal(before, np.arange(1.0, 21.0))
  np.testing.assert_array_equal(after[:control.N_JOINTS], 0.0)
  np.testing.assert_array_equal(after[control.N_JOINTS:], np.arange(15.0, 21.0))


def arms_only(obs):
  """Arm commands of +-0.3 that flip sign every step (read from the observed previous
  action), no wrench."""
  flip = 1.0 if obs[arm_hold.PREV_ACTION][0] <= 0 else -1.0
  return np.concatenate([np.full(control.N_JOINTS, 0.3 * flip), np.zeros(control.N_WRENCH)])


def test_arm_hold_of_an_arms_only_policy_is_the_zero_policy():
  """Zeroing the arms of a policy that only moves its arms, from the first step, replays the
  zero policy's episode exactly; the arms' motion alone changes the residuals, and no
  internal motion changes the coupled system's angular momentum (no wrench: conserved);
  the return is the sum of its terms."""
  with episodes.Engine(config_lib.default_config()) as engine:
    zero = arm_hold.episode_means(engine, policy_lib.ZeroPolicy, 1, seed=0)
    moving = arm_hold.episode_means(engine, lambda: arms_only, 1, seed=0)
    held = arm_hold.episode_means(engine, lambda: arm_hold.with_arms_zeroed(arms_only, 0), 1,
                                  seed=0)
  assert held == zero
  # measured: v_deb 1.7 % lower, w_deb 43 % higher than the zero policy's
  assert all(abs(moving[k] / zero[k] - 1.0) > 1e-2 for k in ("v_deb", "w_deb")), moving
  for row in (zero, moving):
    terms = sum(v for k, v in row.items() if k.startswith("return/"))
    np.testing.assert_allclose(row["return"], terms, rtol=1e-9)
    assert row["|L0|"] > 0.01
    # measured 5e-6 (zero) and 8e-6 (arms moving) over 15 s: implicitfast's O(dt) error while
    # the soft welds catch the target (test_scene)
    np.testing.assert_allclose(row["|L_final|"], row["|L0|"], rtol=1e-4)
  assert zero["return/arms"] == 0.0 and moving["return/arms"] < 0.0


def test_missing_checkpoint_is_one_line_and_exit_2(tmp_path, capsys):
  assert arm_hold.main(["--checkpoint", str(tmp_path / "none"), "--episodes", "1"]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("arm_hold: error:") and "\n" not in err


def test_existing_out_is_not_overwritten(tmp_path, capsys):
  out = tmp_path / "probe.json"
  out.write_text("kept")
  assert arm_hold.main(["--out", str(out), "--episodes", "1"]) == 2
  assert out.read_text() == "kept"
  assert "exists" in capsys.readouterr().err


def test_arms_zeroed_on_a_block_counts_policy_steps():
  """Wrapping a block policy: one call per step of every episode, the block's arms zeroed."""
  block = lambda obs: np.tile(np.arange(1.0, 21.0), (len(obs), 1))
  block.batched = True
  act = arm_hold.with_arms_zeroed(block, from_step=1)
  assert episodes.is_block_policy(act)
  first, second = act(np.zeros((3, 66))), act(np.zeros((3, 66)))
  rows = np.tile(np.arange(1.0, 21.0), (3, 1))
  np.testing.assert_array_equal(first, rows)
  np.testing.assert_array_equal(second[:, :control.N_JOINTS], 0.0)
  np.testing.assert_array_equal(second[:, control.N_JOINTS:], rows[:, control.N_JOINTS:])


def test_prev_action_loop_settles_where_the_command_repeats_the_previous_one():
  """A policy a = 0.5 a_prev + 0.1 (arms) settles at 0.2; with a_prev = 0 it commands 0.1."""
  def policy(obs):
    return 0.5 * obs[arm_hold.PREV_ACTION] + 0.1
  obs = np.zeros(66)
  obs[arm_hold.PREV_ACTION] = 0.6
  loop = arm_hold.prev_action_loop(policy, obs, iterations=60)
  np.testing.assert_allclose(loop["command"], 0.4)
  np.testing.assert_allclose(loop["command_prev_action_zero"], 0.1)
  np.testing.assert_allclose(loop["loop_end_60"], 0.2, atol=1e-12)
  assert len(loop["observed_prev_action"]) == control.N_JOINTS
