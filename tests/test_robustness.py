"""The robustness suite: conditions change what they say, and the suite runs end to end."""

import json

import numpy as np
import pytest

from detumble_jax import default_config, episodes, eval as eval_lib, observe, robustness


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


STEPS = 10  # policy steps, 0.2 s
COMMAND = np.array([1.0, 0.5, -0.5, 0.0, 0.0, 0.0])  # unit thrust, no wheel torque


def condition_episode(name):
  """Episode 0 of the protocol (seed 0) under the condition, on the engine, with a constant
  thrust command and the arms holding: (its records, the env config it ran)."""
  c = robustness.condition(name)
  cfg = c.env(default_config())
  action = np.concatenate([np.zeros(14), COMMAND])
  with episodes.Engine(cfg) as engine:
    draw, noise, flight = episodes.episode_inputs(engine.rp, 0, 0, STEPS, condition=c)
    return episodes.one(engine, draw, noise, lambda obs: action, flight=flight), cfg


def thrust_impulse(cfg):
  """Sum over the steps of the filtered thrust (N s, base frame): F_k = (1 - (1 - kappa)^k)
  f_max e cmd after k steps of a constant command, each held for one policy step."""
  k = np.arange(1, STEPS + 1)[:, None]
  ramp = 1.0 - (1.0 - cfg.action.kappa) ** k
  eff = np.asarray(cfg.platform.wrench_efficiency[:3])
  dt = cfg.timing.physics_dt * cfg.timing.substeps
  return np.sum(ramp * cfg.platform.f_max * eff * COMMAND[:3], axis=0) * dt


def test_each_condition_changes_the_physics_as_named():
  """Each condition's episode against the nominal one on the same draw, by the physics:
  the initial speeds and C MuJoCo's momenta scale with the rate bounds and the target mass,
  the system's momentum changes by the thrust impulse that the wrench filter and the x
  thruster's efficiency give (measured within 2.6e-4 of it: the base turns a little in
  0.2 s, and the impulse is summed in the base frame), the target estimate's noise scales,
  and a target with its CoM 5 cm off starts with its CoM at v0 and takes the same impulse."""
  nominal, cfg = condition_episode("nominal")
  eps = {name: condition_episode(name) for name in robustness.CONDITIONS if name != "nominal"}
  for name, k in (("rates_x2", 2.0), ("rates_x3", 3.0)):
    ep, _ = eps[name]
    np.testing.assert_allclose(ep["v0"], k * nominal["v0"], rtol=1e-12)
    np.testing.assert_allclose(ep["w0"], k * nominal["w0"], rtol=1e-12)
    np.testing.assert_allclose(ep["p0"], k * nominal["p0"], rtol=1e-9)  # p0 = m v0
    np.testing.assert_allclose(ep["L0"], k * nominal["L0"], rtol=1e-9)  # linear in the rates
  for name, mass in (("mass_15kg", 15.0), ("mass_60kg", 60.0)):
    ep, _ = eps[name]
    np.testing.assert_allclose(ep["p0"], mass * ep["v0"], rtol=1e-9)  # the base at rest
    assert ep["mass_total"] == pytest.approx(nominal["mass_total"] - nominal["target_mass"] + mass)
  for name, ep_cfg in [("nominal", cfg)] + [(n, eps[n][1]) for n in ("kappa_half",
                                                                      "thruster_x_50pct")]:
    ep = nominal if name == "nominal" else eps[name][0]
    np.testing.assert_allclose(ep["p_final"] - ep["p0"], thrust_impulse(ep_cfg),
                               atol=2e-3 * np.abs(thrust_impulse(ep_cfg)).max(), err_msg=name)
  assert eps["kappa_half"][1].action.kappa == pytest.approx(0.1)
  # the target estimate, obs[0:6] decoded, minus the truth (the base frame is the world's at
  # t = 0): the same normals times 3
  noisy = lambda ep, c: observe.decode_rates(ep["obs"][0], c)[0:6] - np.concatenate(
      [ep["v_deb"][0], ep["w_deb"][0]])
  np.testing.assert_allclose(noisy(*eps["noise_x3"]), 3.0 * noisy(nominal, cfg), rtol=1e-9)
  ep, _ = eps["com_5cm"]
  assert np.linalg.norm(ep["target_com"]) == pytest.approx(robustness.COM_OFFSET)
  np.testing.assert_allclose(ep["v_deb"][0], ep["v0"], atol=1e-12)  # the CoM moves with v0
  np.testing.assert_allclose(ep["w_deb"][0], ep["w0"], atol=1e-12)
  impulse = thrust_impulse(cfg)
  np.testing.assert_allclose(ep["p_final"] - ep["p0"], impulse, atol=2e-3 * np.abs(impulse).max())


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


def test_flight_conditions_mean_the_same_for_a_policy_trained_as_flown():
  """The flight suite's conditions set every sensor and actuator: under table_i a config
  trained with the flight models (experiments/flight.py) is Table I's, and each sensor's
  condition turns that sensor alone on, whatever the policy's own config held."""
  from detumble_jax import actuation, config as config_lib, sensing  # pylint: disable=C0415
  from detumble_jax.experiments import flight  # pylint: disable=import-outside-toplevel
  trained, table_i = flight.config().env, config_lib.default_config()
  for cond in robustness.FLIGHT_SUITE:
    a, b = cond.env(trained), cond.env(table_i)
    assert a.sensing.to_dict() == b.sensing.to_dict(), cond.name
    assert a.actuation.to_dict() == b.actuation.to_dict(), cond.name
  exact = robustness.condition_config(trained, "table_i", robustness.FLIGHT_SUITE)
  assert not sensing.active(exact) and not actuation.active(exact)
  gyro = robustness.condition_config(trained, "gyro_tactical", robustness.FLIGHT_SUITE)
  assert gyro.sensing.gyro_arw > 0 and gyro.sensing.base_velocity_sigma == 0
  assert not actuation.active(gyro)
