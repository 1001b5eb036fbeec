"""The C MuJoCo replayer: parity with the MJX env, its physics on its own, no JAX on its path."""

import collections
import pathlib
import subprocess
import sys
import textwrap

import jax
from jax import numpy as jp
import mujoco
import numpy as np
import pytest

from detumble_jax import checkpoints, config as config_lib, episodes, experiment
from detumble_jax import initial, model as model_lib, observe, replay, rewards, rows
from detumble_jax.policy import ZeroPolicy

ROOT = pathlib.Path(__file__).resolve().parents[1]
PARITY_STEPS = 60  # policy steps, 1.2 s
# MJX runs float32 on the CPU, the replayer float64, and their Newton solvers (4 iterations)
# stop at different points. Measured worst differences over 60-100 steps with full-range
# random actions (CPU, jax 0.9.2): qpos 3e-6 rad or m, qvel 6e-5 (of up to 0.12),
# observation 8e-5, reward 2.3e-3 (the wide kernel: 5 exp(-|v|^2 / 1e-4) turns a 1e-6 m/s
# difference at 0.01 m/s into 1e-3). The bounds below leave a factor 4-7 over those.
TOL = {"qpos": 2e-5, "qvel": 3e-4, "obs": 5e-4}
REWARD_ATOL, REWARD_RTOL = 1e-2, 1e-3


@pytest.fixture(scope="module")
def smoke_cfg(smoke_run):
  """The env config the smoke run saved."""
  return experiment.from_dict(checkpoints.read_config(smoke_run)).env


@pytest.fixture(scope="module")
def mjx(env, step):
  """The session's MJX env (default config) with jit'd reset_from_draw and step."""
  return env, jax.jit(env.reset_from_draw), step


@pytest.fixture(scope="module")
def rp(smoke_cfg):
  return replay.Replayer(smoke_cfg)


@pytest.fixture(scope="module")
def rp_paper():
  """The replayer of the default config (750-step episodes)."""
  return replay.Replayer(config_lib.default_config())


def env_noise(rng, k_noise, steps):
  """DetumbleEnv's observation noise: reset's from k_noise, then one rng split per step."""
  noise = [jax.random.normal(k_noise, (6,))]
  for _ in range(steps):
    rng, k = jax.random.split(rng)
    noise.append(jax.random.normal(k, (6,)))
  return np.asarray(jp.stack(noise), np.float64)


def mjx_rollout(mjx, draw, actions, key=7):
  """MJX states, observations and rewards of an open-loop episode, and the noise it drew."""
  _, reset, step = mjx
  rng, k_noise = jax.random.split(jax.random.PRNGKey(key))
  jdraw = initial.TargetDraw(*(jp.asarray(x, jp.float32) for x in draw))
  state = reset(rng, jdraw, jp.int32(0), jp.float32(1.0), k_noise)
  out = {"qpos": [state.pipeline_state.qpos], "qvel": [state.pipeline_state.qvel],
         "obs": [state.obs], "reward": [], **{f"reward/{t}": [] for t in rewards.TERMS}}
  for a in actions:
    state = step(state, jp.asarray(a, jp.float32))
    for k in ("qpos", "qvel"):
      out[k].append(getattr(state.pipeline_state, k))
    out["obs"].append(state.obs)
    out["reward"].append(state.reward)
    for t in rewards.TERMS:
      out[f"reward/{t}"].append(state.metrics[f"reward/{t}"])
  out = {k: np.asarray(jp.stack(v), np.float64) for k, v in out.items()}
  return out, env_noise(rng, k_noise, len(actions))


def engine_episode(rp, draw, policy, noise, steps):
  """replay.run_episode's arrays from the episode engine (one episode, one physics thread)."""
  with episodes.Engine(rp.cfg) as engine:
    return episodes.one(engine, draw, np.asarray(noise)[:steps + 1], policy)


