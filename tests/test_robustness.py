"""The robustness suite: conditions change what they say, and the suite runs end to end."""

import json

import numpy as np
import pytest

from detumble_jax import default_config, eval as eval_lib, robustness


def test_conditions_change_the_config_as_named():
  cfg = default_config()
  assert robustness.condition_config(cfg, "rates_x3").initial.w_max == pytest.approx(0.15)
  assert robustness.condition_config(cfg, "noise_x3").noise.v_deb == pytest.approx(1.5e-3)
  assert robustness.condition_config(cfg, "kappa_half").action.kappa == pytest.approx(0.1)
  eff = robustness.condition_config(cfg, "thruster_x_50pct").platform.wrench_efficiency
  assert tuple(eff) == (0.5, 1.0, 1.0, 1.0, 1.0, 1.0)
  assert robustness.condition_config(cfg, "nominal").to_dict() == cfg.to_dict()
  with pytest.raises(ValueError):
    robustness.condition_config(cfg, "moon_gravity")


def test_conditions_change_the_target_as_named():
  from detumble_jax import initial  # pylint: disable=import-outside-toplevel
  nominal = np.array([0.8, 0.8, 0.8])
  draw = initial.nominal_draw(np.zeros(3), np.zeros(3), nominal, default_config())
  heavy = robustness.adjust_draw("mass_60kg", draw, np.random.default_rng(0), nominal)
  assert float(heavy.mass) == 60.0
  np.testing.assert_allclose(heavy.inertia, 2 * nominal)
  off = robustness.adjust_draw("com_5cm", draw, np.random.default_rng(0), nominal)
  assert np.linalg.norm(off.com) == pytest.approx(robustness.COM_OFFSET)


def test_suite_runs_end_to_end(tmp_path):
  out = tmp_path / "rob"
  argv = ["--suite", "robustness", "--episodes", "1", "--steps", "5", "--workers", "1",
          "--out", str(out)]
  assert eval_lib.main(argv) == 0
  res = json.loads((out / "robustness.json").read_text())
  assert res["conditions"] == list(robustness.CONDITIONS)
  for name in robustness.CONDITIONS:
    for kind in robustness.POLICIES:
      assert set(res["results"][name][kind]["residuals"]) == set(robustness.RESIDUALS)
  assert (out / "robustness.png").stat().st_size > 10_000
