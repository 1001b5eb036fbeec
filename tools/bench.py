"""Benchmark: physics steps/s of jit(vmap(env.step)), end-to-end PPO env-steps/s, compile time.

  python -m tools.bench [--impl jax warp] [--envs 4096 16384 32768] [--ppo-envs 16384]
                        [--out bench/]
Each MJX implementation (env.solver.impl) is measured in the same process, one after the
other. Writes bench/<device>-<date>.json with the device, commit, date and every figure.
"""

import datetime
import json
import os
import pathlib
import subprocess
import sys
import time

from detumble_jax import cli


def commit() -> str:
  """The git commit of the working tree (with -dirty), or $DETUMBLE_COMMIT where git has none."""
  if os.environ.get("DETUMBLE_COMMIT"):
    return os.environ["DETUMBLE_COMMIT"]
  try:
    out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"],
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()
  except (OSError, subprocess.CalledProcessError):
    return "unknown"


def bench_physics(env, num_envs: int, steps: int) -> dict:
  """Policy and physics steps/s of a scanned jit(vmap(env.step)) with random actions."""
  import jax  # pylint: disable=import-outside-toplevel
  from jax import numpy as jp  # pylint: disable=import-outside-toplevel

  reset = jax.jit(jax.vmap(env.reset))

  @jax.jit
  def rollout(state, key):
    def body(s, k):
      a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
      return jax.vmap(env.step)(s, a), ()
    s, _ = jax.lax.scan(body, state, jax.random.split(key, steps))
    return s

  state = reset(jax.random.split(jax.random.PRNGKey(0), num_envs))
  t = time.time()
  compiled = rollout.lower(state, jax.random.PRNGKey(1)).compile()
  compile_s = time.time() - t
  jax.block_until_ready(compiled(state, jax.random.PRNGKey(2)))  # warm-up
  t = time.time()
  out = compiled(state, jax.random.PRNGKey(3))
  jax.block_until_ready(out.obs)
  run_s = time.time() - t
  policy_sps = num_envs * steps / run_s
  return {"num_envs": num_envs, "policy_steps_per_s": policy_sps,
          "physics_steps_per_s": policy_sps * env.config.timing.substeps,
          "compile_s": compile_s, "finite": bool(jp.all(jp.isfinite(out.obs)))}


def env_steps_per_training_step(p) -> int:
  """Env steps of one Brax PPO training step: batch_size x num_minibatches unrolls."""
  return p.batch_size * p.num_minibatches * p.unroll_length


