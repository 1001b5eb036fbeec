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
import functools
import json
import math
import os
import pathlib
import sys
import time

from detumble_jax import logging_tb, policy

METRICS_FILE = "metrics.jsonl"
EVAL_STREAM = 1  # folded into the PPO seed: the evaluations' own key
# Triton GEMM off: 1.04x (H100) and 1.05x (H200) PPO env steps/s (bench/README.md).
GPU_XLA_FLAGS = ("--xla_gpu_triton_gemm_any=False",)


class TrainingError(ValueError):
  """A run that cannot go on (its parameters went non-finite)."""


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


def enable_compile_cache() -> str:
  """Persistent XLA compile cache on accelerators, so that a second start compiles faster.

  Not on the CPU: XLA:CPU's cached AOT results warn about host features at every load.
  """
  import jax  # pylint: disable=import-outside-toplevel
  if jax.default_backend() == "cpu":
    return ""
  path = os.environ.get("DETUMBLE_JAX_CACHE",
                        str(pathlib.Path.home() / ".cache" / "detumble_jax" / "xla"))
  jax.config.update("jax_compilation_cache_dir", path)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  return path


def network_factory(net):
  """The paper's policy and value MLPs for Brax PPO."""
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel
  from detumble_jax import compat  # pylint: disable=import-outside-toplevel

  def make(*args, **kwargs):
    nets = ppo_networks.make_ppo_networks(
        *args, **kwargs,
        policy_hidden_layer_sizes=tuple(net.policy_hidden),
        value_hidden_layer_sizes=tuple(net.value_hidden),
        activation=getattr(jax.nn, net.activation),
        distribution_type=net.distribution,
        # 'normal': a state-independent std held as its log (positive at any step size)
        noise_std_type="log", init_noise_std=net.init_noise_std)
    head = policy.output_layer(net.distribution, len(net.policy_hidden))
    scale = net.policy_head_init_scale  # read now: net is a mutable ConfigDict
    init = lambda key: compat.strongly_typed(
        scale_layer(nets.policy_network.init(key), head, scale))
    return nets.replace(policy_network=dataclasses.replace(nets.policy_network, init=init))
  return make


def scale_layer(params, path, scale):
  """Flax params with every leaf under params['params'][path] (kernel, bias) times scale."""
  if scale == 1.0:
    return params
  import jax  # pylint: disable=import-outside-toplevel
  prefix = ("params", *path)
  under = lambda keys: tuple(k.key for k in keys[:len(prefix)]) == prefix
  return jax.tree_util.tree_map_with_path(lambda keys, x: x * scale if under(keys) else x, params)


def ppo_train_args(cfg) -> dict:
  """ppo.train's env, wrapper, networks and ppo values; callers add the budget and evals."""
  from detumble_jax.env import DetumbleEnv  # pylint: disable=import-outside-toplevel
  from detumble_jax.wrappers import wrap_for_training  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  ppo = {k: v for k, v in cfg.ppo.items() if k not in ("num_timesteps", "num_evals")}
  ppo["normalize_observations_std_eps"] = checkpoints.NORMALIZER_STD_EPS
  return dict(environment=DetumbleEnv(cfg.env), episode_length=cfg.env.timing.episode_steps,
              wrap_env_fn=wrap_for_training, network_factory=network_factory(cfg.network), **ppo)


