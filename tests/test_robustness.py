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


def test_flight_conditions_change_only_their_sensors_or_actuators():
  """Each flight condition sets its own values and leaves every other config value as it
  was; flight_all is experiments/flight.py's env; the nominal ones replay Table I."""
  from detumble_jax import actuation, sensing  # pylint: disable=import-outside-toplevel
  from detumble_jax.experiments import flight  # pylint: disable=import-outside-toplevel
  cfg = default_config()
  base = cfg.to_dict()
  flat = lambda d: {(g, k): v for g, sub in d.items() if isinstance(sub, dict) for k, v in sub.items()}
  changed = {}
  for c in robustness.FLIGHT_SUITE:
    new = c.env(cfg)
    diff = {key for key, v in flat(new.to_dict()).items() if flat(base)[key] != v}
    assert {g for g, _ in diff} <= {"sensing", "actuation"}, c.name
    changed[c.name] = diff
    assert (sensing.active(new) or actuation.active(new)) == bool(diff), c.name
  assert changed["table_i"] == set()
  assert changed["gyro_tactical"] == {("sensing", "gyro_arw"), ("sensing", "gyro_bias_sigma")}
  assert changed["wrench_delay"] == {("actuation", "wrench_delay_steps")}
  singles = set().union(*(changed[n] for n in changed if not n.startswith("flight_")))
  assert changed["flight_all"] == singles  # all together is every single one at once
  want = flight.config().env.to_dict()
  got = robustness.condition_config(cfg, "flight_all", robustness.FLIGHT_SUITE).to_dict()
  assert got["sensing"] == want["sensing"] and got["actuation"] == want["actuation"]


def test_conditions_are_chosen_by_name_in_suite_order():
  suite = robustness.FLIGHT_SUITE
  names = [c.name for c in robustness.chosen(suite, ["flight_all", "encoders"])]
  assert names == ["encoders", "flight_all"]
  assert robustness.chosen(suite) == suite
  with pytest.raises(ValueError, match="unknown condition 'rates_x2'"):
    robustness.chosen(suite, ["rates_x2"])
  assert eval_lib.main(["--suite", "flight", "--conditions", "moon", "--episodes", "1"]) == 2
  assert eval_lib.main(["--conditions", "encoders"]) == 2


def test_flight_suite_runs_end_to_end(tmp_path):
  """Two flight conditions, every policy (the baseline with its filter under flight_all)."""
  out = tmp_path / "flight"
  argv = ["--suite", "flight", "--conditions", "flight_all", "table_i", "--episodes", "2",
          "--steps", "5", "--workers", "1", "--out", str(out)]
  assert eval_lib.main(argv) == 0
  res = json.loads((out / "robustness.json").read_text())
  assert res["suite"] == "flight" and res["conditions"] == ["table_i", "flight_all"]
  for name in res["conditions"]:
    for kind in robustness.POLICIES:
      assert np.isfinite(res["results"][name][kind]["residuals"]["v_deb"]["mean"])