def bench_ppo(num_envs: int, iterations: int, overrides) -> dict:
  """End-to-end PPO env-steps/s (steady epochs) and time to the first training step."""
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  from experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import compat, experiment, train  # pylint: disable=import-outside-toplevel

  cfg = registry.load("paper")
  p = cfg.ppo
  p.num_envs, p.batch_size = num_envs, num_envs // p.num_minibatches
  for o in overrides:
    experiment.apply_override(cfg, o)
  per_iter = env_steps_per_training_step(p)
  p.num_timesteps = per_iter * iterations
  train.schedule(cfg, 0)
  stamps = []
  t0 = time.time()
  with compat.compile_once():  # as train.train_with_brax runs it, training-episode logging included
    ppo.train(num_timesteps=p.num_timesteps, num_evals=iterations + 1, run_evals=False,
              log_training_metrics=cfg.run.log_training_metrics, training_metrics_steps=per_iter,
              progress_fn=lambda step, m: stamps.append((time.time() - t0, step, dict(m))),
              **train.ppo_train_args(cfg))
  sps = [float(m["training/sps"]) for _, _, m in stamps if "training/sps" in m]
  steady = sps[len(sps) // 2:]  # the later half: the first epoch includes the compile
  return {"num_envs": num_envs, "iterations": iterations, "env_steps_per_iteration": per_iter,
          "first_epoch_wall_s": stamps[0][0] if stamps else None,
          "env_steps_per_s": sum(steady) / len(steady) if steady else None,
          "env_steps_per_s_each_epoch": sps, "overrides": list(overrides),
          "log_training_metrics": bool(cfg.run.log_training_metrics)}


def bench_episode_logging(cfg, repeats: int = 20) -> dict:
  """Host time of Brax's training-episode logger on one training step's episode metrics.

  With ppo log_training_metrics, Brax's training step hands every (unroll x envs) episode
  metric to this host callback; the accelerator waits for the copy and for this time.
  """
  import numpy as np  # pylint: disable=import-outside-toplevel
  from brax.training import logger  # pylint: disable=import-outside-toplevel
  from detumble_jax.env import METRIC_KEYS  # pylint: disable=import-outside-toplevel
  p = cfg.ppo
  shape = (env_steps_per_training_step(p) // p.num_envs, p.num_envs)
  rng = np.random.default_rng(0)
  metrics = {k: rng.random(shape, dtype=np.float32)
             for k in ("sum_reward", "length", *METRIC_KEYS)}
  dones = (rng.random(shape) < 1.0 / cfg.env.timing.episode_steps).astype(np.float32)
  agg = logger.EpisodeMetricsLogger(steps_between_logging=2**62, progress_fn=None)
  agg.update_episode_metrics(metrics, dones, {})  # warm-up
  t = time.time()
  for _ in range(repeats):
    agg.update_episode_metrics(metrics, dones, {})
  return {"host_ms_per_training_step": (time.time() - t) / repeats * 1e3,
          "bytes_per_training_step": int(sum(v.nbytes for v in metrics.values())),
          "num_envs": p.num_envs, "steps_per_env": shape[0], "metrics": len(metrics)}


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  """Runs the benchmark and writes its JSON."""
  p = cli.Parser(prog="python -m tools.bench")
  p.add_argument("--impl", nargs="*", default=None,
                 help="MJX implementations (solver.impl); default warp and jax where Warp "
                      "runs (a CUDA GPU with warp-lang), else jax")
  p.add_argument("--envs", type=int, nargs="*", default=[4096, 16384, 32768])
  p.add_argument("--physics-steps", type=int, default=100, help="policy steps per timing")
  p.add_argument("--ppo-envs", type=int, nargs="*", default=[16384])
  p.add_argument("--ppo-iterations", type=int, default=4)
  p.add_argument("--set", dest="overrides", action="append", default=[])
  p.add_argument("--out", default="bench")
  p.add_argument("--tag", default="", help="suffix of the JSON file name (a variant's name)")
  args = p.parse_args(argv)
  import jax  # pylint: disable=import-outside-toplevel
  import detumble_jax  # pylint: disable=import-outside-toplevel
  from experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import experiment, train  # pylint: disable=import-outside-toplevel
  train.set_gpu_xla_flags()
  train.enable_compile_cache()
  from detumble_jax import backend  # pylint: disable=import-outside-toplevel
  if args.impl is None:
    args.impl = ["warp", "jax"] if backend.resolve("auto") == "warp" else ["jax"]
  dev = jax.devices()[0]
  cfg = registry.load("paper")
  for o in args.overrides:
    experiment.apply_override(cfg, o)
  result = {"device": dev.device_kind, "platform": dev.platform, "device_count": jax.device_count(),
            "commit": commit(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "overrides": list(args.overrides), "backends": {}}
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  tag = f"-{args.tag}" if args.tag else ""
  name = f"{dev.device_kind.replace(' ', '_')}-{datetime.date.today().isoformat()}{tag}.json"
  result["episode_logging"] = bench_episode_logging(cfg)
  print(json.dumps(result["episode_logging"]), flush=True)
  for impl in args.impl:
    overrides = [*args.overrides, f"env.solver.impl={impl}"]
    cfg.env.solver.impl = impl
    t = time.time()
    env = detumble_jax.DetumbleEnv(cfg.env)
    run = result["backends"][env.impl] = {"env_build_s": time.time() - t, "physics": [], "ppo": []}
    for n in args.envs:
      run["physics"].append(bench_physics(env, n, args.physics_steps))
      print(json.dumps({"impl": env.impl, **run["physics"][-1]}), flush=True)
      (out / name).write_text(json.dumps(result, indent=2))
    for n in args.ppo_envs:
      run["ppo"].append(bench_ppo(n, args.ppo_iterations, overrides))
      print(json.dumps({"impl": env.impl, **run["ppo"][-1]}), flush=True)
      (out / name).write_text(json.dumps(result, indent=2))
  (out / name).write_text(json.dumps(result, indent=2))
  print(f"wrote {out / name}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
