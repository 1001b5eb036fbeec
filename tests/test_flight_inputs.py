"""What a flight controller has beyond one measurement (config observation.history, estimator,
privileged_critic; curriculum.sensor_noise): the history's shift, the filter in the
observation against the flight baseline's and between the MJX env and the replayer, the
critic's privileged entries kept from the policy, the noise curriculum."""

import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax import baseline, config as config_lib, env as env_lib, initial, observe
from detumble_jax import replay, task
from detumble_jax.observe import OBS_SIZE as FRAME


def flight_config(**observation):
  """The env config of experiments/flight.py with observation values changed."""
  c = config_lib.with_flight_actuation(config_lib.with_flight_sensing(
      config_lib.default_config(), "tactical"))
  c.observation.update(observation)
  return c


def episode_inputs(rp, steps, seed=5):
  """A draw, the target noise and the FlightNormals of one episode."""
  rng = np.random.default_rng(seed)
  return rp.draw(rng.random(13)), rng.standard_normal((steps + 1, 6)), replay.flight_normals(
      rng, steps)


def estimate_momentum(entries, params, cfg):
  """[P (N s), L_c (N m s)] of the observation's estimate entries (task.estimate_entries)."""
  o = cfg.observation
  v_c = np.sinh(entries[..., 0:3]) * o.v_scale
  w_c = np.sinh(entries[..., 3:6]) * o.w_scale
  return np.concatenate([v_c * params.total_mass, w_c @ np.asarray(params.inertia_c).T], axis=-1)


# --- sizes -------------------------------------------------------------------------------
def test_sizes_follow_the_config():
  cfg = config_lib.default_config()
  assert task.observation_size(cfg) == FRAME == 66
  cfg.observation.update(history=4, estimator=True)
  assert task.observation_size(cfg) == 4 * 66 + 12
  assert task.critic_size(cfg) == 4 * 66 + 12 + 66 + 6 + 7 + 3 + 3
  cfg.observation.history = config_lib.MAX_HISTORY + 1
  with pytest.raises(ValueError, match="observation.history"):
    config_lib.validate(cfg)


def test_policy_network_reads_the_policy_entry_and_the_value_network_the_critics():
  """Brax's networks of the flight_full config: the policy's first layer takes the sensors'
  observation alone, the value's the privileged one (shapes only, nothing compiled)."""
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  from detumble_jax.experiments import flight_full  # pylint: disable=import-outside-toplevel
  cfg = flight_full.config()
  shapes = train.network_shapes(cfg)
  n, m = task.observation_size(cfg.env), task.critic_size(cfg.env)
  assert shapes["policy/params/MLP_0/hidden_0/kernel"] == (n, 256)
  assert shapes["value/params/hidden_0/kernel"] == (m, 256)
  assert m - n == task.PRIVILEGED_SIZE


# --- history -------------------------------------------------------------------------------
def test_history_shifts_at_reset_and_at_each_step():
  """Frame j of observation k is the frame of observation k - j; at reset every frame is the
  first one."""
  cfg = flight_config(history=3)
  rp = replay.Replayer(cfg)
  steps = 12
  draw, noise, flight = episode_inputs(rp, steps)
  actions = np.random.default_rng(1).uniform(-1, 1, (steps, 20))
  obs = replay.run_episode(rp, draw, replay.open_loop(actions), noise, steps, flight)["obs"]
  assert obs.shape == (steps + 1, 3 * FRAME)
  frames = obs.reshape(steps + 1, 3, FRAME)
  now = frames[:, 0]
  for j in range(3):
    earlier = np.concatenate([np.repeat(now[:1], j, axis=0), now[:steps + 1 - j]])
    np.testing.assert_array_equal(frames[:, j], earlier, err_msg=f"frame {j}")
  assert not np.allclose(now[1], now[0])  # the frames do move
  # the current frame is the one a policy without history sees
  single = replay.run_episode(replay.Replayer(flight_config()), draw,
                              replay.open_loop(actions), noise, steps, flight)["obs"]
  np.testing.assert_array_equal(now, single)


# --- the filter ----------------------------------------------------------------------------
class Recording:
  """The flight baseline, recording its filter's momentum after each observation."""

  def __init__(self, policy):
    self.policy, self.momenta = policy, []

  def reset(self):
    self.policy.reset()

  def __call__(self, obs):
    action = self.policy(obs)
    self.momenta.append(np.array(self.policy.state.momentum))
    return action


