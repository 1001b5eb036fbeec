"""The run log: metrics.jsonl rows, checkpoints and evaluations at each eval point, the
best/ checkpoint's score, the training's clock and the progress lines.

Recorder holds Brax PPO's two callbacks for the process that writes the run (policy_params_fn
saves and evaluates, progress_fn writes the row and the line); NoRecorder those of the others.
Clock splits the wall time into start-up, compiles and training steps: the progress line's
rate and ETA count training steps only.
"""

import functools
import json
import math
import os
import pathlib
import threading
import time
from typing import Optional

from detumble_jax import logging_tb

METRICS_FILE = "metrics.jsonl"
EVAL_STREAM = 1  # folded into the PPO seed: the evaluations' own key
# JAX's time spans of a trace, a lowering and a backend compile (or a persistent-cache load)
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration",
                  "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")
CACHE_EVENTS = {"/jax/compilation_cache/cache_hits": "hits",
                "/jax/compilation_cache/cache_misses": "misses"}
HEARTBEAT_S = 60.0  # a line this often until the first evaluation


class TrainingError(ValueError):
  """A run that cannot go on (its parameters went non-finite)."""


def level_at(cfg, env_steps: int) -> float:
  """Training curriculum level after env_steps environment steps of the run."""
  from detumble_jax import initial  # pylint: disable=import-outside-toplevel
  p = cfg.ppo
  return float(initial.curriculum_level(env_steps / p.num_envs, cfg.env,
                                        initial.schedule(p.num_timesteps, p.num_envs)))


def union_length(spans, lo: float = -math.inf, hi: float = math.inf) -> float:
  """Seconds covered by the (start, end) spans within [lo, hi]: nested spans (a jit traced
  inside another's trace) count once."""
  total, reach = 0.0, lo
  for start, end in sorted(spans):
    start, end = max(start, reach), min(end, hi)
    if end > start:
      total += end - start
      reach = end
  return total


class Clock:
  """A training's wall time: start-up, compiles and training steps.

  JAX reports each trace, lowering and backend compile (or cache load) as a time span
  (jax.monitoring); the Recorder marks the intervals in which Brax's loop runs training
  epochs: from the return of its callbacks at one eval point to their call at the next.
  Training seconds are those intervals less the compiles in them; start-up is the time from
  `started` to the first training step, the first interval's compiles included.
  """

  def __init__(self, started: float):
    self.started = started
    self.spans = []  # (start, end) wall seconds of each compile event
    self.cache = {"hits": 0, "misses": 0}  # XLA's persistent-cache lookups
    self.training_s = 0.0
    self.start_up = None  # (seconds, compile seconds, cache lookups), at the first eval point
    self.running_since = None  # start of the interval running now

  def on_span(self, event, start, end, **_):
    """jax.monitoring's time-span listener."""
    if event in COMPILE_EVENTS:
      self.spans.append((start, end))

  def on_event(self, event, **_):
    """jax.monitoring's event listener."""
    if event in CACHE_EVENTS:
      self.cache[CACHE_EVENTS[event]] += 1

  def listen(self):
    """Registers the listeners (until unlisten)."""
    import jax  # pylint: disable=import-outside-toplevel
    jax.monitoring.register_event_time_span_listener(self.on_span)
    jax.monitoring.register_event_listener(self.on_event)

  def unlisten(self):
    import jax  # pylint: disable=import-outside-toplevel
    jax.monitoring.unregister_event_time_span_listener(self.on_span)
    jax.monitoring.unregister_event_listener(self.on_event)

  def compile_s(self, lo: float = -math.inf, hi: float = math.inf) -> float:
    """Seconds spent compiling within [lo, hi]."""
    return union_length(list(self.spans), lo, hi)

  def resume(self, now: float):
    """Brax's loop goes on training (a callback returns)."""
    self.running_since = now

  def pause(self, now: float):
    """An eval point: the interval since resume ends."""
    if self.running_since is None:
      return
    compiling = self.compile_s(self.running_since, now)
    if self.start_up is None:
      self.start_up = (self.running_since - self.started + compiling,
                       self.compile_s(self.started, now), dict(self.cache))
    self.training_s += max(now - self.running_since - compiling, 0.0)
    self.running_since = None

  def start_up_line(self) -> str:
    """'start-up 14.2 s to the first training step (11.0 s of it compiling; XLA cache 12
    hits, 3 misses)'; after the first eval point."""
    seconds, compiling, cache = self.start_up
    looked = (f"; XLA cache {cache['hits']} hits, {cache['misses']} misses"
              if cache["hits"] or cache["misses"] else "")
    return (f"start-up {seconds:.1f} s to the first training step ({compiling:.1f} s of it "
            f"compiling{looked})")


