"""Train a detumbling policy with Brax PPO; Orbax checkpoints, resume, metrics and a curve.

  python -m detumble_jax.train --exp paper [--out DIR] [--seed S] [--resume RUN_DIR]
                               [--set key=value ...]
                               [--coordinator HOST:PORT --num-processes N --process-id I]

One process owns a run directory at a time (rundir.locked). Everything that can be checked
(the config, the scene, the split of the envs over the devices, on --resume the checkpoint's
network) is checked before anything is written. --resume continues from the newest checkpoint
that restores with finite parameters. Brax's PPO shards the envs over every local device;
with the distributed flags (detumble_jax.distributed) over several processes, of which
process 0 alone reads and writes the run directory.
"""

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from typing import NamedTuple, Optional

from detumble_jax import logging_tb, policy, runlog, task

# Triton GEMM off: 1.04x (H100) and 1.05x (H200) PPO env steps/s (bench/README.md).
GPU_XLA_FLAGS = ("--xla_gpu_triton_gemm_any=False",)
# The paper experiment's PPO on a CPU, env steps/s end to end: tools.bench at 256 envs on a
# 2-core machine (bench/CPU-AMD_EPYC-2core-2026-12-23-ppo.json). A run on the CPU whose
# budget would take longer than CPU_NOTICE_S at this rate is told so at its start.
CPU_PPO_ENV_STEPS_PER_S = 1331.0
CPU_PPO_SOURCE = "bench/CPU-AMD_EPYC-2core-2026-12-23-ppo.json"
CPU_NOTICE_S = 600.0


def parse_args(argv):
  """Command-line arguments; cli.UsageError for bad ones."""
  from detumble_jax import cli, distributed  # pylint: disable=import-outside-toplevel
  p = cli.Parser(prog="python -m detumble_jax.train", description=__doc__.split("\n")[0])
  p.add_argument("--exp", default="paper", help="experiment name (experiments.REGISTRY)")
  p.add_argument("--out", default=None, help="run directory (default runs/<exp>-<timestamp>)")
  p.add_argument("--seed", type=int, default=None, help="PPO seed (overrides ppo.seed)")
  p.add_argument("--resume", default=None,
                 help="run directory to continue from its newest intact checkpoint")
  p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config value by dotted name, e.g. ppo.learning_rate=1e-3")
  p.add_argument("--quiet", action="store_true", help="no progress lines")
  p.add_argument("--verbose", action="store_true",
                 help="Warp's module-load lines too (MJX-Warp prints one per module)")
  p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                 help="several processes: process 0's address and a free port "
                      "(default $JAX_COORDINATOR_ADDRESS)")
  p.add_argument("--num-processes", type=int, default=None, metavar="N",
                 help="several processes: how many (default $JAX_NUM_PROCESSES)")
  p.add_argument("--process-id", type=int, default=None, metavar="I",
                 help="several processes: this one's id, 0 to N-1; 0 writes the run "
                      "(default $JAX_PROCESS_ID)")
  p.add_argument("--coordinator-timeout", type=float, default=distributed.CONNECT_TIMEOUT_S,
                 metavar="S", help="several processes: seconds to wait for every process to "
                                   "connect to the coordinator (default %(default)g)")
  args = p.parse_args(argv)
  if not args.coordinator_timeout > 0:
    raise cli.UsageError(f"--coordinator-timeout must be > 0, got {args.coordinator_timeout}")
  return args


def set_gpu_xla_flags() -> str:
  """Adds GPU_XLA_FLAGS to $XLA_FLAGS (before any backend starts), leaving the user's own."""
  flags = os.environ.get("XLA_FLAGS", "")
  for flag in GPU_XLA_FLAGS:
    if flag.split("=")[0] not in flags:
      flags = f"{flags} {flag}".strip()
  os.environ["XLA_FLAGS"] = flags
  return flags