REPLAYERS = {"run_episode": replay.run_episode, "engine": engine_episode}


def assert_parity(rp, mjx, draw, actions):
  """The replayer and the episode engine each agree with the MJX env on states,
  observations and rewards."""
  ref, noise = mjx_rollout(mjx, draw, actions)
  # observations compared in SI units: the asinh encoding magnifies rates near rest 1e4 times
  si = lambda o: observe.decode_rates(o, rp.cfg)
  ref = {**ref, "obs": si(ref["obs"])}
  for name, run in REPLAYERS.items():
    ep = run(rp, draw, replay.open_loop(actions), noise, steps=len(actions))
    ep = {**ep, "obs": si(ep["obs"])}
    for k, tol in TOL.items():
      np.testing.assert_allclose(ep[k], ref[k], rtol=0, atol=tol, err_msg=f"{name}: {k}")
    for k in ["reward"] + [f"reward/{t}" for t in rewards.TERMS]:
      np.testing.assert_allclose(ep[k], ref[k], rtol=REWARD_RTOL, atol=REWARD_ATOL,
                                 err_msg=f"{name}: {k}")
    assert not ep["unstable"].any()


def random_actions(seed, steps=PARITY_STEPS):
  """Uniform in [-1.5, 1.5]: a third beyond the unit range, clipped for the physics, raw in
  the action penalties, as a Gaussian policy's samples are."""
  return np.random.default_rng(seed).uniform(-1.5, 1.5, (steps, 20))


def test_replay_matches_mjx_env(rp_paper, mjx):
  """Same draw (random v0, w0, mass, inertia), actions and noise: same trajectory."""
  rp = rp_paper
  draw = rp.draw(np.random.default_rng(3).random(initial.N_UNIFORMS))._replace(com=np.zeros(3))
  assert_parity(rp, mjx, draw, random_actions(4))


def test_replay_matches_mjx_env_with_com_offset(rp_paper, mjx):
  """The full randomized draw, CoM offset at the corner of its range."""
  rp = rp_paper
  draw = rp.draw(np.random.default_rng(3).random(initial.N_UNIFORMS))
  draw = draw._replace(com=np.full(3, rp.cfg.initial.com_offset))
  assert_parity(rp, mjx, draw, np.zeros((20, 20)))


def test_implausible_state_check_gives_the_worked_verdicts(rp_paper):
  """observe.implausible on numpy (replay) and jax (env) arrays: a state beyond any of its
  limits (1 m/s for the base and the target, their norm; 3 rad/s; 10 rad/s for a joint) or
  not finite is implausible, one a thousandth inside each limit is not."""
  rp = rp_paper
  d = mujoco.MjData(rp.model)
  mujoco.mj_resetDataKeyframe(rp.model, d, rp.idx.keyframe)
  term, idx = rp.cfg.termination, rp.idx
  assert (term.max_body_speed, term.max_body_rate, term.max_joint_speed) == (1.0, 3.0, 10.0)
  below, above = 1.0 - 1e-3, 1.0 + 1e-3
  per_axis = 1.0 / np.sqrt(3.0)  # a speed of 1 along the diagonal: each axis 0.577
  cases = {  # name: (qvel entries {dof: value}, nan qpos, expected verdict)
      "rest": ({}, False, False),
      "nan qpos": ({}, True, True),
      "base just below": ({idx.base_qvel[0]: below}, False, False),
      "base just above": ({idx.base_qvel[0]: above}, False, True),
      "target diagonal below": ({idx.target_qvel[i]: below * per_axis for i in range(3)},
                                False, False),
      "target diagonal above": ({idx.target_qvel[i]: above * per_axis for i in range(3)},
                                False, True),
      "target spin just below": ({idx.target_qvel[3]: 3.0 * below}, False, False),
      "target spin just above": ({idx.target_qvel[3]: 3.0 * above}, False, True),
      "base spin just above": ({idx.base_qvel[5]: 3.0 * above}, False, True),
      "joint just below": ({idx.arm_qvel[2]: -10.0 * below}, False, False),
      "joint just above": ({idx.arm_qvel[2]: -10.0 * above}, False, True),
      "nan joint rate": ({idx.arm_qvel[9]: np.nan}, False, True),
  }
  def verdict(qpos, qvel):
    xp = jp if isinstance(qpos, jax.Array) else np
    kin = observe.read_kinematics(qpos, qvel, idx, xp.asarray(rp.base_com),
                                  xp.asarray(rp.nominal_ipos))
    return observe.implausible(qpos, qvel, kin, idx, term)
  jax_verdict = jax.jit(verdict)
  for name, (entries, nan_qpos, expected) in cases.items():
    qpos, qvel = np.array(d.qpos), np.zeros(rp.model.nv)
    qpos[0] = np.nan if nan_qpos else qpos[0]
    for dof, value in entries.items():
      qvel[dof] = value
    assert bool(verdict(qpos, qvel)) == expected, f"numpy: {name}"
    assert bool(jax_verdict(jp.asarray(qpos), jp.asarray(qvel))) == expected, f"jax: {name}"


