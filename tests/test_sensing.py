"""Sensors and actuators as flown: each array function by worked arithmetic, the defaults
leave the env as it was, and the env with everything on runs."""

import math

import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax import actuation, config as config_lib, control, env as env_lib, observe
from detumble_jax import sensing
from detumble_jax.observe import Kinematics

DT = 0.02  # s, the policy step
STEP = 2.0 * math.pi / 2 ** 18  # rad, one count of the assumed Gen3 sensor
# state.info of the env before sensing and actuation existed (its reset and step write these)
TABLE_I_INFO = {"rng", "progress", "t", "prev_action", "unit_wrench", "base_twist",
                "target_mass", "target_inertia", "target_com"}


@pytest.fixture
def cfg():
  return config_lib.default_config()


def flight_config(imu="tactical"):
  return config_lib.with_flight_actuation(config_lib.with_flight_sensing(
      config_lib.default_config(), imu))


def kinematics(v_base=(0.0,) * 3, w_base=(0.0,) * 3, q=(0.0,) * 14, v_deb=(0.0,) * 3,
               w_deb=(0.0,) * 3, qdot=(0.0,) * 14):
  """True kinematics with the base frame the world's."""
  a = lambda x: np.asarray(x, np.float64)
  return Kinematics(a(v_base), a(w_base), a(v_deb), a(w_deb), a(q), a(qdot), np.eye(3))


# --- units and presets -------------------------------------------------------------------
def test_datasheet_units_convert_to_si():
  # 1 deg/sqrt(h) = (pi / 180) rad / sqrt(3600 s) = 2.9089e-4 rad/sqrt(s); 1 deg/h = 4.8481e-6 rad/s
  assert config_lib.ARW_UNIT == pytest.approx(2.908882e-4, rel=1e-6)
  assert config_lib.BIAS_UNIT == pytest.approx(4.848137e-6, rel=1e-6)
  tactical, nav = config_lib.IMU_PRESETS["tactical"], config_lib.IMU_PRESETS["navigation"]
  assert tactical["gyro_arw"] == pytest.approx(4.363323e-5, rel=1e-6)  # 0.15 deg/sqrt(h)
  assert nav["gyro_bias_sigma"] == pytest.approx(4.848137e-8, rel=1e-6)  # 0.01 deg/h
  # white rate noise of one 20 ms sample: 4.3633e-5 / sqrt(0.02) = 3.0853e-4 rad/s
  assert sensing.white_rate_sigma(tactical["gyro_arw"], DT) == pytest.approx(3.085335e-4, rel=1e-6)
  assert config_lib.FLIGHT_SENSING["encoder_noise"] == pytest.approx(2.396845e-5, rel=1e-6)


def test_presets_validate_and_defaults_are_off(cfg):
  assert not sensing.active(cfg) and not actuation.active(cfg)
  for imu in config_lib.IMU_PRESETS:
    c = flight_config(imu)
    config_lib.validate(c)
    assert sensing.active(c) and actuation.active(c) and sensing.encoders_active(c)
  cfg.actuation.thruster_min_on_time = 0.03  # longer than the 20 ms policy step
  with pytest.raises(ValueError, match="thruster_min_on_time"):
    config_lib.validate(cfg)


# --- sensors -------------------------------------------------------------------------------
@pytest.mark.parametrize("xp", [np, jp], ids=["numpy", "jax"])
def test_quantization_rounds_to_the_nearest_count(xp):
  x = xp.asarray([3.4, 3.5, -3.5, -3.6, 0.49]) * STEP
  counts = np.asarray(sensing.quantize(x, STEP)) / STEP
  np.testing.assert_allclose(counts, [3, 4, -3, -4, 0], atol=1e-3)  # halves up
  # 1 rad is 41721.5 counts (1 / 2.39684e-5): read as 41722, off by 1.2e-5 rad (half a count)
  q = np.asarray(sensing.encoder_angles(xp.asarray([1.0]), xp.zeros(1), 0.0, 2 ** 18))
  assert q[0] == pytest.approx(41722 * STEP, rel=1e-7)
  assert abs(q[0] - 1.0) <= 0.5 * STEP * (1 + 1e-3)