@contextlib.contextmanager
def frozen_heap():
  """Within: the objects alive at its start are out of the garbage collector's reach
  (gc.freeze after a collection; gc.unfreeze at the end, unless the caller had frozen some
  before: unfreezing is all or nothing, and theirs stay frozen).

  Brax's PPO traces its programs in there: tracing makes hundreds of thousands of
  short-lived objects, and each full pass of the collector would also walk the heap that
  jax, brax and mujoco hold since their import (an MJX step traces in about 15% less time).
  """
  import gc  # pylint: disable=import-outside-toplevel
  frozen_before = gc.get_freeze_count() > 0
  gc.collect()
  gc.freeze()
  try:
    yield
  finally:
    if not frozen_before:
      gc.unfreeze()


def network_factory(net, privileged_critic=False):
  """The paper's policy and value MLPs for Brax PPO; with a privileged critic the value MLP
  reads the observation dict's critic entry (task.CRITIC_KEY), the policy its own."""
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel
  from detumble_jax import compat, switches  # pylint: disable=import-outside-toplevel
  precision = switches.matmul_precision(net)  # read now: net is a mutable ConfigDict

  def make(*args, **kwargs):
    nets = ppo_networks.make_ppo_networks(
        *args, **kwargs,
        policy_hidden_layer_sizes=tuple(net.policy_hidden),
        value_hidden_layer_sizes=tuple(net.value_hidden),
        activation=getattr(jax.nn, net.activation),
        distribution_type=net.distribution,
        # 'normal': a state-independent std held as its log (positive at any step size)
        noise_std_type="log", init_noise_std=net.init_noise_std,
        policy_obs_key=task.POLICY_KEY,
        value_obs_key=task.CRITIC_KEY if privileged_critic else task.POLICY_KEY)
    head = policy.output_layer(net.distribution, len(net.policy_hidden))
    scale = net.policy_head_init_scale  # read now: net is a mutable ConfigDict
    init = lambda key: compat.strongly_typed(
        scale_layer(nets.policy_network.init(key), head, scale))
    policy_network = dataclasses.replace(nets.policy_network, init=init)
    return nets.replace(
        policy_network=switches.with_matmul_precision(policy_network, precision),
        value_network=switches.with_matmul_precision(nets.value_network, precision))
  return make


def scale_layer(params, path, scale):
  """Flax params with every leaf under params['params'][path] (kernel, bias) times scale."""
  if scale == 1.0:
    return params
  import jax  # pylint: disable=import-outside-toplevel
  prefix = ("params", *path)
  under = lambda keys: tuple(k.key for k in keys[:len(prefix)]) == prefix
  return jax.tree_util.tree_map_with_path(lambda keys, x: x * scale if under(keys) else x, params)


def ppo_train_args(cfg, done_before: int = 0) -> dict:
  """ppo.train's env, wrapper, networks and ppo values for a training that starts at env
  step done_before of the run (the curriculum's start); callers add the budget and evals."""
  from detumble_jax.env import DetumbleEnv  # pylint: disable=import-outside-toplevel
  from detumble_jax.wrappers import wrap_for_training  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, initial  # pylint: disable=import-outside-toplevel
  ppo = {k: v for k, v in cfg.ppo.items() if k not in ("num_timesteps", "num_evals")}
  ppo["normalize_observations_std_eps"] = checkpoints.NORMALIZER_STD_EPS
  env = DetumbleEnv(cfg.env, initial.schedule(cfg.ppo.num_timesteps, cfg.ppo.num_envs,
                                              done_before))
  return dict(environment=env, episode_length=cfg.env.timing.episode_steps,
              wrap_env_fn=wrap_for_training,
              network_factory=network_factory(cfg.network, cfg.env.observation.privileged_critic),
              **ppo)


def eval_env_config(cfg):
  """The evaluations' env config: the full distribution, the same at every resume point.

  Its env takes no schedule: the curriculum's start would be a constant of the evaluator's
  program (via reset's progress), so a resumed run would miss the compile cache and compile
  it again.
  """
  c = cfg.env.copy_and_resolve_references()
  c.curriculum.fixed_level = 1.0
  return c