def waiting_line(elapsed: float, compile_s: float, first_eval: int) -> str:
  """The line before the first evaluation: '  2m00s: compiles 48.2 s so far; ...'."""
  return (f"  {duration(elapsed)} since start, {compile_s:.1f} s of it compiling; the first "
          f"evaluation comes at {steps_text(first_eval)} env steps")


def steps_text(steps: int) -> str:
  """'196.61M', '12.3k', '256'."""
  if steps >= 1e6:
    return f"{steps / 1e6:.2f}M"
  return f"{steps / 1e3:.1f}k" if steps >= 1e4 else f"{steps}"


def rate_text(rate: float) -> str:
  """'1.38M steps/s', '412k steps/s', '850 steps/s'."""
  if rate >= 1e6:
    return f"{rate / 1e6:.2f}M steps/s"
  return f"{rate / 1e3:.0f}k steps/s" if rate >= 1e4 else f"{rate:.0f} steps/s"


def duration(seconds: float) -> str:
  """'7m40s', '3h05m', '12d04h' (or '-' when not finite)."""
  if not math.isfinite(seconds):
    return "-"
  s = int(seconds)
  if s < 3600:
    return f"{s // 60}m{s % 60:02d}s"
  if s < 86400:
    return f"{s // 3600}h{s % 3600 // 60:02d}m"
  return f"{s // 86400}d{s % 86400 // 3600:02d}h"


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

  def __init__(self, cfg, run_dir, done_before, quiet, eval_env, wall_before=0.0,
               started: Optional[float] = None, first_eval: Optional[int] = None):
    """started: time.time() at the command's start (start-up counts from it; default now);
    first_eval: env steps of the first eval point, for the lines before it."""
    from detumble_jax import checkpoints  # pylint: disable=import-outside-toplevel
    self.cfg, self.run_dir, self.done_before, self.quiet = cfg, run_dir, done_before, quiet
    self.eval_env, self.evaluator = eval_env, None
    self.mngr = checkpoints.manager(run_dir, cfg.run.keep_checkpoints)
    self.best_mngr = checkpoints.manager(run_dir / checkpoints.BEST_DIR, 1)
    self.best_score = best_score(run_dir)
    self.evaluated = {}  # eval metrics of the step just saved, for its progress row
    self.printed_start_up = False
    self.scalars = logging_tb.ScalarWriter(run_dir)  # TensorBoard events beside metrics.jsonl
    if not quiet:
      print(f"tensorboard --logdir {run_dir}", flush=True)
    self.written = {row_key(r) for r in read_rows(run_dir / METRICS_FILE)}
    self.last_saved = done_before or None  # the newest checkpoint's env steps
    self.t0 = time.time() - wall_before  # wall_s counts on across resumes
    self.clock = Clock(time.time() if started is None else started)
    self.clock.listen()
    self.stop_waiting = threading.Event()
    self.waiting_lock = threading.Lock()  # no waiting line once the first evaluation's row is in
    if not quiet and first_eval:
      threading.Thread(target=self.heartbeat, args=(first_eval,), daemon=True).start()

  def heartbeat(self, first_eval: int):
    """Prints waiting_line every HEARTBEAT_S until the first evaluation (or close)."""
    while not self.stop_waiting.wait(HEARTBEAT_S):
      with self.waiting_lock:
        if self.stop_waiting.is_set():
          return
        now = time.time()
        print(waiting_line(now - self.clock.started, self.clock.compile_s(hi=now), first_eval),
              flush=True)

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
      self.clock.resume(time.time())  # Brax's first training epoch comes next
      return
    self.clock.pause(time.time())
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
    """Closes the checkpoint managers (Orbax's threads and event loops) and the event file;
    stops the clock's listeners and the lines before the first evaluation."""
    self.stop_waiting.set()
    self.clock.unlisten()
    self.mngr.close()
    self.best_mngr.close()
    self.scalars.close()

  def evaluate(self, make_policy, params) -> dict:
    """Brax's evaluation (deterministic policy per ppo.deterministic_eval) on fresh eval episodes."""
    if self.evaluator is None:  # built at the first eval point, so its compile comes after the first epoch
      self.evaluator = make_evaluator(self.cfg, self.eval_env, make_policy)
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
    if source != "eval":
      return
    with self.waiting_lock:
      self.stop_waiting.set()
    if row and not self.quiet:
      if self.clock.start_up is not None and not self.printed_start_up:
        print(self.clock.start_up_line(), flush=True)
        self.printed_start_up = True
      rate = (steps - self.done_before) / self.clock.training_s if self.clock.training_s else 0.0
      print(progress_line(row, self.cfg.ppo.num_timesteps, rate), flush=True)
    self.clock.resume(time.time())  # Brax's next training epoch comes next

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


