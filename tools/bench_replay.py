"""Benchmark of the CPU replayer: the episode engine against the reference loop, the physics
floor, and the wall time of the evaluator's two commands.

  python -m tools.bench_replay [--episodes 256] [--ref-episodes 32] [--workers W]
                               [--eval-episodes 1000] [--suite-episodes 100] [--out bench/]

In one process, on the shipped policy's protocol episodes (default_rng([0, i]), 15 s each):
  reference  episodes 0..R-1 through replay.run_episode, one at a time, half of them before
             the engine and half after (the machine's speed drifts);
  engine     episodes 0..N-1 through episodes.Engine (one block, --workers physics threads);
  floor      the engine's episodes again in mujoco.batch alone: their recorded controls, one
             call per policy step on all of them, no Python between the calls;
seconds per episode each (wall, and CPU of all threads), and the ratio reference / engine
(wall). Then the commands `python -m detumble_jax.eval --episodes E` and `... --suite
robustness --episodes S` run as subprocesses, their results into a temporary directory,
timed wall to wall and in CPU seconds (0 skips one). On a machine shared with other work
the CPU times are the steadier figures.
Writes bench/CPU-<model>-<cores>core-<date>-replay[-tag].json.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
  os.environ.setdefault(_var, "1")  # as eval sets them: the cores go to the physics threads

# pylint: disable=wrong-import-position
import datetime
import json
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from detumble_jax import cli
from detumble_jax.rundir import PROJECT_ROOT as ROOT, SHIPPED_CHECKPOINT as SHIPPED
from tools.bench import commit


def cpu_model() -> str:
  """The processor's model name (/proc/cpuinfo), or the platform's."""
  try:
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
      if line.startswith("model name"):
        return line.split(":", 1)[1].strip()
  except OSError:
    pass
  import platform  # pylint: disable=import-outside-toplevel
  return platform.processor() or "unknown"


def device_name() -> str:
  """CPU-<model>-<cores>core, as the JSON file name carries it."""
  model = "".join(c if c.isalnum() else "_" for c in cpu_model()).strip("_")
  return f"CPU-{model}-{os.cpu_count()}core"


def shipped():
  """The shipped policy's env config at level 1 and its policy."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  cfg = checkpoints.read_experiment(SHIPPED).env
  cfg.curriculum.fixed_level = 1.0
  return cfg, checkpoints.load_policy(SHIPPED)


def mj_step_us(rp, draw, n=2000) -> float:
  """Microseconds of one mj_step from a draw's initial state (a speed mark of the machine)."""
  import mujoco  # pylint: disable=import-outside-toplevel
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  with replay.target_params(rp, draw):
    replay.initial_state(rp, draw)
    t = time.perf_counter()
    for _ in range(n):
      mujoco.mj_step(rp.model, rp.data)
    return (time.perf_counter() - t) / n * 1e6


def reference(rp, pol, ix, steps) -> float:
  """Seconds per episode of replay.run_episode on the protocol's episodes ix."""
  from detumble_jax import episodes as episodes_lib, replay  # pylint: disable=import-outside-toplevel
  inputs = [episodes_lib.episode_inputs(rp, 0, i, steps) for i in ix]
  t = time.perf_counter()
  for draw, noise, flight in inputs:
    replay.run_episode(rp, draw, pol, noise, steps, flight)
  return (time.perf_counter() - t) / len(ix)


class ControlLog:
  """Physics.step that keeps every simulation's controls, (n, steps, nu), by policy step."""

  def __init__(self, step, n, steps, nu):
    self.step, self.ctrl, self.count = step, np.zeros((n, steps, nu)), np.zeros(n, int)

  def __call__(self, batch, ids, ctrl, out):
    self.ctrl[ids, self.count[ids]] = ctrl
    self.count[ids] += 1
    return self.step(batch, ids, ctrl, out)


def engine(cfg, pol, episodes, steps, workers):
  """(wall and CPU seconds per episode of episodes.Engine on the protocol's episodes
  0..episodes-1 in one block, the engine, the draws, their controls)."""
  from detumble_jax import episodes as episodes_lib  # pylint: disable=import-outside-toplevel
  eng = episodes_lib.Engine(cfg, workers)
  rp = eng.rp
  draws = [episodes_lib.episode_inputs(rp, 0, i, steps)[0] for i in range(episodes)]
  log = ControlLog(eng.physics.step, episodes, steps, rp.model.nu)
  eng.physics.step = log
  t, cpu = time.perf_counter(), time.process_time()
  for _ in episodes_lib.run(eng, lambda: pol, episodes, 0, steps, block=episodes,
                            show_progress=False):
    pass
  wall, cpu = (time.perf_counter() - t) / episodes, (time.process_time() - cpu) / episodes
  eng.physics.step = log.step
  done = np.maximum(log.count, 1)  # an episode stopped early holds its last controls
  for b in range(episodes):
    log.ctrl[b, done[b]:] = log.ctrl[b, done[b] - 1]
  return (wall, cpu), eng, draws, log.ctrl