def run(args):
  """Builds the config, trains with Brax PPO and returns the run directory.

  On several processes, process 0 does all of it and tells the others what to train (or that
  there is nothing); they train it, write nothing and return None.
  """
  from detumble_jax import caches, distributed  # pylint: disable=import-outside-toplevel
  started = time.time()  # the run's start-up counts from here
  caches.configure_warp(args.verbose)  # before MJX-Warp's first kernel initialises Warp
  with distributed.checkpoints_on_this_process():
    return follow() if distributed.process_index() != 0 else lead(args, started)


def lead(args, started: float) -> pathlib.Path:
  """Process 0 (or the only one): starts or resumes the run, and tells the other processes
  when it will not train (refused, or complete); run_dir."""
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  try:
    run_dir = resume(args, started) if args.resume else start(args, started)
  except BaseException:
    distributed.send_stop(refused=True)  # no-op once the plan went: then they are training
    raise
  distributed.send_stop(refused=False)
  return run_dir


def follow() -> None:
  """A process after the first: trains process 0's plan, writing nothing (Stop if none came)."""
  from detumble_jax import distributed, experiment  # pylint: disable=import-outside-toplevel
  plan = distributed.receive_plan()
  cfg = experiment.from_dict(json.loads(plan.config))
  train_with_brax(Training(cfg, None, plan.done_before, plan.remaining, plan.restore,
                           quiet=True))


def configure(cfg, args) -> None:
  """Applies --set and --seed to cfg and validates it; ConfigError."""
  from detumble_jax import experiment  # pylint: disable=import-outside-toplevel
  for assignment in args.overrides:
    experiment.apply_override(cfg, assignment)
  if args.seed is not None:
    cfg.ppo.seed = args.seed
  experiment.validate(cfg)
  check_device_split(cfg)


def cpu_notice(env_steps: int, backend: str) -> list:
  """On the CPU, for a budget of env_steps that would take over CPU_NOTICE_S there: the
  lines that say so, with the estimate and the command to try instead; else []."""
  estimate = env_steps / CPU_PPO_ENV_STEPS_PER_S
  if backend != "cpu" or estimate <= CPU_NOTICE_S:
    return []
  return [f"warning: no GPU found: training on the CPU, where {env_steps / 1e6:.1f}M env steps "
          f"would take about {runlog.duration(estimate)} (estimated from "
          f"{CPU_PPO_ENV_STEPS_PER_S:.0f} env steps/s, the PPO rate measured on a 2-core CPU: "
          f"{CPU_PPO_SOURCE})",
          "warning: to try the trainer on the CPU: make train EXP=smoke (python -m "
          "detumble_jax.train --exp smoke), seconds; the paper's budget wants a CUDA GPU"]


def warn_on_cpu(env_steps: int) -> None:
  """Prints cpu_notice on stderr (the backend has started: check_device_split ran)."""
  import jax  # pylint: disable=import-outside-toplevel
  for line in cpu_notice(env_steps, jax.default_backend()):
    print(line, file=sys.stderr, flush=True)


def check_device_split(cfg) -> None:
  """ConfigError unless ppo.num_envs and ppo.batch_size divide by the devices that Brax's PPO
  splits them over (every local device of every process), which ppo.train would assert or
  fail to reshape only after compiling."""
  from detumble_jax import experiment  # pylint: disable=import-outside-toplevel
  devices, local = training_devices(cfg)
  for key in ("num_envs", "batch_size"):
    value = cfg.ppo[key]
    if value % devices:
      raise experiment.ConfigError(
          f"ppo.{key}={value} does not divide by the {devices} devices that Brax's PPO "
          f"splits it over ({layout(local)}); use a multiple of {devices}")


def training_devices(cfg) -> tuple:
  """(all devices, local devices) that Brax's PPO splits cfg's envs over."""
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  return distributed.training_devices(cfg.ppo.get("max_devices_per_host"))


def layout(local: int) -> str:
  """'1 process x 2 local devices'."""
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  n = distributed.process_count()
  return (f"{n} process{'es' if n > 1 else ''} x {local} local device{'s' if local > 1 else ''}")


def device_line(cfg) -> str:
  """'devices: 2 (1 process x 2 local devices), 4 envs each'."""
  devices, local = training_devices(cfg)
  return f"devices: {devices} ({layout(local)}), {cfg.ppo.num_envs // devices} envs each"