def make_evaluator(cfg, eval_env, make_policy):
  """Brax's Evaluator of the in-run evaluations: ppo.num_eval_envs episodes of eval_env, the
  policy deterministic per ppo.deterministic_eval, its first state committed (compiles once)."""
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training import acting  # pylint: disable=import-outside-toplevel
  from detumble_jax import compat  # pylint: disable=import-outside-toplevel
  from detumble_jax.wrappers import wrap_for_training  # pylint: disable=import-outside-toplevel
  p, episode_steps = cfg.ppo, cfg.env.timing.episode_steps
  return compat.committed_evaluator(acting.Evaluator)(
      wrap_for_training(eval_env, episode_steps, p.action_repeat),
      functools.partial(make_policy, deterministic=p.deterministic_eval),
      num_eval_envs=p.num_eval_envs, episode_length=episode_steps,
      action_repeat=p.action_repeat,
      key=jax.random.fold_in(jax.random.PRNGKey(p.seed), EVAL_STREAM))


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
  unstable = to_float(evaluated.get("eval/episode_unstable"))
  finals = {k: to_float(evaluated.get(f"eval/episode_final/{k}")) for k in metrics.RESIDUALS}
  values = [unstable, *finals.values()]
  if not all(math.isfinite(v) for v in values) or unstable > 0:
    return math.inf
  score = metrics.paper_ratio(finals)
  return score if math.isfinite(score) else math.inf


def to_float(v) -> float:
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
  score = to_float(meta.get("paper_ratio", math.inf))
  return score if math.isfinite(score) else math.inf


def _is_scalar(v):
  try:
    return math.isfinite(float(v))
  except (TypeError, ValueError):
    return False


def progress_line(row, total, rate):
  """'steps 12.3M/196.6M (6%)  412k steps/s  ETA 7m40s  reward ...  v_deb ...'; rate: env
  steps per second of training (Clock: compiles and evaluations excluded)."""
  steps = row["env_steps"]
  eta = (total - steps) / rate if rate > 0 else float("nan")
  return (f"steps {steps_text(steps)}/{steps_text(total)} ({100 * steps / total:.0f}%)  "
          f"{rate_text(rate)}  ETA {duration(eta)}  "
          f"reward {row.get('eval/episode_reward', float('nan')):.1f}  "
          f"v_deb {row.get('eval/episode_final/v_deb', float('nan')):.2e}  "
          f"w_deb {row.get('eval/episode_final/w_deb', float('nan')):.2e}  "
          f"level {row['curriculum_level']:.2f}")