def test_joint_rates_are_finite_differences_of_quantized_angles(cfg):
  cfg.sensing.encoder_counts = 2 ** 18
  # 1e-4 rad in one step is 4.17 counts, read as 4: 4 x 2.39684e-5 / 0.02 = 4.7937e-3 rad/s
  k0, k1 = kinematics(), kinematics(q=[1e-4] + [0.0] * 13, qdot=[5e-3] + [0.0] * 13)
  zeros = np.zeros(sensing.N_STEP_NORMALS)
  _, state = sensing.first_measurement(k0, np.zeros(3), zeros, np.zeros(6), cfg)
  meas, _ = sensing.measure(k1, state, zeros, np.zeros(6), cfg)
  assert meas.qdot[0] == pytest.approx(4 * STEP / DT, rel=1e-9)
  assert meas.qdot[0] == pytest.approx(4.7937e-3, rel=1e-4)
  np.testing.assert_array_equal(meas.qdot[1:], 0.0)


@pytest.mark.parametrize("xp", [np, jp], ids=["numpy", "jax"])
def test_delay_line_returns_the_value_from_k_steps_ago(xp):
  k = 5
  line = sensing.filled_delay_line(xp.full(6, -1.0), k)  # the reset's value
  out = []
  for n in range(1, 13):
    value, line = sensing.delay_line(line, xp.full(6, float(n)))
    out.append(float(value[0]))
  # push n returns the value pushed at n - 5, the reset's before that
  assert out == [-1.0] * k + [float(n - k) for n in range(k + 1, 13)]
  same, empty = sensing.delay_line(xp.zeros((0, 6)), xp.full(6, 7.0))  # no delay
  assert float(same[0]) == 7.0 and empty.shape == (0, 6)


def test_target_estimate_lags_by_the_latency(cfg):
  cfg.sensing.target_latency_steps = 5  # 100 ms
  zeros = np.zeros(sensing.N_STEP_NORMALS)
  meas, state = sensing.first_measurement(kinematics(v_deb=[0.0, 0.0, 0.0]), np.zeros(3), zeros,
                                          np.zeros(6), cfg)
  seen = [meas.target[0]]
  for n in range(1, 9):  # the target's x velocity is n mm/s at step n
    meas, state = sensing.measure(kinematics(v_deb=[1e-3 * n, 0.0, 0.0]), state, zeros,
                                  np.zeros(6), cfg)
    seen.append(meas.target[0])
  np.testing.assert_allclose(seen, [0.0] * 6 + [1e-3, 2e-3, 3e-3], atol=1e-15)


def test_gyro_bias_drift_statistics():
  """A first-order Gauss-Markov bias, started stationary: over k steps its std stays sigma and
  its change has variance 2 sigma^2 (1 - phi^k), phi = exp(-dt / tau)."""
  sigma, tau, k, n = 4.848e-6, 100.0, 250, 20000  # 1 deg/h, 5 s of drift, n draws
  rng = np.random.default_rng(0)
  b0 = sigma * rng.standard_normal(n)
  b = b0
  for _ in range(k):
    b = sensing.gauss_markov_step(b, rng.standard_normal(n), sigma, tau, DT)
  phi_k = math.exp(-k * DT / tau)
  # a sample variance of n Gaussian draws has a relative std of sqrt(2 / (n - 1)) (1 %): 4 of them
  tol = 4.0 * math.sqrt(2.0 / (n - 1))
  assert np.var(b) / sigma ** 2 == pytest.approx(1.0, abs=tol)
  assert np.var(b - b0) / (2 * sigma ** 2 * (1 - phi_k)) == pytest.approx(1.0, abs=tol)
  assert abs(np.mean(b)) < 4.0 * sigma / math.sqrt(n)
  phi, drive = sensing.gauss_markov_coefficients(tau, DT)
  assert phi == pytest.approx(math.exp(-2e-4)) and drive == pytest.approx(math.sqrt(1 - phi ** 2))


