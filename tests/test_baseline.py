"""The classical baseline: it detumbles in the MJX env, its two forms agree, it stays in range."""

import jax
from jax import numpy as jp
import mujoco
import numpy as np
import pytest

from detumble_jax import actuation, baseline, momentum, observe
from detumble_jax.env import RESIDUALS

N_EPISODES = 4  # per policy; the baseline and the zero policy share one batch of 8
KEY = 2024  # not the evaluation's seeds (numpy default_rng([0, i])) nor the tuning's (1000)
PROBE_STEP = 50  # policy step (1 s) at which the momentum estimate is checked
# Final residual means at t = 15 s over 16 held-out episodes (docs/experiments.md, "Baseline
# gains"): baseline v_deb 8.6e-6 m/s (a float32 floor of MJX; at most 1.1e-5), the other
# three below 6e-7; zero policy 5.3e-4 (v_base) to 3.4e-3. The bounds leave a factor 9 over
# the baseline's worst episode and ask for 20 times less than the zero policy, where 5 was the
# goal (the measured ratios are 400 to 1e5).
ABS_BOUND = 1e-4  # m/s and rad/s, a tenth of the paper's PPO residuals (1.1e-3 to 1.7e-3)
RATIO = 20.0


@pytest.fixture(scope="module")
def params(env):
  return baseline.baseline_params(env.config, env.mj_model)


@pytest.fixture(scope="module")
def rollout(env, vstep, vreset):
  """15 s episodes: the baseline on the first half of the batch, zero actions on the second."""
  policy = baseline.make_baseline_jax(env.config, env.mj_model)
  use = jp.repeat(jp.asarray([1.0, 0.0]), N_EPISODES)[:, None]
  act = jax.jit(lambda obs: jp.where(use > 0, jax.vmap(policy)(obs), 0.0))
  keys = jax.random.split(jax.random.PRNGKey(KEY), N_EPISODES)
  state = vreset(jp.concatenate([keys, keys]))  # paired initial states
  peak, done, probe = 0.0, np.zeros(2 * N_EPISODES), None
  for t in range(env.config.timing.episode_steps):
    a = act(state.obs)
    peak = max(peak, float(jp.max(jp.abs(a))))
    state = vstep(state, a)
    done = np.maximum(done, np.asarray(state.done))
    if t + 1 == PROBE_STEP:
      probe = state
  final = np.stack([np.asarray(state.metrics[f"final/{r}"]) for r in RESIDUALS], axis=1)
  return dict(final=final, peak=peak, done=done, probe=probe)


def true_momentum(env, state, i):
  """Episode i's momenta (linear; angular about the system CoM), base frame, nominal target."""
  m = env.mj_model  # the baseline's model: the scene's target, not the episode's draw
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(state.pipeline_state.qpos[i])
  d.qvel[:] = np.asarray(state.pipeline_state.qvel[i])
  mujoco.mj_forward(m, d)
  mujoco.mj_subtreeVel(m, d)
  rt = d.xmat[env.index.base_body].reshape(3, 3).T
  return rt @ (d.subtree_linvel[0] * m.body_subtreemass[0]), rt @ d.subtree_angmom[0]


def random_observations(params, n, scale, seed=0):
  """n float32 observations (SI rates) around the capture posture; `scale` multiplies the deviations.

  At scale 1 they are post-capture sized (mostly unsaturated commands), at 1e3 all saturate.
  """
  rng = np.random.default_rng(seed)
  spread = np.concatenate([[0.01] * 3, [0.05] * 3, [0.002] * 3, [0.005] * 3, [0.1] * 6,
                           [0.005] * 14, [0.01] * 14, [0.5] * 20])
  obs = rng.normal(size=(n, 66)) * spread * scale
  obs[:, 18:32] += params.q_capture
  obs[:, 46:] = np.clip(obs[:, 46:], -1, 1)
  return obs.astype(np.float32)


def encoded(obs, cfg):
  """Observations with SI rates as the env emits them (cfg.observation's encoding)."""
  return observe.encode_rates(obs.astype(np.float64), cfg).astype(np.float32)


