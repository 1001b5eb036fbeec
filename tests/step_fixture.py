"""A recorded fixture of the policy step's outputs, which a refactor of the step must reproduce.

The MJX env (reset and a few steps, default and flight configs: the two programs the suite
compiles anyway) and the CPU replayer (one short episode under the paper's env config and
under every condition of the flight suite), for fixed keys, draws and actions. record()
writes tests/data/step_fixture.npz and record_smoke_rows() tests/data/smoke_rows.json;
`python tests/step_fixture.py` rewrites both under the suite's XLA options
(tests/suite_xla.py), which is only right when a change of behaviour, or of those options,
is intended (say so in the commit).
"""

import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
PATH = ROOT / "tests" / "data" / "step_fixture.npz"
MJX_STEPS = 6  # policy steps after reset in the MJX env
REPLAY_STEPS = 40  # policy steps of each replayed episode (the target latency is 5)
# records of replay.run_episode kept: the step's outputs and the physics it drove
REPLAY_KEYS = ("obs", "reward", "reward_terms", "wrench", "joint_torque", "qpos", "qvel",
               "unstable", "collisions")
INFO_KEYS = ("rng", "progress", "t", "prev_action", "unit_wrench", "base_twist", "target_mass",
             "target_inertia", "target_com", "sensors", "actuators", "wrench_delay")


def mjx_configs():
  """{name: env config} of the MJX part."""
  from detumble_jax import config as config_lib  # pylint: disable=import-outside-toplevel
  flight = config_lib.with_flight_actuation(config_lib.with_flight_sensing(
      config_lib.default_config(), "tactical"))
  return {"default": config_lib.default_config(), "flight": flight}


def replay_configs():
  """{name: env config} of the replayer part: the paper experiment's env, then every
  condition of the flight suite applied to it."""
  from detumble_jax import robustness  # pylint: disable=import-outside-toplevel
  from detumble_jax.experiments import paper  # pylint: disable=import-outside-toplevel
  base = paper.config().env
  return {"paper": base, **{c.name: c.env(base) for c in robustness.FLIGHT_SUITE}}