def test_gyro_reads_rate_plus_bias_plus_white_noise(cfg):
  cfg.sensing.gyro_arw = config_lib.IMU_PRESETS["tactical"]["gyro_arw"]
  cfg.sensing.gyro_bias_sigma = 1e-5
  n = 4000
  rng = np.random.default_rng(1)
  w = np.array([0.01, -0.02, 0.0])
  reads = []
  for _ in range(n):
    unit = rng.standard_normal(sensing.N_STEP_NORMALS)
    meas, _ = sensing.first_measurement(kinematics(w_base=w), np.array([1.0, 0.0, -1.0]),
                                        unit, np.zeros(6), cfg)
    reads.append(meas.twist[3:6])
  reads = np.asarray(reads)
  sigma = 3.085335e-4  # rad/s, per 20 ms sample (test_datasheet_units_convert_to_si)
  np.testing.assert_allclose(reads.mean(0), w + [1e-5, 0.0, -1e-5], atol=4 * sigma / math.sqrt(n))
  np.testing.assert_allclose(reads.std(0) / sigma, 1.0, atol=4 * math.sqrt(2.0 / (n - 1)))
  np.testing.assert_array_equal(meas.twist[0:3], 0.0)  # no navigation noise configured


def test_flight_sensor_noise_has_its_configured_statistics():
  """20000 draws of the flight sensors (tactical IMU) on one true state, the base turned:
  the navigation filter's base velocity is R^T v plus white noise of 2e-3 m/s per axis; the
  target estimate R^T (v_deb, w_deb) plus 5e-4 m/s and 1e-3 rad/s (world-frame noise,
  isotropic, so the same in the base frame); each encoder reads q plus one count of noise,
  rounded to a count: an error of mean 0 and variance sigma^2 + step^2 / 12 (step = sigma
  here); the joint rates, a difference of two readings over 20 ms, sqrt(2) of that over dt,
  as baseline.rate_sigmas models them."""
  from detumble_jax import baseline  # pylint: disable=import-outside-toplevel
  cfg, n = flight_config(), 20000
  rng = np.random.default_rng(7)
  rot = actuation.rotation_matrix(np.array([0.3, -0.5, 0.8]))
  truth = dict(v_base=[0.01, -0.02, 0.005], w_base=[0.0, 0.0, 0.0], v_deb=[0.004, 0.0, -0.003],
               w_deb=[0.02, -0.01, 0.03], q=np.linspace(-1.0, 1.0, 14), qdot=[0.0] * 14)
  kin = Kinematics(*(np.tile(np.asarray(truth[k], np.float64), (n, 1)) for k in (
      "v_base", "w_base", "v_deb", "w_deb", "q", "qdot")), np.tile(rot, (n, 1, 1)))
  unit = lambda k: rng.standard_normal((n, k))
  meas, state = sensing.first_measurement(kin, unit(sensing.N_EPISODE_NORMALS),
                                          unit(sensing.N_STEP_NORMALS), unit(6), cfg)
  later, _ = sensing.measure(kin, state, unit(sensing.N_STEP_NORMALS), unit(6), cfg)
  s, step = cfg.sensing, sensing.encoder_step(cfg.sensing.encoder_counts)
  assert s.encoder_noise == pytest.approx(step)
  q_sigma = math.sqrt(s.encoder_noise ** 2 + step ** 2 / 12.0)
  cases = {  # name: (measured (n, k), true value (k,), 1-sigma per axis)
      "base velocity": (meas.twist[:, 0:3], rot.T @ truth["v_base"], s.base_velocity_sigma),
      "target velocity": (meas.target[:, 0:3], rot.T @ truth["v_deb"], cfg.noise.v_deb),
      "target rate": (meas.target[:, 3:6], rot.T @ truth["w_deb"], cfg.noise.w_deb),
      "encoders": (meas.q, truth["q"], q_sigma),
      "joint rates": (later.qdot, np.zeros(14), math.sqrt(2.0) * q_sigma / DT),
  }
  np.testing.assert_allclose(baseline.rate_sigmas(cfg)[6:], math.sqrt(2.0) * q_sigma / DT,
                             rtol=1e-12)
  # a sample std of n draws is off by 1 / sqrt(2 n) = 0.5 % at 1 sigma, a mean by
  # sigma / sqrt(n): 4 of each
  for name, (got, want, sigma) in cases.items():
    np.testing.assert_allclose(got.mean(0), want, atol=4 * sigma / math.sqrt(n), err_msg=name)
    np.testing.assert_allclose(got.std(0) / sigma, 1.0, atol=4 / math.sqrt(2 * n), err_msg=name)
  # the encoders read whole counts
  np.testing.assert_allclose(meas.q / step, np.round(meas.q / step), atol=1e-6)