def test_target_is_compiled_general_and_params_are_restored(rp):
  m, t = rp.model, rp.idx.target_body
  assert m.body_simple[t] == 0 and m.body_sameframe[t] == 0
  np.testing.assert_allclose(replay.subtree_masses(m.body_mass, m.body_parentid), m.body_subtreemass)
  before = [np.array(a) for a in (m.body_mass, m.body_inertia, m.body_ipos, m.body_subtreemass)]
  draw = rp.draw(np.full(initial.N_UNIFORMS, 0.9))
  with replay.target_params(rp, draw):
    assert m.body_mass[t] == pytest.approx(draw.mass)
    assert m.body_subtreemass[0] == pytest.approx(before[0].sum() - before[0][t] + draw.mass)
  for a, b in zip(before, (m.body_mass, m.body_inertia, m.body_ipos, m.body_subtreemass)):
    np.testing.assert_array_equal(a, b)


def test_randomized_target_conserves_momentum(rp):
  """Zero wrench: p and L stay at the draw's values, CoM offset and all (0.8 s)."""
  draw = rp.draw(np.random.default_rng(11).random(initial.N_UNIFORMS))
  draw = draw._replace(com=np.array([0.02, -0.02, 0.015]))
  ep = replay.run_episode(rp, draw, ZeroPolicy(), np.zeros((41, 6)), steps=40)
  np.testing.assert_allclose(ep["p0"], draw.mass * draw.v0, rtol=1e-9)
  np.testing.assert_allclose(ep["v_deb"][0], draw.v0, atol=1e-12)
  np.testing.assert_allclose(ep["w_deb"][0], draw.w0, atol=1e-12)
  # implicitfast's O(dt) error while the soft welds catch the target, as in test_scene:
  # measured 1.0e-5 of |p0| and 2.0e-5 of |L0|
  np.testing.assert_allclose(ep["p_final"], ep["p0"], atol=1e-4 * np.linalg.norm(ep["p0"]))
  np.testing.assert_allclose(ep["L_final"], ep["L0"], atol=1e-4 * np.linalg.norm(ep["L0"]))