def prepared(cfg, done_before: int):
  """(config JSON to save, ppo.train's arguments, eval env) for a run at done_before env
  steps: the envs are built here, so that a scene error comes before anything is written."""
  from detumble_jax import experiment  # pylint: disable=import-outside-toplevel
  from detumble_jax.env import DetumbleEnv  # pylint: disable=import-outside-toplevel
  return experiment.to_json(cfg), ppo_train_args(cfg, done_before), DetumbleEnv(eval_env_config(cfg))


def write_configs(run_dir, saved: str) -> None:
  """config.json of the run and of its best/ (atomically: a kill leaves the old one)."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  checkpoints.write_config(run_dir, saved)
  (run_dir / checkpoints.BEST_DIR).mkdir(exist_ok=True)
  checkpoints.write_config(run_dir / checkpoints.BEST_DIR, saved)


def start(args, started: float) -> pathlib.Path:
  """A new run: checked and built completely, then its directory is created and locked.

  Should training fail or be interrupted before its first checkpoint, the directory is left
  as it was found (removed if this run created it): there is nothing to resume.
  """
  from detumble_jax.experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import cli, experiment, rundir  # pylint: disable=import-outside-toplevel
  try:
    cfg = registry.load(args.exp)
  except KeyError as e:
    raise experiment.ConfigError(e.args[0]) from None
  configure(cfg, args)
  warn_on_cpu(cfg.ppo.num_timesteps)
  saved, train_args, eval_env = prepared(cfg, 0)
  created = args.out is None or not pathlib.Path(args.out).exists()
  try:
    run_dir = rundir.new_directory(args.out, cfg.name)
  except FileExistsError as e:
    raise FileExistsError(f"{e}; --resume continues a run") from None
  with cli.guard(lambda: kept_note(run_dir, cfg), lambda: abandon(run_dir, created)):
    # the lock's release is a cleanup too: a stop by the signal watcher skips the with's
    with rundir.locked(run_dir) as lock, cli.guard(None, lock.release):
      if not rundir.is_empty(run_dir):  # another process started a run in it meanwhile
        raise FileExistsError(f"directory {run_dir} is not empty (use --resume to continue it)")
      with cli.guard(None, lambda: remove_if_no_checkpoint(run_dir)):
        write_configs(run_dir, saved)
        train_with_brax(Training(cfg, run_dir, 0, cfg.ppo.num_timesteps, quiet=args.quiet,
                                 train_args=train_args, eval_env=eval_env, started=started))
  return run_dir


def abandon(run_dir, created: bool) -> None:
  """After a failed or interrupted start: the directory removed if this run created it and
  left it empty."""
  if created and run_dir.is_dir() and not any(run_dir.iterdir()):
    run_dir.rmdir()


def kept_note(run_dir, cfg=None) -> str:
  """What an interrupted run kept, and how to go on from it."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  steps = checkpoints.saved_steps(run_dir) if run_dir.is_dir() else []
  if steps:
    total = f" of {cfg.ppo.num_timesteps}" if cfg is not None else ""
    return (f"{run_dir} keeps its checkpoint at env step {steps[-1]}{total}; continue "
            f"with: python -m detumble_jax.train --resume {run_dir}")
  if (run_dir / checkpoints.CONFIG_FILE).is_file():
    return (f"no checkpoint had been saved; {run_dir} keeps its config: python -m "
            f"detumble_jax.train --resume {run_dir} starts it from env step 0")
  where = "was removed" if not run_dir.exists() else "is as it was before"
  return (f"no checkpoint had been saved, so nothing was kept ({run_dir} {where}); the same "
          "command starts the run again")


def remove_if_no_checkpoint(run_dir) -> None:
  """Removes what a new run wrote into its directory, unless it saved a checkpoint."""
  import shutil  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, rundir  # pylint: disable=import-outside-toplevel
  if checkpoints.saved_steps(run_dir):
    return
  run_dir = pathlib.Path(run_dir)
  outputs = [run_dir / name for name in rundir.RUN_OUTPUTS]
  for path in outputs + list(run_dir.glob(logging_tb.EVENT_FILES)):
    if path.is_dir():
      shutil.rmtree(path)
    elif path.exists():
      path.unlink()