# --- actuators -----------------------------------------------------------------------------
@pytest.mark.parametrize("xp", [np, jp], ids=["numpy", "jax"])
def test_pwm_on_fraction_and_the_minimum_impulse_bit(xp):
  # 5 ms quanta of a 20 ms step: on-times |u| x 20 ms rounded to 0, 5, 10, 15 or 20 ms
  u = xp.asarray([0.12, 0.13, 0.3, 0.375, -0.8, 1.0, 0.0])
  #     2.4 ms -> 0 (below half the minimum on-time), 2.6 -> 5, 6 -> 5, 7.5 -> 10 (halves
  #     up), 16 -> 15, 20 -> 20
  np.testing.assert_allclose(np.asarray(actuation.pwm_on_fraction(u, DT, 0.005)),
                             [0.0, 0.25, 0.25, 0.5, -0.75, 1.0, 0.0], atol=1e-7)
  # 3 ms quanta do not divide 20 ms: 19 ms -> 18 ms, a full command 21 ms -> capped at 20
  np.testing.assert_allclose(np.asarray(actuation.pwm_on_fraction(xp.asarray([0.95, 1.0]), DT,
                                                                  0.003)), [0.9, 1.0], atol=1e-7)
  # the least pulse, from the least command that fires (half the minimum on-time, 0.125):
  # 10 N x 0.25 x 20 ms = 0.05 N s = f_max x t_min, the minimum impulse bit
  least = float(actuation.pwm_on_fraction(xp.asarray(0.125), DT, 0.005))
  assert 10.0 * least * DT == pytest.approx(10.0 * 0.005)
  assert float(actuation.pwm_on_fraction(xp.asarray(0.1249), DT, 0.005)) == 0.0


def test_modulation_touches_only_the_thrusters(cfg):
  w = np.array([0.1, 0.2, -0.6, 0.1, 0.2, -0.6])
  np.testing.assert_array_equal(actuation.modulated(w, cfg), w)  # off by default
  cfg.actuation.thruster_min_on_time = 0.005
  np.testing.assert_allclose(actuation.modulated(w, cfg), [0.0, 0.25, -0.5, 0.1, 0.2, -0.6])


@pytest.mark.parametrize("xp", [np, jp], ids=["numpy", "jax"])
def test_misalignment_preserves_magnitude(xp):
  rng = np.random.default_rng(2)
  for _ in range(20):
    rotvec = 0.01 * rng.standard_normal(3)
    r = np.asarray(actuation.rotation_matrix(xp.asarray(rotvec)), np.float64)
    tol = 1e-12 if xp is np else 1e-6
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=tol)
    assert np.linalg.det(r) == pytest.approx(1.0, abs=tol)
    f = rng.uniform(-10, 10, 3)
    assert np.linalg.norm(r @ f) == pytest.approx(np.linalg.norm(f), rel=10 * tol)
    # a force across the axis turns by the full angle
    across = np.cross(rotvec, f)
    turned = np.arccos(np.clip((r @ across) @ across / (across @ across), -1, 1))
    assert turned == pytest.approx(np.linalg.norm(rotvec), rel=1e-3 if xp is jp else 1e-9)
  np.testing.assert_array_equal(np.asarray(actuation.rotation_matrix(xp.zeros(3))), np.eye(3))


