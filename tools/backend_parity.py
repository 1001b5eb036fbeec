"""Physics parity of the MJX implementations (JAX, Warp) against C MuJoCo on the env itself.

  python -m tools.backend_parity [--impl jax warp] [--steps 300] [--envs 64] [--out FILE.json]
Resets a batch of DetumbleEnv episodes (the full initial distribution), steps them with the
same small random actions, and replays env 0's draw and actions on the C MuJoCo replayer
(float64). Reports per implementation: the largest qpos and qvel differences from C MuJoCo,
the drift of the coupled system's linear and angular momentum over the episode with the
wrench off (nothing external acts: it should stay constant), and the largest reward and
collision-count differences. A check for a GPU, where CI cannot run it.
"""

import datetime
import json
import pathlib
import sys

import numpy as np

from detumble_jax import cli

ACTION_SCALE = 0.3  # random actions in [-0.3, 0.3]: arm motion, moderate wrench


def actions_for(steps: int, wrench: bool, seed: int = 0) -> np.ndarray:
  """(steps, 20) random actions; the wrench entries zero unless `wrench`."""
  a = np.random.default_rng(seed).uniform(-ACTION_SCALE, ACTION_SCALE, (steps, 20))
  if not wrench:
    a[:, 14:] = 0.0
  return a


def mjx_rollout(env, actions, num_envs: int):
  """(qpos, qvel, reward, collisions) per step of env's batch, and the draws of env 0."""
  import jax  # pylint: disable=import-outside-toplevel
  from jax import numpy as jp  # pylint: disable=import-outside-toplevel
  reset = jax.jit(jax.vmap(env.reset))
  step = jax.jit(jax.vmap(env.step))
  state = reset(jax.random.split(jax.random.PRNGKey(0), num_envs))
  rows = {k: [] for k in ("qpos", "qvel", "reward", "collisions")}
  rows["qpos"].append(np.asarray(state.pipeline_state.qpos))
  rows["qvel"].append(np.asarray(state.pipeline_state.qvel))
  for a in actions:
    state = step(state, jp.broadcast_to(jp.asarray(a, jp.float32), (num_envs, 20)))
    rows["qpos"].append(np.asarray(state.pipeline_state.qpos))
    rows["qvel"].append(np.asarray(state.pipeline_state.qvel))
    rows["reward"].append(np.asarray(state.reward))
    rows["collisions"].append(np.asarray(state.metrics["collisions"]))
  info = state.info
  draw = {k: np.asarray(info[f"target_{k}"][0], np.float64) for k in ("mass", "inertia", "com")}
  return {k: np.stack(v).astype(np.float64) for k, v in rows.items()}, draw


def momentum_drift(rp, draw, qpos, qvel) -> dict:
  """Largest change of |P| (kg m/s) and |L| (kg m^2/s) over the rows, on the draw's target."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  d = mujoco.MjData(rp.model)
  p, l = [], []
  with replay.target_params(rp, draw):
    for q, v in zip(qpos, qvel):
      d.qpos[:], d.qvel[:] = q, v
      pi, li = replay.momentum(rp.model, d)
      p.append(pi)
      l.append(li)
  p, l = np.asarray(p), np.asarray(l)
  return {"linear": float(np.max(np.linalg.norm(p - p[0], axis=-1))),
          "angular": float(np.max(np.linalg.norm(l - l[0], axis=-1))),
          "linear_initial": float(np.linalg.norm(p[0])),
          "angular_initial": float(np.linalg.norm(l[0]))}


def c_rollout(rp, env, state_qvel0, draw, actions):
  """C MuJoCo's episode of env 0: same draw (initial target velocity read from MJX's reset)."""
  from detumble_jax import initial, replay  # pylint: disable=import-outside-toplevel
  idx = rp.idx
  # MJX reset's target velocity, as a draw: CoM velocity and rate in the world frame
  v_body = state_qvel0[idx.target_qvel]
  quat = np.asarray(env.mj_model.key_qpos[idx.keyframe][idx.target_qpos[3:7]], np.float64)
  from detumble_jax.arrays import free_body_velocity  # pylint: disable=import-outside-toplevel
  v0, w0 = free_body_velocity(v_body, quat, rp.nominal_ipos + draw["com"])
  tdraw = initial.TargetDraw(np.asarray(v0), np.asarray(w0), draw["mass"], draw["inertia"],
                             draw["com"])
  noise = np.zeros((len(actions) + 1, 6))
  return replay.run_episode(rp, tdraw, replay.open_loop(actions), noise, steps=len(actions)), tdraw


def parity(impl: str, steps: int, num_envs: int, wrench: bool) -> dict:
  """The figures of one implementation."""
  from detumble_jax import DetumbleEnv, default_config, replay  # pylint: disable=import-outside-toplevel
  cfg = default_config()
  cfg.solver.impl = impl
  env = DetumbleEnv(cfg)
  actions = actions_for(steps, wrench)
  rows, draw = mjx_rollout(env, actions, num_envs)
  rp = replay.Replayer(cfg)
  ep, tdraw = c_rollout(rp, env, rows["qvel"][0, 0], draw, actions)
  out = {"impl": env.impl, "steps": steps, "num_envs": num_envs, "wrench": wrench,
         "max_abs_dqpos": float(np.max(np.abs(rows["qpos"][:, 0] - ep["qpos"]))),
         "max_abs_dqvel": float(np.max(np.abs(rows["qvel"][:, 0] - ep["qvel"]))),
         "max_abs_dreward": float(np.max(np.abs(rows["reward"][:, 0] - ep["reward"]))),
         "max_abs_dcollisions": float(np.max(np.abs(rows["collisions"][:, 0] - ep["collisions"]))),
         "finite": bool(np.all(np.isfinite(rows["qvel"])))}
  if not wrench:
    out["momentum_drift_mjx"] = momentum_drift(rp, tdraw, rows["qpos"][:, 0], rows["qvel"][:, 0])
    out["momentum_drift_c"] = momentum_drift(rp, tdraw, ep["qpos"], ep["qvel"])
  return out


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  """Runs the parity check of each implementation and writes the JSON."""
  p = cli.Parser(prog="python -m tools.backend_parity", description=__doc__.split("\n")[0])
  p.add_argument("--impl", nargs="*", default=["jax", "warp"])
  p.add_argument("--steps", type=int, default=300, help="policy steps (4 physics steps each)")
  p.add_argument("--envs", type=int, default=64)
  p.add_argument("--out", default=None, help="JSON file (default: print only)")
  args = p.parse_args(argv)
  import jax  # pylint: disable=import-outside-toplevel
  from tools.bench import commit  # pylint: disable=import-outside-toplevel
  dev = jax.devices()[0]
  result = {"device": dev.device_kind, "platform": dev.platform, "commit": commit(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(), "runs": []}
  for impl in args.impl:
    for wrench in (False, True):
      result["runs"].append(parity(impl, args.steps, args.envs, wrench))
      print(json.dumps(result["runs"][-1]), flush=True)
  if args.out:
    pathlib.Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