def physics_floor(eng, draws, ctrl):
  """(wall, CPU) seconds per episode of the draws' substeps under ctrl (n, steps, nu) in
  mujoco.batch: one call of all simulations per policy step, on the engine's threads."""
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  phys, n = eng.physics, len(draws)
  batch = phys.batch(n)
  out = phys.outputs(n)
  with replay.quiet_warnings():
    phys.start(batch, draws)
    ids = np.arange(n)
    t, cpu = time.perf_counter(), time.process_time()
    for k in range(ctrl.shape[1]):
      phys.step(batch, ids, ctrl[:, k], out)
    return (time.perf_counter() - t) / n, (time.process_time() - cpu) / n


def timed_command(args):
  """(wall seconds, CPU seconds of all its threads) of `python -m detumble_jax.eval ARGS`
  (RuntimeError if it fails). On a loaded machine the CPU time is the steadier figure."""
  before = resource.getrusage(resource.RUSAGE_CHILDREN)
  t = time.perf_counter()
  run = subprocess.run([sys.executable, "-m", "detumble_jax.eval", *args], cwd=ROOT,
                       capture_output=True, text=True, check=False)
  wall = time.perf_counter() - t
  after = resource.getrusage(resource.RUSAGE_CHILDREN)
  if run.returncode != 0:
    raise RuntimeError(f"eval {' '.join(args)} failed:\n{run.stderr[-2000:]}")
  cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
  return wall, cpu


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  """Runs the benchmark and writes its JSON."""
  p = cli.Parser(prog="python -m tools.bench_replay")
  p.add_argument("--episodes", type=int, default=256, help="episodes of the engine (one block)")
  p.add_argument("--ref-episodes", type=int, default=32, help="episodes of run_episode")
  p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="physics threads")
  p.add_argument("--eval-episodes", type=int, default=1000, help="eval's --episodes (0: skip)")
  p.add_argument("--suite-episodes", type=int, default=100,
                 help="the robustness suite's --episodes (0: skip)")
  p.add_argument("--out", default="bench")
  p.add_argument("--tag", default="", help="suffix of the JSON file name (a variant's name)")
  args = p.parse_args(argv)
  if args.ref_episodes < 2 or args.episodes < 1:
    p.error("--ref-episodes must be >= 2 (half before the engine, half after), --episodes >= 1")
  from detumble_jax import replay  # pylint: disable=import-outside-toplevel
  import mujoco  # pylint: disable=import-outside-toplevel
  cfg, pol = shipped()
  steps = cfg.timing.episode_steps
  rp = replay.Replayer(cfg)
  from detumble_jax import episodes as episodes_lib  # pylint: disable=import-outside-toplevel
  result = {"device": device_name(), "cpu": cpu_model(), "cores": os.cpu_count(),
            "commit": commit(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "mujoco": mujoco.__version__, "numpy": np.__version__, "workers": args.workers,
            "steps": steps, "load_average_start": list(os.getloadavg())}
  result["mj_step_us"] = mj_step_us(rp, episodes_lib.episode_inputs(rp, 0, 0, steps)[0])
  half = args.ref_episodes // 2
  before = reference(rp, pol, range(half), steps)
  (wall, cpu), eng, draws, ctrl = engine(cfg, pol, args.episodes, steps, args.workers)
  after = reference(rp, pol, range(half, args.ref_episodes), steps)
  with eng:
    result["reference_episodes"] = args.ref_episodes
    result["reference_s_per_episode_before_after"] = [before, after]
    result["reference_s_per_episode"] = (half * before + (args.ref_episodes - half) * after) \
        / args.ref_episodes
    result["engine_episodes"] = args.episodes
    result["engine_s_per_episode"], result["engine_cpu_s_per_episode"] = wall, cpu
    result["ratio"] = result["reference_s_per_episode"] / wall
    (result["physics_floor_s_per_episode"],
     result["physics_floor_cpu_s_per_episode"]) = physics_floor(eng, draws, ctrl)
  print(json.dumps(result), flush=True)
  with tempfile.TemporaryDirectory() as tmp:
    if args.eval_episodes:
      result["eval_episodes"] = args.eval_episodes
      result["eval_wall_s"], result["eval_cpu_s"] = timed_command(
          ["--episodes", str(args.eval_episodes), "--out", f"{tmp}/eval"])
      summary = json.loads(pathlib.Path(f"{tmp}/eval/eval.json").read_text())
      result["eval_episodes_wall_s"] = summary["episodes_wall_s"]
    if args.suite_episodes:
      result["suite_episodes_per_run"] = args.suite_episodes
      result["suite_wall_s"], result["suite_cpu_s"] = timed_command(
          ["--suite", "robustness", "--episodes", str(args.suite_episodes),
           "--out", f"{tmp}/suite"])
  result["load_average_end"] = list(os.getloadavg())
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  tag = f"-{args.tag}" if args.tag else ""
  name = out / f"{result['device']}-{datetime.date.today().isoformat()}-replay{tag}.json"
  name.write_text(json.dumps(result, indent=2))
  print(json.dumps(result, indent=2))
  print(f"wrote {name}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