def test_the_observations_estimate_is_the_flight_baselines_filter():
  """The baseline's Kalman filter, run by the baseline on its observations, and the one in
  the observation: the same momentum at every step (float64, both from the same
  measurements and the same acting wrench)."""
  cfg = flight_config(estimator=True)
  rp = replay.Replayer(cfg)
  steps = 60
  draw, noise, flight = episode_inputs(rp, steps)
  policy = Recording(baseline.FlightBaseline(cfg, rp.model))
  ep = replay.run_episode(rp, draw, policy, noise, steps, flight)
  params, _ = rp.scene.estimator
  seen = estimate_momentum(ep["obs"][:steps, FRAME:FRAME + 6], params, cfg)
  np.testing.assert_allclose(seen, np.stack(policy.momenta), rtol=1e-9, atol=1e-12)


# --- the MJX env with every input ------------------------------------------------------------
@pytest.fixture(scope="module")
def full_env():
  """The MJX env of experiments/flight_full.py's inputs (history 3 here), the encoders not
  quantized: float32 and float64 angles may round to neighbouring counts, which test_sensing
  bounds, and one count's jump in a joint rate moves the measured momentum by ~1e-3 N s."""
  cfg = flight_config(history=3, estimator=True, privileged_critic=True)
  cfg.curriculum.sensor_noise = True
  cfg.sensing.encoder_counts = 0
  env = env_lib.DetumbleEnv(cfg)
  return env, jax.jit(env.reset_from_draw), jax.jit(env.step)


def mjx_episode(full_env, draw, actions, level=1.0, key=7):
  """(observations {key: (T+1, n)}, the FlightNormals and noise its keys drew)."""
  env, reset, step = full_env
  rng, k_noise = jax.random.split(jax.random.PRNGKey(key))
  state = reset(rng, initial.TargetDraw(*(jp.asarray(x, jp.float32) for x in draw)),
                jp.int32(0), jp.float32(level), k_noise)
  _, first, episode = env_lib.reset_normals(rng, k_noise, env.scene)
  normals, obs = [first], [state.obs]
  for a in actions:
    normals.append(env_lib.step_normals(state.info["rng"], env.scene)[1])
    state = step(state, jp.asarray(a, jp.float32))
    obs.append(state.obs)
  f64 = lambda v: np.asarray(v, np.float64)
  flight = task.FlightNormals(f64(episode.sensors), f64([n.sensors for n in normals]),
                              f64(episode.actuators))
  stacked = {k: f64(jp.stack([o[k] for o in obs])) for k in obs[0]}
  return stacked, f64([n.target for n in normals]), flight


def test_mjx_env_and_replayer_agree_on_every_input(full_env):
  """The same draw, actions and normals: the replayer's observation (frames and estimate)
  is the MJX env's policy entry; the critic's starts with it and adds PRIVILEGED_SIZE."""
  env = full_env[0]
  rp = replay.Replayer(env.config)
  steps = 40
  draw = rp.draw(np.random.default_rng(3).random(13))
  actions = np.random.default_rng(4).uniform(-1.0, 1.0, (steps, 20))
  mjx_obs, noise, flight = mjx_episode(full_env, draw, actions)
  ep = replay.run_episode(rp, draw, replay.open_loop(actions), noise, steps, flight)
  actor, critic = mjx_obs[task.POLICY_KEY], mjx_obs[task.CRITIC_KEY]
  assert actor.shape == ep["obs"].shape == (steps + 1, task.observation_size(env.config))
  np.testing.assert_array_equal(critic[:, :actor.shape[1]], actor)
  assert critic.shape[1] - actor.shape[1] == task.PRIVILEGED_SIZE
  # the current frame within test_sensing's bound (SI units)
  si = lambda o: observe.decode_rates(o[:, :FRAME], env.config)
  np.testing.assert_allclose(si(ep["obs"]), si(actor), rtol=0, atol=5e-4)
  # the filter, float32 against float64 on states that differ as test_replay bounds them:
  # measured 7.4e-5 N s (N m s) apart over these 40 steps, of momenta up to 1.8
  params, _ = rp.scene.estimator
  est = lambda o: estimate_momentum(o[:, 3 * FRAME:3 * FRAME + 6], params, env.config)
  np.testing.assert_allclose(est(actor), est(ep["obs"]), rtol=0, atol=2e-4)


