"""Orbax checkpoints of a run: policy/value/normaliser parameters plus progress metadata.

Orbax writes each step into a temporary directory and renames it when complete, so a
run killed mid-write leaves no step that `latest_step` would pick.
"""

import contextlib
import json
import os
import pathlib
import shutil

import numpy as np
import orbax.checkpoint as ocp

CONFIG_FILE = "config.json"
CKPT_DIR = "checkpoints"
# <run>/best/ holds the checkpoint whose evaluation scored best (metrics.paper_ratio) and a
# copy of config.json: a checkpoint directory of its own, for eval --checkpoint <run>/best.
BEST_DIR = "best"
# <run>/unreadable-checkpoints/<step>: checkpoints that a resume found unreadable or
# non-finite, moved out of checkpoints/ (kept for inspection) so that the run can save those
# steps again.
UNREADABLE_DIR = "unreadable-checkpoints"
# Brax's observation normaliser std_eps (its default, 0), float32 in training and restore
# alike: a weak-typed Python float in the first evaluation would make later ones recompile.
NORMALIZER_STD_EPS = np.float32(0.0)


class CheckpointError(ValueError):
  """A checkpoint or run directory is missing or unreadable."""


def params_to_tree(params):
  """Brax (normaliser, policy, value) params -> a plain nested dict of numpy arrays."""
  norm, policy, value = params
  tree = {"normalizer": {"mean": norm.mean, "std": norm.std,
                         "count_hi": norm.count.hi, "count_lo": norm.count.lo,
                         "summed_variance": norm.summed_variance},
          "policy": policy, "value": value}
  return _to_numpy(tree)


def tree_to_params(tree):
  """The inverse of params_to_tree, as Brax's restore_params expects."""
  # here, not at the top: Brax (and MJX under it) takes ~6 s to import, and load_policy
  # (the evaluator's path) needs neither
  from brax.training import types  # pylint: disable=import-outside-toplevel
  from brax.training.acme import running_statistics  # pylint: disable=import-outside-toplevel
  import jax  # pylint: disable=import-outside-toplevel
  import jax.numpy as jp  # pylint: disable=import-outside-toplevel
  n = tree["normalizer"]
  count = types.UInt64(hi=jp.asarray(n["count_hi"], jp.uint32), lo=jp.asarray(n["count_lo"], jp.uint32))
  norm = running_statistics.RunningStatisticsState(
      # a dict of arrays with a privileged critic (one statistic per observation entry)
      mean=jax.tree.map(jp.asarray, n["mean"]), std=jax.tree.map(jp.asarray, n["std"]),
      count=count, summed_variance=jax.tree.map(jp.asarray, n["summed_variance"]),
      std_eps=NORMALIZER_STD_EPS)
  return norm, tree["policy"], tree["value"]


def _to_numpy(tree):
  if isinstance(tree, dict):
    return {k: _to_numpy(v) for k, v in tree.items()}
  return np.asarray(tree)


def manager(run_dir, keep: int = 3) -> ocp.CheckpointManager:
  """The checkpoint manager of a run (or of its best/) directory."""
  path = pathlib.Path(run_dir).resolve() / CKPT_DIR
  return ocp.CheckpointManager(
      path, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))


def save(mngr: ocp.CheckpointManager, step: int, params, meta: dict) -> None:
  """Saves one checkpoint and waits until it is complete on disk.

  CheckpointError (one line: the reason, such as a full disk) where it cannot be written;
  Orbax's threads' own error logs (a traceback per thread) are held back then, and shown
  where the save succeeds after all."""
  with _held_logs() as held:
    try:
      mngr.save(step, args=ocp.args.Composite(
          params=ocp.args.StandardSave(params_to_tree(params)),
          meta=ocp.args.JsonSave(meta)))
      mngr.wait_until_finished()
    except Exception as e:  # orbax and tensorstore raise many types for a failed write
      held.clear()
      raise CheckpointError(f"checkpoint {step} not saved in {mngr.directory}: "
                            f"{write_failure(e)}; the checkpoints saved before it are "
                            "intact") from e