def test_zero_policy_shares_momentum(rp_paper):
  """15 s without wrench: the coupled system moves at m_deb v0 / M and turns as one body."""
  rp = rp_paper
  draw = rp.draw(np.random.default_rng(5).random(initial.N_UNIFORMS))
  steps = rp.cfg.timing.episode_steps
  ep = replay.run_episode(rp, draw, ZeroPolicy(), np.random.default_rng(6).normal(size=(steps + 1, 6)))
  total = float(rp.model.body_subtreemass[0]) - rp.cfg.platform.target_mass + draw.mass
  assert ep["mass_total"] == pytest.approx(total)
  # measured: the CoM velocity within 1.9e-6 of m_deb |v0| / M (the welds' catch, as above);
  # the two bodies' rates within 1.5e-4 of |w_base| (the grasp's internal motion at 15 s)
  np.testing.assert_allclose(ep["v_com_final"], draw.mass * draw.v0 / total,
                             rtol=0, atol=1e-5 * np.linalg.norm(draw.v0) * draw.mass / total)
  np.testing.assert_allclose(ep["w_deb"][-1], ep["w_base"][-1],
                             atol=1e-3 * np.linalg.norm(ep["w_base"][-1]))
  assert np.all(ep["wrench"] == 0.0) and not ep["unstable"].any()


@pytest.mark.parametrize("v0", [[np.nan, 0.0, 0.0], [5.0, 0.0, 0.0]], ids=["nan", "too-fast"])
def test_bad_state_stops_the_episode(rp, v0, tmp_path, monkeypatch):
  """A non-finite or implausibly fast state ends the episode as unstable, quietly."""
  monkeypatch.chdir(tmp_path)
  draw = rp.nominal(np.asarray(v0), np.zeros(3))
  ep = replay.run_episode(rp, draw, ZeroPolicy(), np.zeros((11, 6)), steps=10)
  assert ep["steps"] == 1 and ep["unstable"][0] and ep["reward"][0] == 0.0
  assert np.isnan(ep["reward"][1:]).all() and np.isnan(ep["v_deb"][2:]).all()
  assert np.isnan(ep["p_final"]).all()
  assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_episode_is_deterministic(rp):
  draw = rp.draw(np.random.default_rng(8).random(initial.N_UNIFORMS))
  noise = np.random.default_rng(9).normal(size=(11, 6))
  a = replay.run_episode(rp, draw, replay.open_loop(random_actions(1, 10)), noise, steps=10)
  b = replay.run_episode(rp, draw, replay.open_loop(random_actions(1, 10)), noise, steps=10)
  for k in ("qpos", "qvel", "obs", "reward", "arm_work"):
    np.testing.assert_array_equal(a[k], b[k])


def test_replay_path_needs_no_jax():
  """replay, policy and metrics run an episode with jax unimportable (as in a worker)."""
  script = textwrap.dedent(f"""
      import sys, types
      sys.modules["jax"] = None  # any 'import jax' now fails
      pkg = types.ModuleType("detumble_jax")  # skip the package __init__ (it imports the env)
      pkg.__path__ = [{str(ROOT / "detumble_jax")!r}]
      sys.modules["detumble_jax"] = pkg
      import numpy as np
      from detumble_jax import config, metrics, policy, replay
      rp = replay.Replayer(config.default_config())
      rng = np.random.default_rng(0)
      layers = [(rng.normal(size=(66, 8)), np.zeros(8)), (rng.normal(size=(8, 40)), np.zeros(40))]
      pol = policy.MlpPolicy(layers, np.zeros(66), np.ones(66), "tanh")
      draw = rp.draw(rng.random(13))
      ep = replay.run_episode(rp, draw, pol, rng.normal(size=(6, 6)), steps=5)
      print(metrics.episode_summary(ep, rp.policy_dt)["steps"])
  """)
  out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT,
                       timeout=120, check=False)
  assert out.returncode == 0, out.stderr
  assert out.stdout.strip().splitlines()[-1] == "5"