def refuse_non_run_dir(path: pathlib.Path) -> None:
  """CheckpointError for a best/ or checkpoints/ folder (or a step in one) given as a run."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  p = path.resolve()
  if p.name == checkpoints.CKPT_DIR:
    raise checkpoints.CheckpointError(
        f"{path} is a checkpoints folder, not a run directory (resume {p.parent})")
  if p.parent.name == checkpoints.CKPT_DIR and p.name.isdigit():
    raise checkpoints.CheckpointError(
        f"{path} is one checkpoint, not a run directory (resume {p.parent.parent})")
  if p.name == checkpoints.BEST_DIR and (p.parent / checkpoints.CONFIG_FILE).is_file():
    raise checkpoints.CheckpointError(
        f"{path} is the best/ checkpoint of run {p.parent}, not a run directory "
        f"(resume {p.parent}; evaluate {path})")


def refuse_network_change(before: dict, cfg) -> None:
  """ConfigError for a --set that changes the network of the run being resumed."""
  from detumble_jax import experiment  # pylint: disable=import-outside-toplevel
  for key, value in sorted(before.items()):
    if cfg.network.get(key) != value:
      raise experiment.ConfigError(
          f"--set network.{key} on --resume: a resumed run keeps its checkpoint's network "
          f"(network.{key} = {_plain(value)!r})")


def _plain(value):
  return list(value) if isinstance(value, tuple) else value


def param_shapes(tree, prefix="") -> dict:
  """{'/'-joined key path: shape} of a nested dict (or flax params) of arrays."""
  if hasattr(tree, "items"):
    out = {}
    for key, value in tree.items():
      out.update(param_shapes(value, f"{prefix}{key}/"))
    return out
  return {prefix.rstrip("/"): tuple(tree.shape)}


def network_shapes(cfg) -> dict:
  """param_shapes of the policy and value parameters that cfg.network gives (no arrays made)."""
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.acme import running_statistics  # pylint: disable=import-outside-toplevel
  privileged = cfg.env.observation.privileged_critic
  obs_size = task.observation_size(cfg.env)
  if privileged:
    obs_size = {task.POLICY_KEY: (obs_size,), task.CRITIC_KEY: (task.critic_size(cfg.env),)}
  nets = network_factory(cfg.network, privileged)(obs_size, policy.ACTION_SIZE,
                                      preprocess_observations_fn=running_statistics.normalize)
  key = jax.random.PRNGKey(0)
  return param_shapes({"policy": jax.eval_shape(nets.policy_network.init, key),
                       "value": jax.eval_shape(nets.value_network.init, key)})


def check_network(tree, cfg) -> None:
  """CheckpointError unless the checkpoint's policy and value parameters have the tree
  structure and shapes that the config's network gives."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  have = param_shapes({k: tree.get(k, {}) for k in ("policy", "value")})
  want = network_shapes(cfg)
  for name in sorted(set(have) | set(want)):
    if have.get(name) != want.get(name):
      n = cfg.network
      raise checkpoints.CheckpointError(
          f"the checkpoint does not fit the config's network (policy_hidden "
          f"{list(n.policy_hidden)}, value_hidden {list(n.value_hidden)}, distribution "
          f"{n.distribution!r}): {name} is {have.get(name, 'absent')} in the checkpoint, "
          f"{want.get(name, 'absent')} in the config")