def write_failure(e: BaseException) -> str:
  """The reason of a failed write in words: the OS error that tensorstore names by its code
  (a full disk: 'No space left on device'), else the error's first line."""
  import errno  # pylint: disable=import-outside-toplevel
  import re  # pylint: disable=import-outside-toplevel
  for exc in (e, e.__cause__, e.__context__):
    if isinstance(exc, OSError) and exc.errno:
      return os.strerror(exc.errno)
    code = re.search(r"os_error_code='?(\d+)", str(exc)) if exc is not None else None
    if code and int(code.group(1)) in errno.errorcode:
      return os.strerror(int(code.group(1)))
  text = str(e).strip()
  return f"{type(e).__name__}: {text.splitlines()[0][:200]}" if text else type(e).__name__


@contextlib.contextmanager
def _held_logs():
  """Within: the absl logger's records (Orbax's threads log each failure with a traceback)
  are held in the yielded list instead of printed; those still held at the end are
  printed then."""
  import logging  # pylint: disable=import-outside-toplevel
  held = []

  class Hold(logging.Filter):

    def filter(self, record):
      held.append(record)
      return False

  logger = logging.getLogger("absl")
  hold = Hold()
  logger.addFilter(hold)
  try:
    yield held
  finally:
    logger.removeFilter(hold)
    for record in held:
      logger.handle(record)


def latest(run_dir):
  """(step, params tree, meta) of the newest complete checkpoint of a run directory."""
  step, restored = _restore_latest(run_dir, params=ocp.args.StandardRestore(),
                                   meta=ocp.args.JsonRestore())
  return step, _to_numpy(dict(restored["params"])), dict(restored["meta"])


def is_finite(tree) -> bool:
  """Whether every float array of a nested dict (a params tree) is finite."""
  if isinstance(tree, dict):
    return all(is_finite(v) for v in tree.values())
  x = np.asarray(tree)
  return not np.issubdtype(x.dtype, np.floating) or bool(np.all(np.isfinite(x)))


def steps(run_dir) -> list:
  """The complete checkpoint steps of a run (or best/) directory, oldest first."""
  run_dir = pathlib.Path(run_dir)
  if not (run_dir / CKPT_DIR).is_dir():
    return []
  with ocp.CheckpointManager(run_dir.resolve() / CKPT_DIR) as mngr:
    return sorted(mngr.all_steps())


def saved_steps(run_dir) -> list:
  """The steps of checkpoints/ whose folders Orbax finished (renamed from their temporary
  names), oldest first, from the listing alone: no Orbax manager, so that an interrupt's
  cleanup can ask from any thread."""
  try:
    names = [p.name for p in (pathlib.Path(run_dir) / CKPT_DIR).iterdir() if p.is_dir()]
  except OSError:
    return []
  return sorted(int(n) for n in names if n.isdigit())