def test_rigid_block_of_the_momentum_map_is_the_composite_body(params):
  a = params.momentum_map[:, :6]
  m, r = params.total_mass, params.r_c
  np.testing.assert_allclose(a[:3, :3], m * np.eye(3), rtol=1e-9)
  np.testing.assert_allclose(a[:3, 3:], -m * momentum.skew(r), atol=1e-9)
  np.testing.assert_allclose(a[3:, :3], 0.0, atol=1e-9)
  np.testing.assert_allclose(a[3:, 3:], params.inertia_c, atol=1e-9)
  assert m == pytest.approx(348.1758)  # base 300 kg, arms 2 x 9.09 kg, target 30 kg


def test_momentum_estimate_matches_mujoco(env, params, rollout):
  """After 1 s of free motion the observed rates give the system's momenta.

  Both sides use the nominal target: this checks the map (rigid grasp, capture posture),
  not the model error of the episode's target draw (mass +-20%, CoM +-2 cm).
  """
  probe = rollout["probe"]
  for i in range(N_EPISODES, 2 * N_EPISODES):  # the zero-action half: still moving
    p_true, l_true = true_momentum(env, probe, i)
    obs = observe.decode_rates(np.asarray(probe.obs[i], np.float64), env.config)
    p_est, l_est = baseline.momentum_estimate(obs, params)
    np.testing.assert_allclose(p_est, p_true, atol=0.01 * np.abs(p_true).max())
    np.testing.assert_allclose(l_est, l_true, atol=0.01 * np.abs(l_true).max())


def test_baseline_drives_the_system_to_rest(rollout):
  final, done = rollout["final"], rollout["done"]
  assert not done.any(), "an episode terminated as unstable"
  ours, zero = final[:N_EPISODES].mean(0), final[N_EPISODES:].mean(0)
  for name, a, b in zip(RESIDUALS, ours, zero):
    assert a < ABS_BOUND, f"{name}: baseline residual {a:.3g}"
    assert a * RATIO < b, f"{name}: baseline {a:.3g} vs zero policy {b:.3g}"


def test_actions_stay_in_range(env, params, rollout):
  assert rollout["peak"] <= 1.0
  policy = jax.jit(jax.vmap(baseline.make_baseline_jax(env.config, env.mj_model)))
  for scale in (1.0, 1e3):  # typical and saturating rates
    obs = random_observations(params, 256, scale, seed=1)
    ours = np.stack([baseline.baseline_action(o.astype(np.float64), params) for o in obs])
    theirs = np.asarray(policy(encoded(obs, env.config)))
    assert np.all(np.abs(ours) <= 1.0) and np.all(np.abs(theirs) <= 1.0)
    if scale > 1:
      assert np.abs(ours).max(axis=0).min() == pytest.approx(1.0)  # every channel saturates


def test_numpy_and_jax_forms_agree(env, params):
  numpy_policy = baseline.make_baseline(env.config, env.mj_model)
  jax_policy = jax.jit(jax.vmap(baseline.make_baseline_jax(env.config, env.mj_model)))
  for scale in (1.0, 30.0):
    obs = encoded(random_observations(params, 256, scale), env.config)
    ours = np.stack([numpy_policy(o) for o in obs])
    assert np.abs(ours).max() > 0.05  # not trivially zero
    np.testing.assert_allclose(np.asarray(jax_policy(obs)), ours, atol=1e-5, rtol=0)


def test_numpy_baseline_takes_a_block_of_observations(env, params):
  """(B, 66) -> (B, 20) in one call, as one observation at a time (batched, for the engine)."""
  numpy_policy = baseline.make_baseline(env.config, env.mj_model)
  assert numpy_policy.batched
  for scale in (1.0, 30.0):
    obs = encoded(random_observations(params, 64, scale), env.config)
    np.testing.assert_allclose(numpy_policy(obs), np.stack([numpy_policy(o) for o in obs]),
                               rtol=0, atol=1e-12)


def test_saturation_keeps_direction():
  x = np.array([3.0, -12.0, 6.0])
  y = baseline.saturate(x, 10.0)
  np.testing.assert_allclose(y, x * 10.0 / 12.0)
  np.testing.assert_allclose(baseline.saturate(x, 20.0), x)


# --- the flight baseline: sensors and actuators as flown --------------------------------------
@pytest.fixture(scope="module")
def flight_cfg():
  from detumble_jax import config as config_lib  # pylint: disable=import-outside-toplevel
  return config_lib.with_flight_actuation(config_lib.with_flight_sensing(
      config_lib.default_config(), "tactical"))