def flat(prefix, tree) -> dict:
  """{prefix/i: leaf} of a pytree's leaves, as float64 or int arrays."""
  import jax  # pylint: disable=import-outside-toplevel
  leaves = jax.tree_util.tree_leaves(tree)
  return {f"{prefix}/{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)}


def state_arrays(prefix, state) -> dict:
  """The arrays of one MJX env state that the step defines."""
  out = {f"{prefix}/obs": np.asarray(state.obs), f"{prefix}/reward": np.asarray(state.reward),
         f"{prefix}/done": np.asarray(state.done),
         f"{prefix}/qpos": np.asarray(state.pipeline_state.qpos),
         f"{prefix}/qvel": np.asarray(state.pipeline_state.qvel),
         f"{prefix}/ctrl": np.asarray(state.pipeline_state.ctrl)}
  for k, v in state.metrics.items():
    out[f"{prefix}/metrics/{k}"] = np.asarray(v)
  for k in INFO_KEYS:
    if k in state.info:
      out.update(flat(f"{prefix}/info/{k}", state.info[k]))
  return out


def mjx_actions(seed=1):
  """(MJX_STEPS, 20) float32 actions, a third beyond the unit range."""
  return np.random.default_rng(seed).uniform(-1.5, 1.5, (MJX_STEPS, 20)).astype(np.float32)


def mjx_part(name, env, step) -> dict:
  """Reset (jit) and MJX_STEPS steps of env with the given jit'd step."""
  import jax  # pylint: disable=import-outside-toplevel
  state = jax.jit(env.reset)(jax.random.PRNGKey(11))
  out = state_arrays(f"mjx/{name}/0", state)
  for k, a in enumerate(mjx_actions()):
    state = step(state, jax.numpy.asarray(a))
    out.update(state_arrays(f"mjx/{name}/{k + 1}", state))
  return out


def replay_part(name, cfg) -> dict:
  """One short replayed episode under cfg: fixed draw, noise, normals and actions."""
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  rp = replay.Replayer(cfg)
  rng = np.random.default_rng(5)
  draw = rp.draw(rng.random(13))
  noise = rng.standard_normal((REPLAY_STEPS + 1, 6))
  flight = replay.flight_normals(rng, REPLAY_STEPS)
  actions = rng.uniform(-1.5, 1.5, (REPLAY_STEPS, 20))
  ep = replay.run_episode(rp, draw, replay.open_loop(actions), noise, REPLAY_STEPS, flight)
  return {f"replay/{name}/{k}": np.asarray(ep[k]) for k in REPLAY_KEYS}


ENGINE_EPISODES = 4  # a block of episodes, two lanes of two
ENGINE_STEPS = 30
# records of the engine's block kept
ENGINE_KEYS = ("obs", "reward", "reward_terms", "wrench", "action", "qpos", "qvel", "arm_work",
               "collisions", "unstable", "steps", "p0", "L0", "p_final", "L_final")


def engine_part(name, cfg, kind) -> dict:
  """A block of episodes on the episode engine under cfg, driven by a policy kind
  (policy.make_policy: 'ppo' is the shipped checkpoint's)."""
  from detumble_jax import checkpoints, episodes, policy as policy_lib  # pylint: disable=C0415
  from detumble_jax import rundir  # pylint: disable=import-outside-toplevel
  mlp = checkpoints.load_policy(rundir.SHIPPED_CHECKPOINT) if kind == "ppo" else None
  with episodes.Engine(cfg) as engine:
    inputs = [episodes.episode_inputs(engine.rp, 9, i, ENGINE_STEPS)
              for i in range(ENGINE_EPISODES)]
    rec = engine.block([x.draw for x in inputs], [x.noise for x in inputs],
                       lambda: policy_lib.make_policy(kind, cfg, engine.rp.model, mlp),
                       episodes.EVERYTHING, flight=episodes.stacked_flight(inputs))
  return {f"engine/{name}/{k}": np.asarray(rec[k]) for k in ENGINE_KEYS}


def engine_cases():
  """{name: (env config, policy kind)} of the engine part."""
  cfgs = replay_configs()
  return {"paper-ppo": (cfgs["paper"], "ppo"), "flight_all-baseline": (cfgs["flight_all"],
                                                                      "baseline")}


def compute(mjx_steps=None) -> dict:
  """Every array of the fixture; mjx_steps {name: (env, jit'd step)} (built when None)."""
  import jax  # pylint: disable=import-outside-toplevel
  from detumble_jax import env as env_lib  # pylint: disable=import-outside-toplevel
  if mjx_steps is None:
    mjx_steps = {}
    for name, cfg in mjx_configs().items():
      env = env_lib.DetumbleEnv(cfg)
      mjx_steps[name] = (env, jax.jit(env.step))
  out = {}
  for name, (env, step) in mjx_steps.items():
    out.update(mjx_part(name, env, step))
  for name, cfg in replay_configs().items():
    out.update(replay_part(name, cfg))
  for name, (cfg, kind) in engine_cases().items():
    out.update(engine_part(name, cfg, kind))
  return out


def record() -> None:
  """Writes the fixture from the code as it is."""
  PATH.parent.mkdir(exist_ok=True)
  np.savez_compressed(PATH, **compute())


# The smoke run's metrics rows (tests/conftest.py trains it), without the fields that
# measure time: recorded from `train --exp smoke` under the suite's XLA options.
SMOKE_ROWS = ROOT / "tests" / "data" / "smoke_rows.json"
TIME_FIELDS = ("wall", "sps", "time")


def timeless(row: dict) -> dict:
  """A metrics row without the fields that measure time."""
  return {k: v for k, v in row.items() if not any(t in k for t in TIME_FIELDS)}


def record_smoke_rows() -> None:
  """Trains `--exp smoke` (seed 0) in a temporary folder and writes its rows, timeless."""
  import json  # pylint: disable=import-outside-toplevel
  import subprocess  # pylint: disable=import-outside-toplevel
  import tempfile  # pylint: disable=import-outside-toplevel
  with tempfile.TemporaryDirectory() as tmp:
    run = pathlib.Path(tmp) / "run"
    subprocess.run([sys.executable, "-m", "detumble_jax.train", "--exp", "smoke", "--out",
                    str(run), "--quiet"], cwd=ROOT, check=True)
    rows = [timeless(json.loads(line)) for line in (run / "metrics.jsonl").read_text().splitlines()]
  SMOKE_ROWS.write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
  import os  # pylint: disable=import-outside-toplevel
  os.environ.setdefault("JAX_PLATFORMS", "cpu")
  # the suite's XLA options: they decide the floats of every program
  sys.path.insert(0, str(ROOT))
  import suite_xla  # pylint: disable=import-outside-toplevel
  os.environ["XLA_FLAGS"] = suite_xla.with_flags("")
  from detumble_jax import train as _train  # pylint: disable=import-outside-toplevel
  _train.set_gpu_xla_flags()
  record()
  print(f"wrote {PATH}")
  record_smoke_rows()
  print(f"wrote {SMOKE_ROWS}")