def test_broadphase_keeps_every_pair_that_can_touch(rp_paper):
  """Along a random-action episode no geom-type group has more pairs within bounding-sphere
  reach than MJX's broad phase keeps at config.BROADPHASE_PAIRS: culling drops no contact."""
  rp, k = rp_paper, config_lib.BROADPHASE_PAIRS
  draw = rp.draw(np.random.default_rng(3).random(initial.N_UNIFORMS))
  ep = replay.run_episode(rp, draw, replay.open_loop(random_actions(5, 150)),
                          np.zeros((151, 6)), steps=150)
  m, d = rp.model, mujoco.MjData(rp.model)
  groups = model_lib.broadphase_groups(m)
  most = 0
  for qpos in ep["qpos"]:
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    gaps = model_lib.sphere_gaps(d.geom_xpos, rp.idx.pair_geoms, m.geom_rbound)
    most = max(most, max(int(np.sum(gaps[g] < 0)) for g in groups))
    assert model_lib.broadphase_overflow(gaps, groups, k) == 0
  assert 1 <= most <= k  # some pairs are within reach (the arms' roots by the base)


def test_broadphase_overflow_arithmetic():
  """Groups {0,1,2} and {3,4}; gaps < 0 at 0, 1, 2 and 4: with k = 2 one pair overflows."""
  gaps = np.array([-0.1, -0.2, -0.01, 0.3, -0.05])
  groups = [np.array([0, 1, 2]), np.array([3, 4])]
  assert model_lib.broadphase_overflow(gaps, groups, 2) == 1
  assert model_lib.broadphase_overflow(gaps, groups, 1) == 2 + 0
  assert model_lib.broadphase_overflow(gaps, groups, 3) == 0
  assert model_lib.broadphase_overflow(gaps, groups, -1) == 0  # -1: no culling


# --- the episode engine against the reference loop ---------------------------------------------
SHIPPED = ROOT / "checkpoints" / "paper"
ENGINE_STEPS = 50
# Open loop the engine's physics is run_episode's bit for bit; the arm work sums in another
# order (2e-16). Closed loop the float32 policy rounds differently on a block than on one
# observation (sgemm against gemv, ~1e-7 of an action): measured 2e-5 of each array's
# largest value over 50 steps of the shipped policy and 3e-5 (relative) on the final
# residuals over 750.
OPEN_LOOP_RTOL = 1e-14
CLOSED_LOOP_RTOL = 2e-4
# The float64 baseline in closed loop, sensors and actuators as flown: a block's array
# functions round differently from one episode's (1e-16), and the filter, the encoders' and
# the valves' rounding carry it on: measured 8e-13 of an array's largest value over 60 steps.
FLIGHT_RTOL = 1e-10
RESIDUAL_RTOL = 1e-3


def assert_records_close(got, want, rtol, context=""):
  """Every array of run_episode within rtol of its largest magnitude (NaN where NaN)."""
  assert set(got) == set(want), set(got) ^ set(want)
  for k, v in want.items():
    v, g = np.asarray(v, np.float64), np.asarray(got[k], np.float64)
    assert g.shape == v.shape, (k, g.shape, v.shape)
    scale = np.nanmax(np.abs(v)) if np.isfinite(v).any() else 0.0
    np.testing.assert_allclose(g, v, rtol=0, atol=rtol * scale + 1e-300, equal_nan=True,
                               err_msg=f"{context}{k}")


def test_engine_matches_run_episode_open_loop(rp_paper):
  """Random actions, randomized targets (CoM offset at a corner too): the same records."""
  rp = rp_paper
  with episodes.Engine(rp.cfg) as engine:
    for seed in (3, 4):
      draw = rp.draw(np.random.default_rng(seed).random(initial.N_UNIFORMS))
      if seed == 4:
        draw = draw._replace(com=np.full(3, rp.cfg.initial.com_offset))
      actions = random_actions(seed, ENGINE_STEPS)
      noise = np.random.default_rng(seed + 10).normal(size=(ENGINE_STEPS + 1, 6))
      want = replay.run_episode(rp, draw, replay.open_loop(actions), noise, ENGINE_STEPS)
      got = episodes.one(engine, draw, noise, replay.open_loop(actions))
      assert_records_close(got, want, OPEN_LOOP_RTOL, f"seed {seed}: ")