def filter_block(fp, cfg, n):
  """n episodes' filter states before their first observation (a leading episode axis)."""
  from detumble_jax import rows  # pylint: disable=import-outside-toplevel
  return rows.stack([baseline.filter_init(fp, cfg)] * n)


def test_filter_converges_on_a_constant_rate(env, flight_cfg, params):
  """Constant true rates seen through the flight sensors' white noise: the momentum estimate
  converges to A x, with the mean and spread that its gains predict, within its own claimed
  covariance (conservative: it allows for momentum changes that do not happen here), far
  inside the noise of one measurement."""
  fp = baseline.filter_params(flight_cfg, params)
  sig = baseline.rate_sigmas(flight_cfg)
  x = np.concatenate([[1e-3, -5e-4, 2e-4], [2e-3, 0.0, -1e-3], np.linspace(-2e-3, 2e-3, 14)])
  h = params.momentum_map @ x
  runs, steps = 100, 400  # 8 s, past the filter's 5 s memory
  rng = np.random.default_rng(0)
  state = filter_block(fp, flight_cfg, runs)  # the runs as one block of episodes
  for _ in range(steps):
    z = (x + sig * rng.standard_normal((runs, 20))) @ params.momentum_map.T
    m, c = baseline.filter_update(state, z, np.zeros(3), params, fp)
    state = state._replace(momentum=m, covariance=c)
  errors = state.momentum - h
  # the true error under the same (data-independent) gains: mean (I - K) m, covariance
  # (I - K) E (I - K)^T + K R K^T, from the prior's mean 0, i.e. an error of -h
  r, cov, mean, spread = fp.meas_cov, fp.prior_cov, -h, np.zeros((6, 6))
  for _ in range(steps):
    predicted = cov + fp.floor_cov
    gain = np.linalg.solve(predicted + r, predicted).T
    keep = np.eye(6) - gain
    cov = keep @ predicted @ keep.T + gain @ r @ gain.T
    mean, spread = keep @ mean, keep @ spread @ keep.T + gain @ r @ gain.T
  np.testing.assert_allclose(state.covariance, np.broadcast_to(cov, (runs, 6, 6)), rtol=1e-9,
                             atol=1e-15)
  true_std = np.sqrt(np.diag(spread))
  # a sample std of 100 runs is off by 7 % (1 / sqrt(2 x 100)) at 1 sigma: 4 of them
  np.testing.assert_allclose(errors.std(0) / true_std, 1.0, atol=0.28)
  assert np.all(np.abs(errors.mean(0) - mean) < 4 * true_std / np.sqrt(runs))
  claimed = np.sqrt(np.diag(state.covariance[0]))
  assert np.all(true_std <= claimed) and np.all(claimed < 0.1 * np.sqrt(np.diag(r)))


def test_filter_follows_the_commanded_impulse(env, flight_cfg, params):
  """From rest, one thruster firing 5 ms pulses every step: the prediction carries the known
  impulse, 0.05 N s a step, and the estimate follows the momentum."""
  fp = baseline.filter_params(flight_cfg, params)
  sig = baseline.rate_sigmas(flight_cfg)
  applied = np.array([0.25, 0.0, 0.0, 0.0, 0.0, 0.0])
  rng = np.random.default_rng(1)
  state = baseline.filter_init(fp, flight_cfg)._replace(applied=applied)
  rest = np.linalg.lstsq(params.momentum_map, np.eye(6), rcond=None)[0]  # rates of a momentum
  h = np.zeros(6)
  for _ in range(100):
    h = h + fp.input_map @ applied
    z = params.momentum_map @ (rest @ h + sig * rng.standard_normal(20))
    m, c = baseline.filter_update(state, z, np.zeros(3), params, fp)
    state = state._replace(momentum=m, covariance=c)
  assert h[0] == pytest.approx(100 * 10.0 * 0.25 * 0.02)  # 5 N s
  np.testing.assert_allclose(state.momentum, h, atol=0.2)  # vs 0.7 N s of one measurement


def rotation(w, t):
  """exp([w]x t): the turn by |w| t rad about w (Rodrigues)."""
  k = momentum.skew(w / np.linalg.norm(w))
  angle = np.linalg.norm(w) * t
  return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * k @ k


