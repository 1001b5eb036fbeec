"""Benchmark: physics steps/s of jit(vmap(env.step)), end-to-end PPO env-steps/s, compile time.

  python -m tools.bench [--exp paper] [--impl jax warp] [--envs 4096 16384 32768]
                        [--ppo-envs 16384] [--split] [--ppo-variant KEY=VALUE,...] [--out bench/]
Each MJX implementation (env.solver.impl) is measured in the same process, one after the
other. Writes bench/<device>-<date>.json with the device, commit, date and every figure.

--split: the wall of PPO's training step split into rollout (env steps and policy inference)
and update (normaliser update and the SGD epochs), from a JAX profiler trace of the last
training steps of the PPO measurement and XLA's dump of the programs it compiles, and the
cost of one in-run evaluation (`split` in each PPO entry; split_from_trace says how). It
compiles without a compile cache unless $JAX_COMPILATION_CACHE_DIR names one. --ppo-variant:
the PPO measurement again with more overrides (a switch of detumble_jax.switches, say), in
the same process.
"""

import contextlib
import datetime
import functools
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time

from detumble_jax import cli

SCOPE_PREFIX = "bench_"  # the named scopes put around Brax's functions (named_pieces)
# (module, function, piece) of the Brax functions whose ops a trace attributes by name
PIECES = (("brax.training.acting", "generate_unroll", "rollout"),
          ("brax.training.acme.running_statistics", "update", "normalizer"),
          ("brax.training.agents.ppo.losses", "compute_ppo_loss", "loss"))
UPDATE_PIECES = ("normalizer", "loss", "update_other")  # the update: all but the rollout
# HLO ops whose trace events enclose other ops' events (XLA:CPU times a loop and its body)
CONTROL_FLOW = ("while", "conditional", "call")
MIN_SPLIT_ITERATIONS = 3  # the compile's epoch, a warm one, the traced one
TOP_OPS = 15  # the split lists the ops that took the most time
# a GPU trace's lines that summarise others (a module's whole run, steps, frameworks)
SUMMARY_LINES = ("Module", "Step", "Framework", "Source", "TensorFlow", "Name Scope")
HLO_DUMP_ENV = "DETUMBLE_BENCH_HLO_DUMP"  # where main has XLA dump the programs' HLO
# the programs XLA dumps: Brax's pmapped training epoch (JAX names it _fun or after the function)
DUMP_MODULES = "_fun|training_epoch|pmap"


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


def scoped(fn, name: str):
  """fn traced under jax.named_scope(name): its ops' HLO metadata carry the name."""
  import jax  # pylint: disable=import-outside-toplevel

  @functools.wraps(fn)
  def named(*args, **kwargs):
    with jax.named_scope(name):
      return fn(*args, **kwargs)
  return named


@contextlib.contextmanager
def named_pieces():
  """Within: the Brax functions of PIECES trace under the named scopes SCOPE_PREFIX + piece.

  Brax's ppo.train calls each through its module (acting.generate_unroll, ...), so that
  the training program's ops say which piece they belong to; names change no arithmetic.
  """
  import importlib  # pylint: disable=import-outside-toplevel
  saved = [(importlib.import_module(m), f) for m, f, _ in PIECES]
  saved = [(module, f, getattr(module, f)) for module, f in saved]
  for (module, f, fn), (_, _, piece) in zip(saved, PIECES):
    setattr(module, f, scoped(fn, SCOPE_PREFIX + piece))
  try:
    yield
  finally:
    for module, f, fn in saved:
      setattr(module, f, fn)