def test_delivered_wrench_worked(cfg):
  cfg.platform.wrench_efficiency = (1.0, 0.5, 1.0, 1.0, 1.0, 1.0)
  draw = actuation.ActuatorDraw(np.array([1.1, 1.0, 0.9]), np.eye(3), np.eye(3))
  unit = np.array([0.5, -0.25, 1.0, 0.2, 0.0, -1.0])
  # 10 N x (0.5 x 1.1, -0.25 x 0.5, 1 x 0.9); 5 N m x (0.2, 0, -1)
  np.testing.assert_allclose(actuation.delivered_wrench(unit, draw, cfg),
                             [5.5, -1.25, 9.0, 1.0, 0.0, -5.0])
  turn = actuation.rotation_matrix(np.array([0.0, 0.0, math.pi / 2]))  # x -> y
  draw = draw._replace(force_rotation=turn)
  np.testing.assert_allclose(actuation.delivered_wrench(unit, draw, cfg)[:3], [1.25, 5.5, 9.0],
                             atol=1e-12)


def test_actuator_draw_is_fixed_per_episode_and_scaled(cfg):
  config_lib.with_flight_actuation(cfg)
  unit = np.array([1.0, -2.0, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0, 2.0])
  d = actuation.actuator_draw(unit, cfg)
  np.testing.assert_allclose(d.thrust_scale, [1.02, 0.96, 1.01])  # 1 + 0.02 n
  angle = lambda r: math.acos((np.trace(r) - 1) / 2)
  assert angle(d.force_rotation) == pytest.approx(0.5 * math.pi / 180)  # 1 sigma of 0.5 deg
  assert angle(d.torque_rotation) == pytest.approx(1.0 * math.pi / 180)


def test_flight_controls_delay_the_modulated_wrench(cfg):
  config_lib.with_flight_actuation(cfg)
  cfg.actuation.thruster_scale_sigma = cfg.actuation.misalignment_sigma = 0.0
  draw = actuation.actuator_draw(np.zeros(actuation.N_EPISODE_NORMALS), cfg)
  action = np.concatenate([np.zeros(14), [1.0, 0.3, 0.0, 0.5, 0.0, 0.0]])
  line = np.zeros((1, 6))
  ctrl, unit, applied, line = control.flight_actuator_controls(np.zeros(14), action, np.zeros(6),
                                                               line, draw, cfg)
  np.testing.assert_allclose(unit, [0.2, 0.06, 0.0, 0.1, 0.0, 0.0])  # kappa 0.2
  np.testing.assert_array_equal(applied, 0.0)  # one step late
  np.testing.assert_array_equal(ctrl[14:], 0.0)
  ctrl, _, applied, _ = control.flight_actuator_controls(np.zeros(14), np.zeros(20), unit,
                                                         line, draw, cfg)
  # last step's 0.2 -> 4 ms, one 5 ms pulse; 0.06 -> 1.2 ms, none; the wheels continuous
  np.testing.assert_allclose(applied, [0.25, 0.0, 0.0, 0.1, 0.0, 0.0])
  np.testing.assert_allclose(ctrl[14:], [2.5, 0.0, 0.0, 0.5, 0.0, 0.0])


@pytest.fixture(scope="module")
def flight_env():
  """The MJX env with everything as flown (tactical IMU), its reset_from_draw and step jit'd."""
  env = env_lib.DetumbleEnv(flight_config())
  return env, jax.jit(env.reset_from_draw), jax.jit(env.step)


# --- the env ------------------------------------------------------------------------------
def test_defaults_keep_table_i_state(env):
  """Default config: no sensor or actuator state is carried (the step's outputs themselves are
  pinned by tests/test_step_fixture.py)."""
  assert not env.scene.sensing and not env.scene.actuation
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  assert set(state.info) == TABLE_I_INFO


