"""The system-rate map: the rigid-body case, and C MuJoCo's own momentum in a replay."""

import numpy as np
import pytest

from detumble_jax import baseline, config as config_lib, model as model_lib, momentum, replay
from detumble_jax.arrays import quat_to_mat
from detumble_jax.policy import ZeroPolicy


@pytest.fixture(scope="module")
def cfg():
  """The default config with the system term on (weights -1, -1)."""
  c = config_lib.default_config()
  c.reward.w_v_sys, c.reward.w_w_sys = -1.0, -1.0
  return c


def test_rigid_motion_gives_the_base_rates_back(cfg):
  """All bodies moving with the base: v_c = v_b + w_b x r_c and the system turns at w_b."""
  m = model_lib.load_model(cfg)
  rate_map = momentum.system_rate_map(m)
  r_c = baseline.baseline_params(cfg, m).r_c
  np.testing.assert_allclose(rate_map[:3, :3], np.eye(3), atol=1e-12)
  np.testing.assert_allclose(rate_map[:3, 3:6], -momentum.skew(r_c), atol=1e-12)
  np.testing.assert_allclose(rate_map[3:, :3], 0.0, atol=1e-12)
  np.testing.assert_allclose(rate_map[3:, 3:6], np.eye(3), atol=1e-9)


def test_system_term_reads_the_conserved_momentum(cfg):
  """Zero wrench, nominal target: after 0.8 s the term is r_fine's roots of P / M, I_c^-1 L.

  P and L are C MuJoCo's (subtree momenta), conserved; the map assumes the capture posture
  and a rigid grasp. Measured: 7e-5 relative at 40 steps (1.7e-2 at 10, while the soft welds
  still catch the target).
  """
  rp = replay.Replayer(cfg)
  draw = rp.nominal(np.array([0.01, -0.006, 0.004]), np.array([0.03, 0.05, -0.04]))
  ep = replay.run_episode(rp, draw, ZeroPolicy(), np.zeros((41, 6)), steps=40)
  rt = quat_to_mat(ep["qpos"][-1][rp.idx.base_qpos[3:7]]).T
  inertia = baseline.baseline_params(cfg, rp.model).inertia_c
  v_c = rt @ ep["p_final"] / float(rp.model.body_subtreemass[0])
  w_c = np.linalg.solve(inertia, rt @ ep["L_final"])
  want = -np.sqrt(np.abs(v_c)).sum() - np.sqrt(np.abs(w_c)).sum()
  assert ep["reward/system"][-1] == pytest.approx(want, rel=1e-3)