def schedule(cfg, done_steps: int):
  """Sets the curriculum fields of the env config for a run that has done_steps already."""
  p = cfg.ppo
  cfg.env.curriculum.total_steps_per_env = max(1, p.num_timesteps // p.num_envs)
  cfg.env.curriculum.start_steps_per_env = done_steps // p.num_envs


def level_at(cfg, env_steps: int) -> float:
  """Training curriculum level after env_steps environment steps of the run."""
  from detumble_jax import initial  # pylint: disable=import-outside-toplevel
  return float(initial.curriculum_level(env_steps / cfg.ppo.num_envs, cfg.env))


class Recorder:
  """Writes metrics.jsonl and the progress line; checkpoints and evaluates at each eval point.

  Brax evaluates before its first training step, so its evaluator's compile (38 s of the
  paper run's first 100 s on an H100) delayed that step; here Brax runs no evaluation
  (run_evals=False) and policy_params_fn evaluates with Brax's own Evaluator after each
  epoch of updates: the first training step waits for its own compile only.
  Each eval point saves its checkpoint first, then evaluates it, then writes its row: a run
  killed in between resumes from that checkpoint, whose missing row (and best/ candidacy)
  the resumed run's evaluation at its start makes up.
  """

  def __init__(self, cfg, run_dir, done_before, quiet, eval_env, wall_before=0.0):
    from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
    self.cfg, self.run_dir, self.done_before, self.quiet = cfg, run_dir, done_before, quiet
    self.eval_env, self.evaluator = eval_env, None
    self.mngr = checkpoints.manager(run_dir, cfg.run.keep_checkpoints)
    self.best_mngr = checkpoints.manager(run_dir / checkpoints.BEST_DIR, 1)
    self.best_score = best_score(run_dir)
    self.evaluated = {}  # eval metrics of the step just saved, for its progress row
    self.scalars = logging_tb.ScalarWriter(run_dir)  # TensorBoard events beside metrics.jsonl
    if not quiet:
      print(f"tensorboard --logdir {run_dir}", flush=True)
    self.written = {row_key(r) for r in read_rows(run_dir / METRICS_FILE)}
    self.last_saved = done_before or None  # the newest checkpoint's env steps
    self.t0 = time.time() - wall_before  # wall_s counts on across resumes

  def meta(self, steps) -> dict:
    """A checkpoint's progress metadata at env step `steps`."""
    return {"env_steps": steps, "num_timesteps": self.cfg.ppo.num_timesteps,
            "curriculum_level": level_at(self.cfg, steps), "wall_s": time.time() - self.t0}

  def save(self, current_step, make_policy, params):
    """policy_params_fn: an Orbax checkpoint and an evaluation at every eval point after the
    start; at a resumed run's start, the evaluation its checkpoint has no row for.

    TrainingError (nothing saved) for non-finite parameters.
    """
    from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
    if current_step == 0:
      if self.done_before and ("eval", self.done_before) not in self.written:
        evaluated = self.evaluate(make_policy, params)
        self.keep_if_best(self.done_before, params, self.meta(self.done_before), evaluated)
        self.write_row("eval", self.done_before, evaluated)
      return
    steps = self.done_before + int(current_step)
    if not checkpoints.is_finite(checkpoints.params_to_tree(params)):
      kept = (f"the newest checkpoint, env step {self.last_saved}, is intact"
              if self.last_saved else "no checkpoint was saved")
      raise TrainingError(f"training diverged: the parameters at env step {steps} are not "
                          f"finite and were not saved; {kept}")
    meta = self.meta(steps)
    checkpoints.save(self.mngr, steps, params, meta)
    self.last_saved = steps
    self.evaluated = self.evaluate(make_policy, params)
    self.keep_if_best(steps, params, meta, self.evaluated)

  def close(self):
    """Closes the checkpoint managers (Orbax's threads and event loops) and the event file."""
    self.mngr.close()
    self.best_mngr.close()
    self.scalars.close()

  def evaluate(self, make_policy, params) -> dict:
    """Brax's evaluation (deterministic policy per ppo.deterministic_eval) on fresh eval episodes."""
    import jax  # pylint: disable=import-outside-toplevel
    from brax.training import acting  # pylint: disable=import-outside-toplevel
    from detumble_jax import compat  # pylint: disable=import-outside-toplevel
    from detumble_jax.wrappers import wrap_for_training  # pylint: disable=import-outside-toplevel
    p = self.cfg.ppo
    if self.evaluator is None:  # built at the first eval point, so its compile comes after the first epoch
      episode_steps = self.cfg.env.timing.episode_steps
      self.evaluator = compat.committed_evaluator(acting.Evaluator)(
          wrap_for_training(self.eval_env, episode_steps, p.action_repeat),
          functools.partial(make_policy, deterministic=p.deterministic_eval),
          num_eval_envs=p.num_eval_envs, episode_length=episode_steps,
          action_repeat=p.action_repeat,
          key=jax.random.fold_in(jax.random.PRNGKey(p.seed), EVAL_STREAM))
    return self.evaluator.run_evaluation(params, {})

  def keep_if_best(self, steps, params, meta, evaluated):
    """Makes the checkpoint just evaluated best/'s only one when its evaluation beats the
    others (an evaluation with an unstable episode never does: evaluation_score)."""
    from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
    score = evaluation_score(evaluated)
    if score < self.best_score:
      self.best_score = score
      if steps in self.best_mngr.all_steps():  # from a timeline a resume fell back before
        self.best_mngr.delete(steps)
      checkpoints.save(self.best_mngr, steps, params, {**meta, "paper_ratio": score})
      checkpoints.delete_steps_except(self.best_mngr, steps)

  def progress(self, current_step, metrics):
    """progress_fn: one JSON line per eval point (or training log) and a progress line."""
    steps = self.done_before + int(current_step)
    # Brax's training-episode logger reports 'episode/...' keys; eval points 'training/...'
    source = "train" if any(k.startswith("episode/") for k in metrics) else "eval"
    if source == "eval":
      metrics, self.evaluated = {**metrics, **self.evaluated}, {}
    row = self.write_row(source, steps, metrics)
    if row and source == "eval" and not self.quiet:
      print(progress_line(row, self.cfg.ppo.num_timesteps, self.done_before), flush=True)

  def write_row(self, source, steps, metrics):
    """Appends one metrics.jsonl row (None, writing nothing, if its (source, step) has one)."""
    if (source, steps) in self.written:
      return None
    row = {"source": source, "env_steps": steps, "wall_s": time.time() - self.t0,
           "curriculum_level": level_at(self.cfg, steps)}
    row.update({k: float(v) for k, v in metrics.items() if _is_scalar(v)})
    with open(self.run_dir / METRICS_FILE, "a") as f:
      f.write(json.dumps(row) + "\n")
    self.scalars.write(row)
    self.written.add((source, steps))
    return row


class NoRecorder:
  """The callbacks of the processes after the first, which record nothing.

  Brax calls policy_params_fn on every process at the start (and progress_fn for logged
  training episodes); after each epoch, both on process 0 only (ppo.train: process_id != 0
  skips them). Neither holds a collective, so skipping them holds no process up.
  """

  def save(self, *args):
    """policy_params_fn: nothing."""

  def progress(self, *args):
    """progress_fn: nothing."""

  def close(self):
    """Nothing to close."""


def evaluation_score(evaluated) -> float:
  """The paper ratio of an evaluation's mean final residuals; inf (a failure) when any
  episode was unstable or a residual is missing or non-finite.

  The env reports an unstable episode's final residuals as 0 (it never reaches the last
  step, and non-finite values read 0), so they would otherwise look perfect.
  """
  from detumble_jax import metrics  # pylint: disable=import-outside-toplevel
  unstable = _float(evaluated.get("eval/episode_unstable"))
  finals = {k: _float(evaluated.get(f"eval/episode_final/{k}")) for k in metrics.RESIDUALS}
  values = [unstable, *finals.values()]
  if not all(math.isfinite(v) for v in values) or unstable > 0:
    return math.inf
  score = metrics.paper_ratio(finals)
  return score if math.isfinite(score) else math.inf


def _float(v) -> float:
  """float(v), NaN for None or a non-number."""
  try:
    return float(v)
  except (TypeError, ValueError):
    return math.nan


def row_key(row) -> tuple:
  """(source, env_steps): what makes a metrics row unique."""
  return row.get("source"), row.get("env_steps")


def read_rows(path) -> list:
  """The rows of a metrics.jsonl ([] if absent); lines that are not a JSON object are
  skipped (a run killed mid-write leaves a partial last line)."""
  path = pathlib.Path(path)
  if not path.is_file():
    return []
  rows = []
  for line in path.read_text().splitlines():
    try:
      row = json.loads(line)
    except json.JSONDecodeError:
      continue
    if isinstance(row, dict):
      rows.append(row)
  return rows


def rows_up_to(rows, env_steps) -> list:
  """The rows at or before env_steps, the first of each (source, env_steps) only."""
  kept, seen = [], set()
  for row in rows:
    steps = row.get("env_steps")
    if isinstance(steps, int) and steps <= env_steps and row_key(row) not in seen:
      kept.append(row)
      seen.add(row_key(row))
  return kept


def trim_metrics(run_dir, env_steps) -> int:
  """Rewrites metrics.jsonl (atomically) without the rows after env_steps, which a resume
  from that step writes again, and without duplicates; returns the rows dropped."""
  path = pathlib.Path(run_dir) / METRICS_FILE
  rows = read_rows(path)
  kept = rows_up_to(rows, env_steps)
  if not path.is_file() or (kept == rows and len(rows) == len(path.read_text().splitlines())):
    return 0
  tmp = path.with_name(f".{METRICS_FILE}.tmp-{os.getpid()}")
  tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
  os.replace(tmp, path)
  return len(rows) - len(kept)


def best_score(run_dir) -> float:
  """The paper ratio of the run's best/ checkpoint so far (inf when it has none)."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  try:
    meta = checkpoints.latest_meta(pathlib.Path(run_dir) / checkpoints.BEST_DIR)
  except checkpoints.CheckpointError:
    return math.inf
  score = _float(meta.get("paper_ratio", math.inf))
  return score if math.isfinite(score) else math.inf


def _is_scalar(v):
  try:
    return math.isfinite(float(v))
  except (TypeError, ValueError):
    return False


def progress_line(row, total, done_before):
  """'steps 12.3M/196.6M (6%)  412k steps/s  ETA 7m40s  reward ...  v_deb ...'."""
  steps, sps = row["env_steps"], row.get("training/sps", 0.0)
  eta = (total - steps) / sps if sps > 0 else float("nan")
  eta_txt = f"{int(eta // 60)}m{int(eta % 60):02d}s" if math.isfinite(eta) else "-"
  return (f"steps {steps / 1e6:.2f}M/{total / 1e6:.2f}M ({100 * steps / total:.0f}%)  "
          f"{sps / 1e3:.0f}k steps/s  ETA {eta_txt}  "
          f"reward {row.get('eval/episode_reward', float('nan')):.1f}  "
          f"v_deb {row.get('eval/episode_final/v_deb', float('nan')):.2e}  "
          f"w_deb {row.get('eval/episode_final/w_deb', float('nan')):.2e}  "
          f"level {row['curriculum_level']:.2f}")


def eval_env_config(cfg):
  """The evaluations' env config: the full distribution, the same at every resume point.

  The curriculum's start would be a constant of the evaluator's program (via reset's
  progress), so a resumed run would miss the compile cache and compile it again.
  """
  c = cfg.env.copy_and_resolve_references()
  c.curriculum.fixed_level = 1.0
  c.curriculum.start_steps_per_env = 0
  return c


def run(args):
  """Builds the config, trains with Brax PPO and returns the run directory.

  On several processes, process 0 does all of it and tells the others what to train (or that
  there is nothing); they train it, write nothing and return None.
  """
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  with distributed.checkpoints_on_this_process():
    return follow() if distributed.process_index() != 0 else lead(args)


def lead(args) -> pathlib.Path:
  """Process 0 (or the only one): starts or resumes the run, and tells the other processes
  when it will not train (refused, or complete); run_dir."""
  from detumble_jax import distributed  # pylint: disable=import-outside-toplevel
  try:
    run_dir = resume(args) if args.resume else start(args)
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
  train_with_brax(cfg, None, plan.done_before, plan.remaining, plan.restore, True,
                  ppo_train_args(cfg), None)


def configure(cfg, args) -> None:
  """Applies --set and --seed to cfg and validates it; ConfigError."""
  from detumble_jax import experiment  # pylint: disable=import-outside-toplevel
  for assignment in args.overrides:
    experiment.apply_override(cfg, assignment)
  if args.seed is not None:
    cfg.ppo.seed = args.seed
  experiment.validate(cfg)
  check_device_split(cfg)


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
  schedule(cfg, 0)
  saved = experiment.to_json(cfg)
  schedule(cfg, done_before)
  return saved, ppo_train_args(cfg), DetumbleEnv(eval_env_config(cfg))


def write_configs(run_dir, saved: str) -> None:
  """config.json of the run and of its best/ (atomically: a kill leaves the old one)."""
  from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
  checkpoints.write_config(run_dir, saved)
  (run_dir / checkpoints.BEST_DIR).mkdir(exist_ok=True)
  checkpoints.write_config(run_dir / checkpoints.BEST_DIR, saved)


def start(args) -> pathlib.Path:
  """A new run: checked and built completely, then its directory is created and locked.

  Should training fail or be interrupted before its first checkpoint, the directory is left
  as it was found (removed if this run created it): there is nothing to resume.
  """
  from experiments import registry  # pylint: disable=import-outside-toplevel
  from detumble_jax import cli, experiment, rundir  # pylint: disable=import-outside-toplevel
  try:
    cfg = registry.load(args.exp)
  except KeyError as e:
    raise experiment.ConfigError(e.args[0]) from None
  configure(cfg, args)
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
        train_with_brax(cfg, run_dir, 0, cfg.ppo.num_timesteps, None, args.quiet,
                        train_args, eval_env)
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
  from detumble_jax.observe import OBS_SIZE  # pylint: disable=import-outside-toplevel
  nets = network_factory(cfg.network)(OBS_SIZE, policy.ACTION_SIZE,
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


def resume(args) -> pathlib.Path:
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
    trim_metrics(run_dir, done_before)
    train_with_brax(cfg, run_dir, done_before, remaining, tree, args.quiet, train_args,
                    eval_env, wall_before)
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
  done_before, wall_before = meta.get("env_steps"), _float(meta.get("wall_s", 0.0))
  if not isinstance(done_before, int) or done_before != step:
    raise checkpoints.CheckpointError(
        f"checkpoint {run_dir / checkpoints.CKPT_DIR / str(step)} has no valid env_steps")
  return done_before, wall_before if math.isfinite(wall_before) else 0.0, tree, passed


def train_with_brax(cfg, run_dir, done_before, remaining, restore, quiet, train_args, eval_env,
                    wall_before=0.0):
  """ppo.train on DetumbleEnv with the fresh-reset wrapper; writes the curve at the end.

  run_dir None: a process after the first, which records nothing. Process 0 first sends
  the others this plan (on one process, nothing), so that every process trains the same.
  """
  enable_compile_cache()
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, compat, distributed, experiment  # pylint: disable=import-outside-toplevel

  p = cfg.ppo
  interval = p.num_timesteps / max(p.num_evals - 1, 1)
  num_evals = max(2, math.ceil(remaining / interval) + 1)
  if run_dir is None:
    recorder = NoRecorder()
  else:
    recorder = Recorder(cfg, run_dir, done_before, quiet, eval_env, wall_before)
  with compat.compile_once(), contextlib.closing(recorder):  # the training epoch compiles once
    if run_dir is not None:
      distributed.send_plan(distributed.Plan(experiment.to_json(cfg), done_before, remaining,
                                             restore))
      if not quiet:
        print(device_line(cfg), flush=True)
    ppo.train(
        run_evals=False, num_timesteps=remaining, num_evals=num_evals,
        restore_params=None if restore is None else checkpoints.tree_to_params(restore),
        progress_fn=recorder.progress, policy_params_fn=recorder.save,
        log_training_metrics=cfg.run.get("log_training_metrics", True),
        training_metrics_steps=int(interval), **train_args)
  if run_dir is None:
    return
  try:
    from detumble_jax import plots  # pylint: disable=import-outside-toplevel
    plots.training_curve(run_dir / METRICS_FILE, run_dir / "training_curve.png")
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
  if run_dir is None:
    print(f"{distributed.describe()}: trained; process 0 wrote the run")
  else:
    print(f"run directory: {run_dir}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