def test_filter_tracks_the_momentum_in_a_turning_base_frame(flight_cfg, params):
  """The base turning at a constant 0.058 rad/s, no wrench: the system's momentum is fixed in
  the world and turns the other way in the base frame. Told the gyro's rate, the filter's
  transition turns its estimate with it and ends (8 s, 20 runs) unbiased within 4 standard
  errors and spread within its claimed covariance (measured 0.5-1.0 of it); the same filter
  told the base is still lags by the rate times its 5 s memory: its angular momentum by up to
  76 claimed sigmas here."""
  fp = baseline.filter_params(flight_cfg, params)
  sig = baseline.rate_sigmas(flight_cfg)
  rates_of = np.linalg.lstsq(params.momentum_map, np.eye(6), rcond=None)[0]
  w = np.array([0.03, -0.03, 0.04])  # rad/s, base frame
  h0 = np.array([2.0, -1.0, 0.5, 1.0, 0.5, -0.8])  # N s, N m s at the start
  runs, steps = 20, 400
  for told, rate in (("the rate", w), ("no rate", np.zeros(3))):
    rng = np.random.default_rng(0)
    state = filter_block(fp, flight_cfg, runs)
    for k in range(1, steps + 1):
      rt = rotation(w, k * fp.dt).T  # world -> base frame at step k
      h = np.concatenate([rt @ h0[:3], rt @ h0[3:]])
      z = (rates_of @ h + sig * rng.standard_normal((runs, 20))) @ params.momentum_map.T
      m, c = baseline.filter_update(state, z, rate, params, fp)
      state = state._replace(momentum=m, covariance=c)
    errors, claimed = state.momentum - h, np.sqrt(np.diag(state.covariance[0]))
    bias = np.abs(errors.mean(0))
    if told == "the rate":
      assert np.all(bias < 4 * claimed / np.sqrt(runs)), bias / claimed
      assert np.all(errors.std(0) < 1.5 * claimed), errors.std(0) / claimed  # 16 % at 1 sigma
    else:
      assert np.max(bias / claimed) > 20, bias / claimed


def test_actuator_noise_is_the_covariance_of_the_drawn_actuator_errors(flight_cfg, params):
  """The filter's process noise for one step of a unit wrench, against 20000 episodes' drawn
  thrust magnitude errors (2 %) and force and torque misalignments (0.5 deg): the impulse
  errors of actuation.delivered_wrench, as [dP; dL_c] about the combined CoM, have the
  covariance actuator_noise gives, within 4 standard errors of a sample covariance
  (measured: within 2.4 of them)."""
  fp = baseline.filter_params(flight_cfg, params)
  applied = np.array([0.5, -0.25, 1.0, 0.2, -0.6, 0.4])
  n = 20000
  rng = np.random.default_rng(3)
  draws = actuation.actuator_draw(rng.standard_normal((n, actuation.N_EPISODE_NORMALS)),
                                  flight_cfg)
  exact = actuation.actuator_draw(np.zeros(actuation.N_EPISODE_NORMALS), flight_cfg)
  impulse_error = (actuation.delivered_wrench(np.tile(applied, (n, 1)), draws, flight_cfg)
                   - actuation.delivered_wrench(applied, exact, flight_cfg)) * fp.dt
  d_p = impulse_error[:, :3]
  d_l = np.cross(-np.asarray(params.r_c), d_p) + impulse_error[:, 3:]
  sample = np.cov(np.concatenate([d_p, d_l], axis=1).T)
  model = baseline.actuator_noise(applied, params, fp)
  # the standard error of a sample covariance of Gaussian errors
  stderr = np.sqrt((np.outer(np.diag(model), np.diag(model)) + model ** 2) / n)
  assert np.all(np.abs(sample - model) <= 4 * stderr), (sample - model) / stderr
  assert np.all(np.diag(model) > 0)  # every axis of the impulse is uncertain here