def resume(args, started: float) -> pathlib.Path:
  """Continues a run from its newest intact checkpoint (from env step 0 where it has none:
  it stopped before its first); all checks before any write."""
  from detumble_jax import checkpoints, cli, rundir  # pylint: disable=import-outside-toplevel
  run_dir = pathlib.Path(args.resume)
  refuse_non_run_dir(run_dir)
  checkpoints.read_config(run_dir)  # a clear error for a directory that is no run
  with rundir.locked(run_dir) as lock, cli.guard(lambda: kept_note(run_dir), lock.release):
    if lock.stale_owner:
      print(f"warning: {run_dir} was locked by {lock.stale_owner}, which is gone; "
            "taking it over", file=sys.stderr)
    cfg = checkpoints.read_experiment(run_dir)
    done_before, wall_before, tree, passed = starting_point(run_dir)
    before = cfg.network.to_dict()
    configure(cfg, args)
    refuse_network_change(before, cfg)
    if tree is not None:
      check_network(tree, cfg)
    remaining = cfg.ppo.num_timesteps - done_before
    if remaining <= 0:
      print(f"run {run_dir} is already complete ({done_before} env steps)")
      return run_dir
    warn_on_cpu(remaining)
    saved, train_args, eval_env = prepared(cfg, done_before)
    # every check has passed: from here on the run directory changes
    if passed:
      for s, _ in passed:
        checkpoints.set_aside(run_dir, s)
      skipped = ", ".join(f"{s} ({why})" for s, why in passed)
      print(f"warning: {run_dir}: checkpoint {skipped} passed over, moved to "
            f"{checkpoints.UNREADABLE_DIR}/; resuming from env step {done_before}",
            file=sys.stderr)
    if tree is None:
      print(f"warning: {run_dir} has no checkpoint (its run stopped before the first); "
            "starting it from env step 0", file=sys.stderr)
    write_configs(run_dir, saved)
    runlog.trim_metrics(run_dir, done_before)
    train_with_brax(Training(cfg, run_dir, done_before, remaining, tree, args.quiet,
                             train_args, eval_env, wall_before, started))
  return run_dir