def latest_intact(run_dir):
  """(step, params tree, meta, passed over) of the newest checkpoint that restores and whose
  parameters are finite; passed over: [(step, why)] of the newer ones, newest first.

  CheckpointError if there is none (the message of the newest one's failure).
  """
  run_dir = pathlib.Path(run_dir)
  found = steps(run_dir)
  if not found:
    raise CheckpointError(f"no complete checkpoint in {run_dir / CKPT_DIR}")
  passed, first_error = [], None
  with ocp.CheckpointManager(run_dir.resolve() / CKPT_DIR) as mngr:
    for step in reversed(found):
      try:
        restored = mngr.restore(step, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
        tree, meta = _to_numpy(dict(restored["params"])), dict(restored["meta"])
      except Exception as e:  # orbax raises many types for damaged files
        why = f"unreadable: {type(e).__name__}"
      else:
        why = None if is_finite(tree) else "non-finite parameters"
      if why is None:
        return step, tree, meta, passed
      passed.append((step, why))
      first_error = first_error or CheckpointError(
          f"checkpoint {run_dir / CKPT_DIR / str(step)} is {why}")
  raise first_error


def set_aside(run_dir, step) -> pathlib.Path:
  """Moves checkpoints/<step> to unreadable-checkpoints/<step>; returns the new path."""
  run_dir = pathlib.Path(run_dir)
  dest = run_dir / UNREADABLE_DIR / str(step)
  dest.parent.mkdir(exist_ok=True)
  if dest.exists():  # set aside before, and the run saved that step again since
    shutil.rmtree(dest)
  shutil.move(str(run_dir / CKPT_DIR / str(step)), str(dest))
  return dest


def delete_steps_except(mngr: ocp.CheckpointManager, keep: int) -> None:
  """Deletes every checkpoint of a manager but step `keep`."""
  for step in mngr.all_steps():
    if step != keep:
      mngr.delete(step)


def latest_meta(run_dir) -> dict:
  """The progress metadata of the newest complete checkpoint, without reading its arrays."""
  _, restored = _restore_latest(run_dir, meta=ocp.args.JsonRestore())
  return dict(restored["meta"])


def _restore_latest(run_dir, **items):
  """(step, restored items) of the newest complete checkpoint; CheckpointError if none."""
  run_dir = pathlib.Path(run_dir)
  if not (run_dir / CKPT_DIR).is_dir():
    raise CheckpointError(f"no checkpoints in {run_dir}")
  with ocp.CheckpointManager(run_dir.resolve() / CKPT_DIR) as mngr:  # closed: no stray threads
    step = mngr.latest_step()
    if step is None:
      raise CheckpointError(f"no complete checkpoint in {run_dir / CKPT_DIR}")
    try:
      return step, mngr.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:  # orbax raises many types for damaged files
      raise CheckpointError(f"checkpoint {run_dir / CKPT_DIR / str(step)} is unreadable: "
                            f"{type(e).__name__}") from e


def read_config(run_dir) -> dict:
  """The saved experiment config (config.json) of a run or checkpoint directory."""
  path = pathlib.Path(run_dir) / CONFIG_FILE
  if not path.is_file():
    raise CheckpointError(f"no {CONFIG_FILE} in {run_dir}")
  try:
    return json.loads(path.read_bytes().decode("utf-8"))
  except UnicodeDecodeError as e:
    raise CheckpointError(f"{path} is not UTF-8 text (byte {e.start} is "
                          f"{e.object[e.start]:#04x})") from e
  except json.JSONDecodeError as e:
    raise CheckpointError(f"{path} is not valid JSON: {e.msg}") from e


def read_experiment(run_dir):
  """The config of a run or checkpoint directory (experiment.from_dict of its config.json;
  its lines name the file)."""
  from detumble_jax import experiment, rundir  # pylint: disable=import-outside-toplevel
  path = pathlib.Path(run_dir) / CONFIG_FILE
  return experiment.from_dict(read_config(run_dir), source=rundir.recorded_path(path))


def write_config(run_dir, text: str) -> None:
  """Writes config.json into a directory atomically (a temporary file, then a rename):
  a run killed while writing keeps its old config."""
  path = pathlib.Path(run_dir) / CONFIG_FILE
  tmp = path.with_name(f".{CONFIG_FILE}.tmp-{os.getpid()}")
  tmp.write_text(text)
  os.replace(tmp, path)


def load_policy(checkpoint_dir):
  """The newest checkpoint of a run directory as a NumPy obs(66,) -> action(20,) MlpPolicy."""
  from detumble_jax import policy  # pylint: disable=import-outside-toplevel
  cfg = read_experiment(checkpoint_dir)
  try:
    step, tree, _ = latest(checkpoint_dir)
  except CheckpointError:
    raise
  except Exception as e:  # orbax raises many types for a damaged directory
    raise CheckpointError(
        f"checkpoints of {checkpoint_dir} are unreadable: {type(e).__name__}: {e}") from e
  return policy.from_tree(tree, cfg, step)