def test_flight_env_runs_finite(flight_env):
  """Everything on (tactical IMU): 20 steps of random actions stay finite, the state keeps
  its structure, and the observation is no longer the exact one."""
  env, _, step = flight_env
  cfg = env.config
  state = jax.jit(env.reset)(jax.random.PRNGKey(0))
  structure = jax.tree.structure(state)
  assert state.info["sensors"].target.shape == (5, 6)
  assert state.info["wrench_delay"].shape == (1, 6)
  rng = np.random.default_rng(4)
  for _ in range(20):
    state = step(state, jp.asarray(rng.uniform(-1, 1, 20), jp.float32))
    assert jax.tree.structure(state) == structure
    assert np.all(np.isfinite(state.obs)) and np.isfinite(float(state.reward))
    assert float(state.done) == 0.0
  kin = env.kinematics(state.pipeline_state, state.info["target_com"])
  obs = observe.decode_rates(np.asarray(state.obs, np.float64), cfg)
  rt = np.asarray(kin.rot_base).T
  gyro_error = obs[9:12] - rt @ np.asarray(kin.w_base)
  assert 1e-6 < np.abs(gyro_error).max() < 5 * 3.1e-4 + 1e-4  # white noise 3.1e-4 rad/s, bias
  counts = obs[18:32] / STEP
  np.testing.assert_allclose(counts, np.round(counts), atol=0.05)  # float32 angles on counts
  assert not np.allclose(state.info["actuators"].force_rotation, np.eye(3))


def test_sensors_and_actuators_take_a_block_of_episodes():
  """Each function on a block of episodes (a leading axis) gives its per-episode results."""
  from detumble_jax import rows  # pylint: disable=import-outside-toplevel
  cfg, rng, n = flight_config(), np.random.default_rng(0), 5
  rot = np.stack([actuation.rotation_matrix(r) for r in rng.normal(size=(n, 3))])
  kin = Kinematics(*(rng.normal(size=(n, k)) for k in (3, 3, 3, 3, 14, 14)), rot)
  normals = lambda k: rng.normal(size=(n, k))
  first = lambda k, e, s, t: sensing.first_measurement(k, e, s, t, cfg)
  measure = lambda k, st, s, t: sensing.measure(k, st, s, t, cfg)
  args = (kin, normals(sensing.N_EPISODE_NORMALS), normals(sensing.N_STEP_NORMALS), normals(6))
  _, state = first(*args)
  meas, _ = measure(kin, state, normals(sensing.N_STEP_NORMALS), normals(6))
  draw = actuation.actuator_draw(normals(actuation.N_EPISODE_NORMALS), cfg)
  delay = rng.uniform(-1, 1, (n, cfg.actuation.wrench_delay_steps, 6))
  cases = {
      "first_measurement": (first, args),
      "measure": (measure, (kin, state, normals(sensing.N_STEP_NORMALS), normals(6))),
      "measured_observation": (lambda m, a: observe.measured_observation(m, a, cfg),
                               (meas, rng.uniform(-1, 1, (n, 20)))),
      "actuator_draw": (lambda u: actuation.actuator_draw(u, cfg),
                        (normals(actuation.N_EPISODE_NORMALS),)),
      "flight_actuator_controls": (
          lambda q, a, w, d, dr: control.flight_actuator_controls(q, a, w, d, dr, cfg),
          (normals(14), rng.uniform(-1.5, 1.5, (n, 20)), rng.uniform(-1, 1, (n, 6)), delay,
           draw)),
  }
  assert cfg.actuation.wrench_delay_steps > 0 and cfg.sensing.target_latency_steps > 0
  for name, (fn, fn_args) in cases.items():
    assert rows.same(fn(*fn_args), rows.per_row(fn)(*fn_args)), name