@pytest.fixture(scope="module")
def shipped():
  """The shipped policy and its env config at level 1."""
  cfg = experiment.from_dict(checkpoints.read_config(SHIPPED)).env
  cfg.curriculum.fixed_level = 1.0
  return cfg, checkpoints.load_policy(SHIPPED)


def test_engine_matches_run_episode_with_the_shipped_policy(shipped):
  """The protocol's episodes 0..4 (50 steps), one block of two lanes, two physics threads,
  against run_episode one episode at a time: the same residuals to float32 rounding."""
  cfg, pol = shipped
  rp = replay.Replayer(cfg)
  n = 5
  with episodes.Engine(cfg, threads=2) as engine:
    (ix, rec), = episodes.run(engine, lambda: pol, n, 0, ENGINE_STEPS, keep=episodes.EVERYTHING,
                               show_progress=False)
  assert list(ix) == list(range(n))
  for i in range(n):
    draw, noise, _ = episodes.episode_inputs(rp, 0, i, ENGINE_STEPS)
    want = replay.run_episode(rp, draw, pol, noise, ENGINE_STEPS)
    got = episodes.episode(rec, i)
    assert_records_close(got, want, CLOSED_LOOP_RTOL, f"episode {i}: ")
    np.testing.assert_allclose(metrics_final(got), metrics_final(want), rtol=RESIDUAL_RTOL)
    assert not got["unstable"].any()


def test_engine_matches_run_episode_with_sensing_and_actuation_as_flown():
  """Everything as flown (tactical IMU): the protocol's episodes 0..3 under the baseline, whose
  Kalman filter keeps a state per episode, stepped as one block of two lanes, against
  run_episode one episode at a time on the same Inputs (draw, noise, flight normals)."""
  from ml_collections import config_dict  # pylint: disable=import-outside-toplevel
  from detumble_jax import policy as policy_lib  # pylint: disable=import-outside-toplevel
  cfg = config_lib.with_flight_actuation(config_lib.with_flight_sensing(config_lib.default_config()))
  rp = replay.Replayer(cfg)
  make = lambda: policy_lib.make_policy("baseline", config_dict.FrozenConfigDict(cfg), rp.model)
  assert isinstance(episodes.lane_policy(make(), 2), episodes.StateRows)
  n = 4
  with episodes.Engine(cfg, threads=2) as engine:
    (_, rec), = episodes.run(engine, make, n, 0, ENGINE_STEPS, keep=episodes.EVERYTHING,
                             show_progress=False)
  for i in range(n):
    inputs = episodes.episode_inputs(rp, 0, i, ENGINE_STEPS)
    want = replay.run_episode(rp, inputs.draw, make(), inputs.noise, ENGINE_STEPS,
                              inputs.flight)
    assert_records_close(episodes.episode(rec, i), want, FLIGHT_RTOL, f"episode {i}: ")
  # the flight normals acted: episode 0 without them is another episode
  exact = replay.run_episode(rp, inputs.draw, make(), inputs.noise, ENGINE_STEPS)
  assert np.abs(exact["obs"] - want["obs"]).max() > 1e-3


def metrics_final(ep):
  from detumble_jax import metrics  # pylint: disable=import-outside-toplevel
  return metrics.residual_norms(ep)[-1]