def test_pulse_floor_and_filter_inversion():
  quantum, bit = 0.25, 0.05  # 5 ms of 20 ms; 10 N x 5 ms
  u = np.array([-0.06, -0.06, 0.2, -0.5])
  p = np.array([0.03, 0.02, -0.03, 0.6])
  # a lost pulse (|u| < 0.125) against |P| >= 0.025 N s becomes one quantum; under 0.025 N s
  # (the second) it stays lost, and 0.2 and -0.5 the modulation keeps anyway
  np.testing.assert_allclose(baseline.pulse_floor(u, p, 0.5 * bit, quantum),
                             [-0.25, -0.06, 0.2, -0.5])
  # the threshold: half a bit, or 2 sigma of the estimate where that is more (0.04 N s)
  cov = np.diag([1e-4, 4e-4, 0.0, 1.0, 1.0, 1.0])
  np.testing.assert_allclose(baseline.pulse_threshold(cov, bit), [0.025, 0.04, 0.025])
  # F = 0.2 a + 0.8 F_prev reaches 0.25 from 0.1 with a = (0.25 - 0.08) / 0.2 = 0.85
  np.testing.assert_allclose(baseline.invert_filter(np.array([0.25, 0.0]), np.array([0.1, 1.0]),
                                                    0.2), [0.85, -1.0])


def test_flight_step_takes_a_block_of_episodes(env, flight_cfg, params):
  """flight_baseline_step on a block of observations and filter states (a leading axis)
  gives each episode's own step."""
  from detumble_jax import rows  # pylint: disable=import-outside-toplevel
  fp = baseline.filter_params(flight_cfg, params)
  step = lambda o, s: baseline.flight_baseline_step(o, s, params, fp, flight_cfg)
  obs = random_observations(params, 8, 1.0, seed=4).astype(np.float64)
  states = [baseline.filter_init(fp, flight_cfg)]
  for o in obs[:3]:  # states with momentum, covariance, wrench and delay line of their own
    states.append(step(o, states[-1])[1])
  block = rows.stack([states[i % len(states)] for i in range(len(obs))])
  assert rows.same(step(obs, block), rows.per_row(step)(obs, block))


def test_flight_numpy_and_jax_forms_agree(env, flight_cfg, params):
  numpy_policy = baseline.make_baseline(flight_cfg, env.mj_model)
  assert isinstance(numpy_policy, baseline.FlightBaseline)
  init, step = baseline.make_flight_baseline_jax(flight_cfg, env.mj_model)
  step = jax.jit(step)
  state = init()
  obs = encoded(random_observations(params, 12, 1.0, seed=3), flight_cfg)
  for o in obs:
    ours = numpy_policy(o)
    theirs, state = step(jp.asarray(o), state)
    np.testing.assert_allclose(np.asarray(theirs), ours, atol=1e-4, rtol=0)
  np.testing.assert_allclose(np.asarray(state.momentum), numpy_policy.state.momentum, rtol=1e-4,
                             atol=1e-6)
  numpy_policy.reset()
  np.testing.assert_array_equal(numpy_policy.state.covariance, numpy_policy.filter.prior_cov)
  np.testing.assert_array_equal(numpy_policy.state.momentum, 0.0)


def test_flight_baseline_on_state_rows_equals_one_copy_per_episode(env, flight_cfg, params):
  """episodes.StateRows, the engine's form of the flight baseline on a lane (one filter state
  row per episode, the running rows stepped in one call), against one FlightBaseline per
  episode, while episodes stop and the lane steps fewer rows."""
  from detumble_jax import episodes  # pylint: disable=import-outside-toplevel
  policy = baseline.make_baseline(flight_cfg, env.mj_model)
  lane = episodes.lane_policy(policy, 4)
  assert isinstance(lane, episodes.StateRows)
  copies = [baseline.make_baseline(flight_cfg, env.mj_model) for _ in range(4)]
  obs = encoded(random_observations(params, 6 * 4, 1.0, seed=5), flight_cfg).reshape(6, 4, -1)
  for k, live in enumerate([[0, 1, 2, 3], [0, 1, 2, 3], [0, 2, 3], [0, 2, 3], [2], [2]]):
    live = np.asarray(live)
    got = lane(obs[k, live], live)
    want = np.stack([copies[i](obs[k, i]) for i in live])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
  for i in range(4):  # each row's filter is its episode's, the stopped ones untouched since
    np.testing.assert_allclose(lane.state.covariance[i], copies[i].state.covariance, rtol=1e-12)
    np.testing.assert_allclose(lane.state.momentum[i], copies[i].state.momentum, rtol=1e-12,
                               atol=1e-15)