# --- the CPU replayer ----------------------------------------------------------------------
# The MJX env in float32 against the replayer in float64 (tests/test_replay.py's bounds).
TOL = {"qpos": 2e-5, "qvel": 3e-4, "obs": 5e-4}
REWARD_ATOL, REWARD_RTOL = 1e-2, 1e-3
ENCODED = slice(18, 46)  # the observation's joint angles (rad) and rates (rad/s)


def flight_rollout(flight_env, draw, actions, key=7):
  """MJX states, observations and rewards of an open-loop episode, and the normals its keys
  drew (env.reset_normals and env.step_normals): (arrays, noise, FlightNormals)."""
  from detumble_jax import initial, task  # pylint: disable=import-outside-toplevel
  env, reset, step = flight_env
  rng, k_noise = jax.random.split(jax.random.PRNGKey(key))
  state = reset(rng, initial.TargetDraw(*(jp.asarray(x, jp.float32) for x in draw)),
                jp.int32(0), jp.float32(1.0), k_noise)
  _, first, episode = env_lib.reset_normals(rng, k_noise, env.scene)
  normals = [first]
  out = {"qpos": [state.pipeline_state.qpos], "qvel": [state.pipeline_state.qvel],
         "obs": [state.obs], "reward": []}
  for a in actions:
    normals.append(env_lib.step_normals(state.info["rng"], env.scene)[1])
    state = step(state, jp.asarray(a, jp.float32))
    for k in ("qpos", "qvel"):
      out[k].append(getattr(state.pipeline_state, k))
    out["obs"].append(state.obs)
    out["reward"].append(state.reward)
  f64 = lambda v: np.asarray(jp.stack(v) if isinstance(v, list) else v, np.float64)
  flight = task.FlightNormals(f64(episode.sensors), f64([n.sensors for n in normals]),
                              f64(episode.actuators))
  return {k: f64(v) for k, v in out.items()}, f64([n.target for n in normals]), flight


def test_cpu_replayer_matches_the_flight_env(flight_env):
  """The same draw, actions and random normals: the replayer's flight sensors and actuators
  give the MJX env's states, observations and rewards."""
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  rp = replay.Replayer(flight_config())
  assert rp.sensing and rp.actuation
  draw = rp.draw(np.random.default_rng(3).random(13))
  actions = np.random.default_rng(4).uniform(-1.2, 1.2, (40, 20))
  ref, noise, normals = flight_rollout(flight_env, draw, actions)
  ep = replay.run_episode(rp, draw, replay.open_loop(actions), noise, len(actions), normals)
  si = lambda o: observe.decode_rates(o, rp.cfg)
  ep["obs"], ref["obs"] = si(ep["obs"]), si(ref["obs"])
  ep_encoders, ref_encoders = ep["obs"][:, ENCODED].copy(), ref["obs"][:, ENCODED].copy()
  for k, tol in TOL.items():
    if k == "obs":  # the encoders' entries below, in counts
      ep[k][:, ENCODED], ref[k][:, ENCODED] = 0.0, 0.0
    np.testing.assert_allclose(ep[k], ref[k], rtol=0, atol=tol, err_msg=k)
  # float32 angles within 3e-6 rad of float64 ones round to the other count where they lie
  # that close to a count's edge: angles differ by at most a count, rates (differences of
  # two angles over a step) by at most two counts per step
  diff, quantum = np.abs(ep_encoders - ref_encoders), np.repeat([STEP, 2.0 * STEP / DT], 14)
  assert np.all(diff <= quantum + TOL["obs"])
  assert np.mean(diff > TOL["obs"]) < 0.02  # and that is rare
  np.testing.assert_allclose(ep["reward"], ref["reward"], rtol=REWARD_RTOL, atol=REWARD_ATOL)
  # the flight models acted: a lagging target estimate, modulated thrust
  exact = observe.decode_rates(replay.run_episode(
      replay.Replayer(config_lib.default_config()), draw, replay.open_loop(actions), noise,
      len(actions))["obs"], rp.cfg)
  assert np.abs(exact[5:, 0:6] - ep["obs"][5:, 0:6]).max() > 1e-4