def test_the_policy_entry_holds_no_privileged_entry(full_env):
  """Two resets alike but for what only the critic may know (the target's mass, inertia,
  CoM): the policy's first observation is the same, the critic's is not."""
  env, reset, _ = full_env
  rng, k_noise = jax.random.split(jax.random.PRNGKey(2))
  v0, w0 = jp.asarray([0.005, -0.004, 0.002]), jp.asarray([0.03, 0.01, -0.02])
  nominal = initial.nominal_draw(v0, w0, env.scene.nominal_inertia, env.config)
  heavy = nominal._replace(mass=jp.asarray(36.0), inertia=nominal.inertia * 1.2,
                           com=jp.asarray([0.01, 0.0, -0.01]))
  a, b = (reset(rng, d, jp.int32(0), jp.float32(1.0), k_noise).obs for d in (nominal, heavy))
  np.testing.assert_array_equal(a[task.POLICY_KEY], b[task.POLICY_KEY])
  assert not np.allclose(a[task.CRITIC_KEY], b[task.CRITIC_KEY])


def test_sensor_noise_follows_the_curriculum_level(full_env):
  """Level 0: the gyro reads the true rate (no white noise, no bias); level 1: it does not."""
  env, reset, _ = full_env
  draw = initial.nominal_draw(jp.zeros(3), jp.asarray([0.04, -0.02, 0.01]),
                              env.scene.nominal_inertia, env.config)
  rng, k_noise = jax.random.split(jax.random.PRNGKey(4))
  errors = []
  for level in (0.0, 1.0):
    state = reset(rng, draw, jp.int32(0), jp.float32(level), k_noise)
    kin = env.kinematics(state.pipeline_state, state.info["target_com"])
    gyro = observe.decode_rates(np.asarray(state.obs[task.POLICY_KEY][:FRAME], np.float64),
                                env.config)[9:12]
    errors.append(np.abs(gyro - np.asarray(kin.rot_base).T @ np.asarray(kin.w_base)).max())
  assert errors[0] < 1e-7  # float32 rounding of rates near 0.04 rad/s
  assert errors[1] > 1e-5  # white noise of 3.1e-4 rad/s per sample


# --- a variant trained, exported, replayed --------------------------------------------------
def test_a_trained_variant_exports_and_replays_as_its_checkpoint(flight_smoke_run, tmp_path,
                                                                 capsys):
  """flight_full_smoke, trained end to end: its checkpoint is a NumPy policy of the sensors'
  observation alone; its ONNX export replays the same episodes as the checkpoint."""
  from detumble_jax import checkpoints, eval as eval_lib, export  # pylint: disable=C0415
  mlp = checkpoints.load_policy(flight_smoke_run)
  cfg = replay.plain(checkpoints.read_config(flight_smoke_run)["env"])
  assert mlp.layers[0][0].shape[0] == task.observation_size(cfg) < task.critic_size(cfg)
  onnx = tmp_path / "policy.onnx"
  assert export.main(["--checkpoint", str(flight_smoke_run), "--format", "onnx", "--out",
                      str(onnx)]) == 0
  rows = {}
  for name, extra in (("checkpoint", []), ("onnx", ["--policy", f"onnx:{onnx}"])):
    out = tmp_path / name
    assert eval_lib.main(["--checkpoint", str(flight_smoke_run), "--episodes", "6", "--out",
                          str(out), *extra]) == 0
    with np.load(out / "episodes.npz") as f:
      rows[name] = {k: f[k] for k in ("final_v_deb", "final_w_deb", "final_v_base",
                                       "final_w_base", "norms")}
  # the export under another config (Table I's 66 floats) is refused in one line
  assert eval_lib.main(["--policy", f"onnx:{onnx}", "--episodes", "2", "--out",
                        str(tmp_path / "mismatch")]) == 2
  assert f"takes {task.observation_size(cfg)}-float observations" in capsys.readouterr().err
  # float32 MLPs in NumPy and onnxruntime round differently (actions within 2e-6): the
  # residuals of such a pair differed by at most 2e-6 of themselves over 8 episodes
  for k, v in rows["checkpoint"].items():
    np.testing.assert_allclose(rows["onnx"][k], v, rtol=2e-5, atol=0, err_msg=k)