def starting_point(run_dir) -> tuple:
  """(env steps done, wall s, params tree, checkpoints passed over) of the newest intact
  checkpoint; (0, 0.0, None, []) for a run without any (stopped before its first).
  CheckpointError for checkpoints that are all unreadable or not a run's."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  if not checkpoints.steps(run_dir):
    return 0, 0.0, None, []
  step, tree, meta, passed = checkpoints.latest_intact(run_dir)
  if "paper_ratio" in meta:
    raise checkpoints.CheckpointError(
        f"{run_dir} holds a best/ checkpoint, not a run (resume the run it came from)")
  done_before, wall_before = meta.get("env_steps"), runlog.to_float(meta.get("wall_s", 0.0))
  if not isinstance(done_before, int) or done_before != step:
    raise checkpoints.CheckpointError(
        f"checkpoint {run_dir / checkpoints.CKPT_DIR / str(step)} has no valid env_steps")
  return done_before, wall_before if math.isfinite(wall_before) else 0.0, tree, passed


class Training(NamedTuple):
  """One ppo.train of a run: what train_with_brax trains, from where, and where it records."""
  cfg: object  # the checked experiment config (ConfigDict)
  run_dir: Optional[pathlib.Path]  # None: a process after the first, which records nothing
  done_before: int  # env steps of the run before this training (a resume's checkpoint)
  remaining: int  # env steps to train
  restore: Optional[dict] = None  # the checkpoint tree to continue from; None: a fresh start
  quiet: bool = False  # no progress lines
  train_args: Optional[dict] = None  # ppo_train_args(cfg, done_before), built if None
  eval_env: object = None  # the evaluations' DetumbleEnv (eval_env_config); process 0's
  wall_before: float = 0.0  # wall seconds of the run before it: wall_s counts on
  started: Optional[float] = None  # time.time() at the command's start (start-up counts from it)


def first_eval_step(p, done_before: int, remaining: int, num_evals: int) -> int:
  """The run's env step at Brax's first eval point: ppo.train's epoch is a whole number of
  training steps (batch_size x num_minibatches unrolls of unroll_length x action_repeat)."""
  per_step = p.batch_size * p.num_minibatches * p.unroll_length * p.action_repeat
  return done_before + math.ceil(remaining / ((num_evals - 1) * per_step)) * per_step


def train_with_brax(t: Training) -> None:
  """ppo.train on DetumbleEnv with the fresh-reset wrapper; writes the curve at the end.

  run_dir None: a process after the first, which records nothing. Process 0 first sends
  the others this plan (on one process, nothing), so that every process trains the same.
  """
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  from detumble_jax import caches, checkpoints, compat, distributed, experiment, switches  # pylint: disable=import-outside-toplevel

  found = [caches.enable_xla(jax, jax.default_backend()), caches.configure_warp()]
  cfg, run_dir, p = t.cfg, t.run_dir, t.cfg.ppo
  train_args = ppo_train_args(cfg, t.done_before) if t.train_args is None else t.train_args
  interval = p.num_timesteps / max(p.num_evals - 1, 1)
  num_evals = max(2, math.ceil(t.remaining / interval) + 1)
  if run_dir is None:
    recorder = runlog.NoRecorder()
  else:
    recorder = runlog.Recorder(cfg, run_dir, t.done_before, t.quiet, t.eval_env, t.wall_before,
                               t.started, first_eval_step(p, t.done_before, t.remaining,
                                                          num_evals))
  # compile_once: the training epoch compiles once; switches.applied: cfg's program switches;
  # frozen_heap: tracing without the collector's passes over the libraries' objects
  with frozen_heap(), compat.compile_once(), switches.applied(cfg), contextlib.closing(recorder):
    if run_dir is not None:
      distributed.send_plan(distributed.Plan(experiment.to_json(cfg), t.done_before,
                                             t.remaining, t.restore))
      if not t.quiet:
        print(device_line(cfg), flush=True)
        print(caches.line(found), flush=True)
    ppo.train(
        run_evals=False, num_timesteps=t.remaining, num_evals=num_evals,
        restore_params=None if t.restore is None else checkpoints.tree_to_params(t.restore),
        progress_fn=recorder.progress, policy_params_fn=recorder.save,
        log_training_metrics=cfg.run.log_training_metrics,
        training_metrics_steps=int(interval), **train_args)
  if run_dir is None:
    return
  try:
    from detumble_jax import plots  # pylint: disable=import-outside-toplevel
    plots.training_curve(run_dir / runlog.METRICS_FILE, run_dir / "training_curve.png")
  except (ImportError, OSError, ValueError) as e:  # the results stand without the figure
    print(f"warning: training curve not written: {e}", file=sys.stderr)


def main(argv=None) -> int:
  """Entry point (cli.run_main): one line and exit code 2 on bad input or a failed run; one
  line on an interrupt, saying what the run kept and how to go on.

  A process that fails while the others train ends at once: they wait in collectives that
  it will never join, and a normal exit would wait for them in jax.distributed's shutdown
  barrier.
  """
  set_gpu_xla_flags()
  from detumble_jax import cli, distributed  # pylint: disable=import-outside-toplevel
  return cli.run_main(_main, argv, exit_now=distributed.ends_at_once)


def _main(argv) -> int:
  """The command: the distributed setup, then the run."""
  from detumble_jax import backend, cli, distributed  # pylint: disable=import-outside-toplevel
  args = parse_args(argv)
  with cli.guard("nothing was written"):  # start and resume say more where they write
    settings = distributed.settings(args.coordinator, args.num_processes, args.process_id)
    if settings is not None:
      distributed.initialize(settings, args.coordinator_timeout)  # before any JAX backend
    backend.start()
    return _run(args)


def _run(args) -> int:
  """The run, and its last line."""
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  try:
    run_dir = run(args)
  except distributed.Stop as e:
    if e.refused:
      raise distributed.DistributedError(
          f"{distributed.describe()}: process 0 refused the run (its error line says why)"
      ) from None
    print(f"{distributed.describe()}: nothing to train (process 0 found the run complete)")
    return 0
  except Exception as e:  # pylint: disable=broad-except
    lost = distributed.peer_lost(e)
    if lost is None:
      raise
    raise lost from None
  if run_dir is None:
    print(f"{distributed.describe()}: trained; process 0 wrote the run")
  else:
    print(f"run directory: {run_dir}")
  return 0


def exit_command(code: int) -> None:
  """Ends the command `python -m detumble_jax.train` with code. After an interrupt it ends at
  once (os._exit; the guards have cleaned up and the line is out): Python's finalisation
  beside XLA's compile threads, still running after a stop mid-compile, crashed once (exit
  -11 after the line)."""
  if code > 128:
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # pylint: disable=protected-access
  sys.exit(code)


if __name__ == "__main__":
  exit_command(main())