def bench_ppo(num_envs: int, iterations: int, overrides, exp: str = "paper",
              split: bool = False, evaluate: bool = True) -> dict:
  """End-to-end PPO env-steps/s (steady epochs, the traced one left out) and time to the
  first training step; with split, the split of the last training step's wall
  (split_from_trace) and, with evaluate, an evaluation's cost (bench_evaluation)."""
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  from detumble_jax.experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import compat, experiment, switches, train  # pylint: disable=import-outside-toplevel

  cfg = registry.load(exp)
  p = cfg.ppo
  p.num_envs, p.batch_size = num_envs, num_envs // p.num_minibatches
  for o in overrides:
    experiment.apply_override(cfg, o)
  per_iter = env_steps_per_training_step(p)
  run_iterations = p.num_timesteps // per_iter  # a full run's, for the evaluations' share
  p.num_timesteps = per_iter * iterations
  # the trace holds the last epoch (one training step): the first compiles, one more warms up
  profile_after = iterations - 1 if split else None
  if split and iterations < MIN_SPLIT_ITERATIONS:
    raise ValueError(f"--split needs --ppo-iterations {MIN_SPLIT_ITERATIONS} or more")
  trace_dir = tempfile.mkdtemp(prefix="detumble-bench-trace-") if split else None
  dump_dir = os.environ.get(HLO_DUMP_ENV)
  if split and dump_dir:  # this run's programs only (a variant's share their names)
    for path in pathlib.Path(dump_dir).iterdir():
      if path.is_file():
        path.unlink()
  stamps = []
  trace_error = []  # a profiler that fails leaves the rest of the benchmark standing
  t0 = time.time()

  def progress(step, m):
    stamps.append((time.time() - t0, step, dict(m)))
    try:
      if len(stamps) == profile_after:
        jax.profiler.start_trace(trace_dir)
      elif split and len(stamps) == iterations and not trace_error:
        jax.profiler.stop_trace()
    except Exception as e:  # pylint: disable=broad-except
      trace_error.append(f"{type(e).__name__}: {e}")

  # as train.train_with_brax runs it, training-episode logging included
  names = named_pieces() if split else contextlib.nullcontext()
  with train.frozen_heap(), compat.compile_once(), switches.applied(cfg), names:
    make_policy, params, _ = ppo.train(
        num_timesteps=p.num_timesteps, num_evals=iterations + 1, run_evals=False,
        log_training_metrics=cfg.run.log_training_metrics, training_metrics_steps=per_iter,
        progress_fn=progress, **train.ppo_train_args(cfg))
  sps = [float(m["training/sps"]) for _, _, m in stamps if "training/sps" in m]
  # the later half (the first epoch includes the compile), without the traced epoch
  steady = sps[len(sps) // 2:profile_after] or sps[len(sps) // 2:]
  out = {"num_envs": num_envs, "iterations": iterations, "env_steps_per_iteration": per_iter,
         "first_epoch_wall_s": stamps[0][0] if stamps else None,
         "env_steps_per_s": sum(steady) / len(steady) if steady else None,
         "env_steps_per_s_each_epoch": sps, "overrides": list(overrides),
         "log_training_metrics": bool(cfg.run.log_training_metrics),
         "switches": {"network.matmul_precision": switches.matmul_precision(cfg.network),
                      "run.unroll_gae": switches.unroll_gae(cfg)}}
  if split:
    epoch_walls = [per_iter / v for v in sps[profile_after:]]
    try:
      if trace_error:
        raise RuntimeError(trace_error[0])
      out["split"] = split_from_trace(trace_dir, dump_dir, epoch_walls)
    except Exception as e:  # pylint: disable=broad-except
      out["split"] = {"error": f"{type(e).__name__}: {e}"}
    shutil.rmtree(trace_dir, ignore_errors=True)
    if evaluate:
      out["split"]["evaluation"] = bench_evaluation(cfg, make_policy, params, run_iterations)
    out["split"].update(wall_shares(out["split"], per_iter))
  return out


def bench_evaluation(cfg, make_policy, params, run_iterations: int, repeats: int = 2) -> dict:
  """Wall of one in-run evaluation (runlog.make_evaluator, as train.Recorder builds it) after
  its compile, and its cost per training step of a full run (num_evals - 1 evaluations)."""
  from detumble_jax import runlog, train  # pylint: disable=import-outside-toplevel
  from detumble_jax.env import DetumbleEnv  # pylint: disable=import-outside-toplevel
  p = cfg.ppo
  t = time.time()
  evaluator = runlog.make_evaluator(cfg, DetumbleEnv(train.eval_env_config(cfg)), make_policy)
  evaluator.run_evaluation(params, {})
  first = time.time() - t
  walls = []
  for _ in range(repeats):
    t = time.time()
    evaluator.run_evaluation(params, {})
    walls.append(time.time() - t)
  per_eval = min(walls)
  evaluations = max(p.num_evals - 1, 1)
  return {"method": "wall clock of runlog.make_evaluator's run_evaluation, the fastest of "
                    f"{repeats} after a first call that compiles",
          "num_eval_envs": p.num_eval_envs, "episode_steps": cfg.env.timing.episode_steps,
          "first_call_s": first, "s_per_evaluation": per_eval, "each_s": walls,
          "evaluations_per_run": evaluations, "training_steps_per_run": run_iterations,
          "s_per_training_step": per_eval * evaluations / max(run_iterations, 1)}


def wall_shares(split: dict, per_iter: int) -> dict:
  """The split as fractions of a training step's wall, the evaluations' share added on."""
  wall = split.get("wall_s_per_training_step")
  if not wall:
    return {}
  step_s = split["epoch_wall_s_per_training_step"]
  rollout = wall["rollout"]
  update = sum(wall[k] for k in UPDATE_PIECES)
  evaluation = split.get("evaluation", {}).get("s_per_training_step", 0.0)
  total = step_s + evaluation
  return {"share_of_wall": {"rollout": rollout / total, "update": update / total,
                            "evaluation": evaluation / total,
                            "rest": max(total - rollout - update - evaluation, 0.0) / total},
          "rollout_env_steps_per_s": per_iter / rollout if rollout > 0 else None}


def hlo_ops(dump_dir) -> tuple:
  """{(program id, instruction): (opcode, op_name)} of every after-optimizations HLO text
  that XLA dumped into dump_dir (--xla_dump_to), and {program id: module name}."""
  ops, names = {}, {}
  if not dump_dir:
    return ops, names
  line_re = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
  for path in sorted(pathlib.Path(dump_dir).glob("module_*after_optimizations.txt")):
    number, module = path.name.split(".")[:2]  # module_0012.<name>.<backend>_after_...
    program = int(number.split("_")[1])
    names[program] = module
    for line in path.read_text().splitlines():
      m = line_re.match(line)
      if not m:
        continue
      op_name = re.search(r'op_name="([^"]*)"', line)
      ops[(program, m.group(1))] = (hlo_opcode(m.group(2)), op_name.group(1) if op_name else "")
  return ops, names


def hlo_opcode(rhs: str) -> str:
  """The opcode of an HLO instruction's right-hand side ('f32[2]{0} add(...)' -> 'add')."""
  i = 0
  if rhs.startswith("("):  # a tuple shape, which may nest
    depth = 0
    for i, c in enumerate(rhs):
      depth += (c == "(") - (c == ")")
      if depth == 0:
        break
    i += 1
  else:
    i = rhs.find(" ")
  m = re.match(r"\s*([\w\-]+)\(", rhs[i:])
  return m.group(1) if m else ""


def piece_of(op_name: str) -> str:
  """The piece (PIECES) an op belongs to by its name stack, else update_other."""
  tokens = set(re.findall(r"[\w.\-]+", op_name))
  for _, _, piece in PIECES:
    if SCOPE_PREFIX + piece in tokens:
      return piece
  return "update_other"


def trace_events(trace_dir) -> list:
  """[(start_ns, end_ns, module, program id, instruction, run)] of the XLA ops in a profiler
  trace: the GPU's kernels and copies where the trace has a GPU, else the CPU's op events."""
  from jax.profiler import ProfileData  # pylint: disable=import-outside-toplevel
  events = []
  for path in pathlib.Path(trace_dir).rglob("*.xplane.pb"):
    planes = list(ProfileData.from_file(str(path)).planes)
    device = [pl for pl in planes if pl.name.startswith("/device:GPU")]
    for plane in device or planes:
      summary = lambda ln: device and any(w in ln.name for w in SUMMARY_LINES)
      for line in [ln for ln in plane.lines if not summary(ln)]:
        for e in line.events:
          stats = dict(e.stats)
          if "hlo_op" not in stats and not device:
            continue
          events.append((e.start_ns, e.end_ns, stats.get("hlo_module", ""),
                         stats.get("program_id"), stats.get("hlo_op", e.name),
                         stats.get("run_id")))
  return events


def split_from_trace(trace_dir, dump_dir, epoch_walls) -> dict:
  """The training program's wall per piece, from a profiler trace and XLA's HLO dump.

  Each op event of the training program (the program whose ops carry the named scopes) is
  the piece its name stack names; an op the dump does not name takes the piece of the named
  ops before and after it when they agree. Within each run of the program the events are
  swept in time order: each adds its time not yet covered by an earlier event (busy) and
  the idle time before it (the launch and the host's waits), so the pieces' walls add up to
  the program's wall from its first op to its last.
  """
  ops, names = hlo_ops(dump_dir)
  if not ops:
    return {"error": "XLA dumped no program: a program that a compile cache "
                     "($JAX_COMPILATION_CACHE_DIR) holds is loaded, not compiled, so not dumped"}
  events = trace_events(trace_dir)
  programs = {prog for (prog, _), (_, name) in ops.items() if SCOPE_PREFIX + "rollout" in name}
  by_module = {names[prog]: prog for prog in programs}  # for events without a program id
  by_kernel = {}  # a GPU kernel's name is its fusion's, '.' written as '_'
  for (prog, inst), v in ops.items():
    by_kernel.setdefault((prog, inst.replace(".", "_")), v)
  named, pieces = [], []
  for start, end, module, prog, inst, run in sorted(events, key=lambda e: e[:2]):
    prog = prog if prog in programs else by_module.get(module)  # ids may differ: by name
    if prog not in programs:
      continue
    found = ops.get((prog, inst)) or by_kernel.get((prog, inst))
    if found and found[0] in CONTROL_FLOW:
      continue
    named.append((start, end, (prog, run), found[1] if found else inst))
    pieces.append(piece_of(found[1]) if found else None)
  if not named:
    return {"error": "no op of the training program in the trace", "events": len(events),
            "training_programs": sorted(names[p] for p in programs), "dumped_ops": len(ops),
            "trace_modules": sorted({e[2] for e in events})[:20]}
  filled = fill_pieces(pieces)
  wall, busy = sweep([e[:3] for e in named], filled)
  n = max(len(epoch_walls), 1)
  total = sum(wall.values())
  return {"method": "jax.profiler trace of the last training step of this PPO run (Brax's "
                    "own training program), its ops attributed by the named scopes "
                    "put around Brax's acting.generate_unroll (rollout), "
                    "running_statistics.update (normalizer) and losses.compute_ppo_loss "
                    "(loss, its gradient included); update_other is the rest of the "
                    "program (Adam, the adaptive learning rate, minibatch shuffling, metrics); "
                    "idle time goes to the op after it",
          "profiled_training_steps": len(epoch_walls),
          "epoch_wall_s": epoch_walls,
          "epoch_wall_s_per_training_step": sum(epoch_walls) / n,
          "program_wall_s_per_training_step": total / n,
          "wall_s_per_training_step": {k: v / n for k, v in wall.items()},
          "busy_s_per_training_step": {k: v / n for k, v in busy.items()},
          "events": len(named), "unnamed_events": pieces.count(None),
          "unattributed_events": filled.count(None),
          "training_programs": sorted(names[p] for p in programs),
          "top_ops": top_ops(named, filled, n)}


def top_ops(named, pieces, n: int, count: int = TOP_OPS) -> list:
  """The ops that took the most time per training step: [piece, JAX op name (the trace's
  op name where the dump has none), s, events], their events' durations summed."""
  total = {}
  for (start, end, _, name), piece in zip(named, pieces):
    key = (piece or "unattributed", name)
    s, k = total.get(key, (0.0, 0))
    total[key] = (s + (end - start) * 1e-9, k + 1)
  rows = sorted(total.items(), key=lambda kv: -kv[1][0])[:count]
  return [[piece, name, s / n, k // n] for (piece, name), (s, k) in rows]


def fill_pieces(pieces) -> list:
  """Each None (an unnamed op) replaced by the piece of the nearest named ops before and
  after it where the two agree (a training step runs its pieces one after another)."""
  out = list(pieces)
  prev = [None] * len(out)
  last = None
  for i, p in enumerate(out):
    last = p if p is not None else last
    prev[i] = last
  nxt = None
  for i in range(len(out) - 1, -1, -1):
    if pieces[i] is not None:
      nxt = pieces[i]
    elif prev[i] == nxt:
      out[i] = nxt
  return out


def sweep(events, pieces):
  """({piece: wall s}, {piece: busy s}) of time-sorted (start ns, end ns, run) events, each
  run of the program on its own clock."""
  keys = ("rollout", *UPDATE_PIECES, "unattributed")
  wall, busy = dict.fromkeys(keys, 0.0), dict.fromkeys(keys, 0.0)
  covered = {}  # run -> the latest end so far (ns)
  for (start, end, run), piece in zip(events, pieces):
    piece = piece or "unattributed"
    if run not in covered:  # a run's first op: what came before it is not this program's
      covered[run] = start
    c = covered[run]
    new = max(0.0, end - max(start, c))
    busy[piece] += new * 1e-9
    wall[piece] += (new + max(0.0, start - c)) * 1e-9
    covered[run] = max(c, end)
  return wall, busy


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
  p.add_argument("--exp", default="paper", help="experiment (experiments.REGISTRY)")
  p.add_argument("--impl", nargs="*", default=None,
                 help="MJX implementations (solver.impl); default warp and jax where Warp "
                      "runs (a CUDA GPU with warp-lang), else jax")
  p.add_argument("--envs", type=int, nargs="*", default=[4096, 16384, 32768])
  p.add_argument("--physics-steps", type=int, default=100, help="policy steps per timing")
  p.add_argument("--ppo-envs", type=int, nargs="*", default=[16384])
  p.add_argument("--ppo-iterations", type=int, default=4)
  p.add_argument("--split", action="store_true",
                 help="split PPO's training step into rollout, update and evaluation "
                      f"(a profiler trace; needs --ppo-iterations {MIN_SPLIT_ITERATIONS}+)")
  p.add_argument("--ppo-variant", dest="variants", action="append", default=[],
                 metavar="KEY=VALUE[,KEY=VALUE]",
                 help="the PPO measurement again with these overrides too (repeatable)")
  p.add_argument("--set", dest="overrides", action="append", default=[])
  p.add_argument("--out", default="bench")
  p.add_argument("--tag", default="", help="suffix of the JSON file name (a variant's name)")
  args = p.parse_args(argv)
  if args.split and args.ppo_iterations < MIN_SPLIT_ITERATIONS:
    p.error(f"--split needs --ppo-iterations {MIN_SPLIT_ITERATIONS} or more")
  import jax  # pylint: disable=import-outside-toplevel
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  train.set_gpu_xla_flags()
  dump = None
  if args.split:  # the trace names XLA's ops; the dump says which JAX op each one is
    dump = os.environ[HLO_DUMP_ENV] = tempfile.mkdtemp(prefix="detumble-bench-hlo-")
    os.environ["XLA_FLAGS"] += (f" --xla_dump_to={dump} --xla_dump_hlo_as_text"
                                f" --xla_dump_hlo_module_re={DUMP_MODULES}")
    # A program loaded from a compile cache is not compiled, so never dumped: no cache
    # unless $JAX_COMPILATION_CACHE_DIR names one (the test suite's: it loads the smoke run's
    # evaluation; a split's training programs, one training step an epoch, are its own).
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
      jax.config.update("jax_enable_compilation_cache", False)
  try:
    return measure(args)
  finally:
    if dump:
      shutil.rmtree(dump, ignore_errors=True)


def measure(args) -> int:
  """Runs the measurements of main's arguments; writes the JSON as each figure comes."""
  import jax  # pylint: disable=import-outside-toplevel
  import detumble_jax  # pylint: disable=import-outside-toplevel
  from detumble_jax.experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import caches, experiment, train  # pylint: disable=import-outside-toplevel
  train.set_gpu_xla_flags()
  if not args.split:  # --split compiles every program anew (main)
    caches.enable_xla(jax, jax.default_backend())
  caches.configure_warp(verbose=False)  # before the first env starts Warp
  from detumble_jax import backend  # pylint: disable=import-outside-toplevel
  if args.impl is None:
    args.impl = ["warp", "jax"] if backend.resolve("auto") == "warp" else ["jax"]
  dev = jax.devices()[0]
  variants = [v.split(",") for v in args.variants]
  try:  # bad overrides fail here, before anything is measured
    cfg = registry.load(args.exp)
    for o in args.overrides:
      experiment.apply_override(cfg, o)
    for v in variants:
      check = registry.load(args.exp)
      for o in [*args.overrides, *v]:
        experiment.apply_override(check, o)
      experiment.validate(check)
  except KeyError as e:
    return failed(f"error: {e.args[0]}")
  except experiment.ConfigError as e:
    return failed(f"error: {e}")
  result = {"device": dev.device_kind, "platform": dev.platform, "device_count": jax.device_count(),
            "commit": commit(), "date": datetime.datetime.now(datetime.timezone.utc).isoformat(),
            "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "exp": args.exp, "overrides": list(args.overrides), "backends": {}}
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
      for extra in [[], *variants]:  # the evaluation's cost once, with the base
        run["ppo"].append(bench_ppo(n, args.ppo_iterations, [*overrides, *extra], args.exp,
                                    args.split, evaluate=not extra))
        against_env_alone(run["ppo"][-1], run["physics"])
        print(json.dumps({"impl": env.impl, **run["ppo"][-1]}), flush=True)
        (out / name).write_text(json.dumps(result, indent=2))
  (out / name).write_text(json.dumps(result, indent=2))
  print(f"wrote {out / name}")
  return 0


def against_env_alone(ppo: dict, physics: list) -> None:
  """Adds to a PPO entry its rate over the environment alone's at its env count, where the
  physics measurement has that count, and the environment alone's wall per training step."""
  alone = {r["num_envs"]: r["policy_steps_per_s"] for r in physics}.get(ppo["num_envs"])
  if not alone:
    return
  if ppo["env_steps_per_s"]:
    ppo["over_env_alone"] = ppo["env_steps_per_s"] / alone
  if "wall_s_per_training_step" in ppo.get("split", {}):
    ppo["split"]["env_alone_s_per_training_step"] = ppo["env_steps_per_iteration"] / alone


def failed(line: str) -> int:
  """Prints one error line; exit code 2."""
  print(line, file=sys.stderr)
  return 2


if __name__ == "__main__":
  sys.exit(main())