def test_engine_stops_bad_episodes_alone(rp_paper, tmp_path, monkeypatch):
  """In one block: a NaN start (MuJoCo resets it), one too fast (implausible) and a normal
  episode. The bad ones stop after their first step as run_episode stops them, quietly;
  the normal one runs on as it runs alone."""
  rp = rp_paper
  monkeypatch.chdir(tmp_path)
  draws = [rp.nominal(np.array(v0), np.zeros(3))
           for v0 in ([np.nan, 0.0, 0.0], [5.0, 0.0, 0.0], [0.01, 0.0, 0.0])]
  noise = np.zeros((3, 11, 6))
  with episodes.Engine(rp.cfg, threads=2) as engine:
    rec = engine.block(draws, noise, ZeroPolicy, keep=episodes.EVERYTHING)
    alone = episodes.one(engine, draws[2], noise[2], ZeroPolicy())
  for b in (0, 1):
    ep = episodes.episode(rec, b)
    assert ep["steps"] == 1 and ep["unstable"][0] and ep["reward"][0] == 0.0
    assert np.isnan(ep["reward"][1:]).all() and np.isnan(ep["v_deb"][2:]).all()
    assert np.isnan(ep["p_final"]).all()
  assert np.isnan(rec["v_deb"][0, 1]).all() and np.isfinite(rec["v_deb"][1, 1]).all()
  good = episodes.episode(rec, 2)
  assert good["steps"] == 10 and not good["unstable"].any()
  for k in ("qpos", "qvel", "obs", "reward", "arm_work", "p_final"):
    np.testing.assert_array_equal(good[k], alone[k], err_msg=k)
  assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_engine_counts_the_pairs_in_penetration_as_run_episode(rp_paper):
  """Physics.pairs_in_penetration (contacts computed afresh at a qpos) gives what
  model.colliding_pairs_cpu counts after mj_forward, on states with the arms and the
  target moved at random (many pairs in penetration)."""
  rp = rp_paper
  with episodes.Engine(rp.cfg) as engine:
    batch = engine.physics.batch(1)
    engine.physics.start(batch, [rp.nominal(np.zeros(3), np.zeros(3))])
    m, d = rp.model, mujoco.MjData(rp.model)
    rng = np.random.default_rng(0)
    counted = []
    for _ in range(100):
      mujoco.mj_resetDataKeyframe(m, d, rp.idx.keyframe)
      d.qpos[rp.idx.arm_qpos] += rng.normal(0.0, 0.8, len(rp.idx.arm_qpos))
      d.qpos[rp.idx.target_qpos[:3]] += rng.normal(0.0, 0.3, 3)
      mujoco.mj_forward(m, d)
      counted.append(model_lib.colliding_pairs_cpu(m, d))
      assert engine.physics.pairs_in_penetration(batch, 0, d.qpos) == counted[-1]
  assert sum(counted) > 50  # the states do collide


def test_engine_calls_each_shared_function_once_per_lane(rp_paper):
  """The policy step's functions (task.py) broadcast over the episode axis: rows.Block
  checks each against the per-episode calls once, on the first lane (2 calls of one
  episode, 1 of the lane), then runs it once per lane. 4 episodes in 2 lanes of 2, 5 steps:
  a lane calls the kinematics once at its start and once a step, begin once, actuate and
  settle once a step; per episode they would be called twice as often."""
  steps, calls = 5, collections.Counter()

  def counted(name, fn):
    def call(*args):
      calls[name] += 1
      return fn(*args)
    return call
  with episodes.Engine(rp_paper.cfg) as engine:
    for name, block in vars(engine.shared).items():
      block.fn = counted(name, block.fn)
      block.each = rows.per_row(block.fn)
    draws = [rp_paper.draw(np.random.default_rng(s).random(initial.N_UNIFORMS)) for s in range(4)]
    engine.block(draws, np.zeros((4, steps + 1, 6)), ZeroPolicy)
    names = set(vars(engine.shared))
  per_lane = {"kinematics": 1 + steps, "begin": 1}
  want = {name: 2 * per_lane.get(name, steps) + 2 for name in names}
  assert names == {"kinematics", "begin", "actuate", "settle"} and dict(calls) == want


def test_block_runs_a_function_on_the_block_only_where_it_broadcasts():
  """rows.Block: the per-episode results either way; the whole block once it agrees."""
  x = np.random.default_rng(0).normal(size=(5, 3))
  per_axis = rows.Block(lambda v: np.sum(v * v, axis=-1))
  overall = rows.Block(lambda v: np.sum(v * v))  # written for one episode: sums everything
  for fn in (per_axis, overall):
    np.testing.assert_allclose(fn(x), np.sum(x * x, axis=1))
    np.testing.assert_allclose(fn(x), np.sum(x * x, axis=1))
  assert per_axis.broadcasts and not overall.broadcasts
  one = rows.Block(lambda v: np.sum(v * v))
  one(x[:1])
  assert one.broadcasts is None  # a single episode tells nothing


class _Lazy:
  """A future that runs its call when asked for the result, and is never done before."""

  def __init__(self, fn, args):
    self.fn, self.args = fn, args

  def done(self):
    return False

  def result(self):
    return self.fn(*self.args)


def test_side_episode_steps_in_the_protocols_waits_and_changes_nothing(rp_paper):
  """A Side episode (eval's qualitative one) steps while the protocol waits for its physics:
  it gives the records it gives alone, and the protocol's columns are those without it."""
  rp, n, steps = rp_paper, 3, 20
  draw, noise, flight = episodes.qualitative_inputs(rp, 0, steps)
  with episodes.Engine(rp.cfg, threads=2) as engine:
    alone = episodes.one(engine, draw, noise, ZeroPolicy(), flight=flight)
    plain = episodes.protocol(engine, ZeroPolicy, n, 0, steps, show_progress=False)
    engine._submit = lambda args: _Lazy(engine.physics.step, args)  # every wait is long
    side = engine.side(draw, noise, ZeroPolicy(), flight=flight)
    cols = episodes.protocol(engine, ZeroPolicy, n, 0, steps, show_progress=False, side=side)
    assert side.done  # all its steps taken in the protocol's first wait
  got = side.result()
  assert set(got) == set(alone)
  for k, v in alone.items():
    np.testing.assert_array_equal(got[k], v, err_msg=k)
  for k, v in plain.items():
    np.testing.assert_array_equal(cols[k], v, err_msg=k)
  assert got["steps"] == steps and np.isfinite(got["qpos"]).all()


def test_a_blocks_simulations_are_made_once_per_name_and_size(rp_paper):
  """Physics.batch makes the Batch of a name and size once: the next block of that size
  reuses it and gives the same records; a Side's Batch is its own."""
  with episodes.Engine(rp_paper.cfg) as engine:
    phys = engine.physics
    assert phys.batch(3) is phys.batch(3)
    assert phys.batch(1, "side") is phys.batch(1, "side")
    assert phys.batch(1, "side") is not phys.batch(1)
    first = episodes.protocol(engine, ZeroPolicy, 3, 0, 10, show_progress=False)
    again = episodes.protocol(engine, ZeroPolicy, 3, 0, 10, show_progress=False)
  for k, v in first.items():
    np.testing.assert_array_equal(again[k], v, err_msg=k)


def test_policies_compared_in_one_block_give_their_own_protocol(rp_paper):
  """episodes.compare runs each policy on the same draws as protocol runs it alone."""
  from detumble_jax.baseline import make_baseline  # pylint: disable=import-outside-toplevel
  rp, n, steps = rp_paper, 3, 20
  base = lambda: make_baseline(rp.cfg, rp.model)
  with episodes.Engine(rp.cfg, threads=2) as engine:
    both = episodes.compare(engine, {"zero": ZeroPolicy, "baseline": base}, n, 0, steps,
                            show_progress=False)
    alone = {"zero": episodes.protocol(engine, ZeroPolicy, n, 0, steps, show_progress=False),
             "baseline": episodes.protocol(engine, base, n, 0, steps, show_progress=False)}
  for name, cols in alone.items():
    assert set(both[name]) == set(cols)
    for k, v in cols.items():
      np.testing.assert_allclose(both[name][k], v, rtol=1e-12, atol=0, err_msg=f"{name}: {k}")
  assert not np.allclose(both["zero"]["thrust_impulse"], both["baseline"]["thrust_impulse"])
