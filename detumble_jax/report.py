"""The evaluation's outputs: the results directory, its files (JSON, npz, figures), the table.

A run writes into a hidden staging directory beside --out that is renamed to --out once
complete (published): a failed run leaves no partial results. Every file is written to a
temporary name and renamed (atomic).
"""

import contextlib
import datetime
import json
import math
import os
import pathlib
import shutil
import sys
import tempfile
from typing import NamedTuple

import numpy as np

from detumble_jax import metrics, rundir


class OutputError(ValueError):
  """The results directory cannot be written."""


# --- the results directory ------------------------------------------------------------------
class Claim(NamedTuple):
  """A results directory being written: out, its hidden staging directory, and the lock
  beside out (.<name>.lock) that keeps a second command from writing the same out."""
  out: pathlib.Path
  staging: pathlib.Path
  lock: rundir.Lock


STAGING = ".{}.partial-"  # the staging directories' prefix, of out's name
LOCK = ".{}.lock"


def prepare_out(out, kind) -> Claim:
  """The Claim of a new results directory, before any work: refuses a non-empty or
  unwritable --out, or one that another command is writing (RunDirError, naming it);
  removes the staging directories that stopped commands left for the same out."""
  stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
  out = pathlib.Path(out) if out else pathlib.Path("runs") / f"eval-{kind}-{stamp}"
  if out.exists() and (not out.is_dir() or any(out.iterdir())):
    raise FileExistsError(f"--out {out} exists and is not empty (results are never overwritten)")
  try:
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = rundir.acquire(out.parent, out.parent / LOCK.format(out.name), what=f"--out {out}")
  except OSError as e:
    raise OutputError(f"--out {out} is not writable: {e.strerror or e}") from e
  try:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):  # written meanwhile
      raise FileExistsError(f"--out {out} exists and is not empty (results are never overwritten)")
    sweep_staging(out)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=STAGING.format(out.name), dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(staging, 0o777 & ~umask)  # mkdtemp's 0700 would stay on the results
  except OSError as e:
    lock.release()
    if isinstance(e, FileExistsError):
      raise
    raise OutputError(f"--out {out} is not writable: {e.strerror or e}") from e
  return Claim(out, staging, lock)


def sweep_staging(out) -> list:
  """Removes the staging directories of out left by commands that were stopped (killed):
  the caller holds out's lock, so none of them is being written. Returns those removed."""
  stale = sorted(pathlib.Path(out).parent.glob(STAGING.format(pathlib.Path(out).name) + "*"))
  for path in stale:
    shutil.rmtree(path, ignore_errors=True)
    print(f"warning: removed {path}, the staging directory of a stopped command",
          file=sys.stderr)
  return stale


def abandon(claim: Claim) -> None:
  """The staging directory removed and the lock released: nothing of the results stays."""
  shutil.rmtree(claim.staging, ignore_errors=True)
  claim.lock.release()


@contextlib.contextmanager
def published(claim: Claim):
  """Renames the staging directory to out when the block succeeds, removes it otherwise;
  releases out's lock either way. Yields the staging directory."""
  try:
    yield claim.staging
    os.replace(claim.staging, claim.out)
  finally:
    abandon(claim)


def atomic(path, write):
  """write(tmp) then os.replace(tmp, path): the file is complete or absent. An OSError that
  names no file (a write into an open file: a full disk) names path."""
  tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
  try:
    write(tmp)
    os.replace(tmp, path)
  except OSError as e:
    if e.filename is None and e.errno:
      raise OSError(e.errno, os.strerror(e.errno), str(path)) from e
    raise


def write_npz(path, arrays):
  """An .npz of named arrays, atomically."""
  def write(tmp):
    with open(tmp, "wb") as f:
      np.savez(f, **arrays)
  atomic(path, write)


def _finite_or_none(x):
  """JSON-safe: NaN and inf become null, numpy scalars and arrays plain Python."""
  if isinstance(x, dict):
    return {str(k): _finite_or_none(v) for k, v in x.items()}
  if isinstance(x, np.ndarray):
    return _finite_or_none(x.tolist())
  if isinstance(x, (list, tuple)):
    return [_finite_or_none(v) for v in x]
  if isinstance(x, (bool, np.bool_)):
    return bool(x)
  if isinstance(x, (int, np.integer)):
    return int(x)
  if isinstance(x, (float, np.floating)):
    return float(x) if math.isfinite(x) else None
  return x


def write_json(path, obj):
  """Strict JSON (no NaN), atomically."""
  text = json.dumps(_finite_or_none(obj), indent=2, allow_nan=False) + "\n"
  atomic(path, lambda tmp: tmp.write_text(text))


# --- figures and the table -----------------------------------------------------------------
def figures(ep, out):
  """fig2_velocities.png and fig3_wrench.png of the qualitative episode; names written."""
  from detumble_jax import plots  # pylint: disable=import-outside-toplevel
  t = ep["time"]
  atomic(out / "fig2_velocities.png", lambda tmp: plots.velocity_figure(
      t, ep["v_deb"], ep["w_deb"], ep["v_base"], ep["w_base"], tmp))
  atomic(out / "fig3_wrench.png", lambda tmp: plots.wrench_figure(t, ep["wrench"], tmp))
  return ["fig2_velocities.png", "fig3_wrench.png"]


def _pm(s, fmt=".2e"):
  """'mean +/- std' of a mean_std dict ('-' without values)."""
  if not s["n"]:
    return "-"
  return f"{s['mean']:{fmt}} +/- {s['std']:{fmt}}"


def _momentum_line(res):
  """Momentum of the coupled system at the start -> at the end (means over stable episodes)."""
  start, end = res["initial_momentum"], res["final_momentum"]
  return (f"  system momentum, start -> end: |p| {start['linear_kgm_s']['mean']:.3g} -> "
          f"{_pm(end['linear_kgm_s'], '.3g')} kg m/s, |L| {start['angular_kgm2_s']['mean']:.3g} "
          f"-> {_pm(end['angular_kgm2_s'], '.3g')} kg m^2/s")


def report_lines(res):
  """The paper's table side by side with this policy's figures, then the other figures."""
  n, nst = res["episodes"], res["episodes"] - res["unstable"]
  lines = [f"{res['policy']} policy, {n} episodes ({nst} stable), residuals at "
           f"t = {res['t_final_s']:.1f} s",
           f"  {'':18}{'this policy':>24}   {'paper':>20}"]
  units = {"v_deb": "m/s", "v_base": "m/s", "w_deb": "rad/s", "w_base": "rad/s"}
  for k, unit in units.items():
    paper = res["paper"][k]
    label = f"|{k}| ({unit})"
    lines.append(f"  {label:18}{_pm(res['residuals'][k]):>24}   "
                 f"{paper['mean']:.1e} +/- {paper['std']:.1e}")
  t = res["time_to_detumble"]
  ir = res["impulse_ratio"]
  lines += [
      f"  all four below {res['success_threshold']:g}: {100 * res['success_rate']:.1f} % of episodes",
      f"  time to detumble: {_pm(t, '.2f')} s over {t['n']} detumbled episodes "
      f"({t['of'] - t['n']} never)",
      f"  thruster impulse int|f|dt: {_pm(res['impulse']['thrust_Ns'], '.3g')} N s = "
      f"{_pm(ir['thrust'], '.3g')} x |p0| (median {ir['thrust']['median']:.3g})",
      f"  wheel impulse int|tau|dt: {_pm(res['impulse']['wheel_Nms'], '.3g')} N m s = "
      f"{_pm(ir['wheel'], '.3g')} x |L0| (median {ir['wheel']['median']:.3g})",
      f"  arm joint work int sum|tau qdot|dt: {_pm(res['arm_work_J'], '.3g')} J",
      _momentum_line(res),
      f"  collisions: {res['collisions']['pair_steps']} pair-steps in "
      f"{res['collisions']['episodes']} episodes; unstable episodes: {res['unstable']}",
      f"  wall time: {res['wall_s']:.1f} s ({res['episodes_wall_s']:.1f} s for the episodes, "
      f"{res['workers']} workers)",
  ]
  return lines


def qualitative_summary(ep, draw, rp):
  """The qualitative episode's initial velocities and final residuals."""
  s = metrics.episode_summary(ep, rp.policy_dt)
  keep = ("final_v_deb", "final_v_base", "final_w_deb", "final_w_base", "time_to_detumble",
          "thrust_impulse", "wheel_impulse", "thrust_ratio", "wheel_ratio", "arm_work",
          "collisions", "unstable")
  return {"v0": draw.v0, "w0": draw.w0, "target": "nominal", **{k: s[k] for k in keep}}


DEFINITIONS = {
    "residuals": "mean and sample std over stable episodes of the Euclidean norm of the "
                 "true world-frame CoM velocity (m/s) or rate (rad/s) at the last step",
    "success_rate": "fraction of all episodes with all four residuals below the threshold",
    "time_to_detumble": "first time (s) after which all four stay below the threshold; "
                        "mean over the episodes that detumble (n of 'of')",
    "impulse": "int |f| dt and int |tau| dt of the applied base force and torque",
    "impulse_ratio": "thrust impulse / |p0|, wheel impulse / |L0|: p0 total linear momentum, "
                     "L0 angular momentum about the system CoM, at t = 0 (C MuJoCo "
                     "subtree_linvel / subtree_angmom of the world body). |p0| is a strict "
                     "floor for the thrust; thrust at the base CoM also changes L, so |L0| "
                     "bounds the wheels only where the thrust's moment is small",
    "final_momentum": "|p| and |L| of the coupled system (as p0, L0) after the last step: "
                      "what the controls left, whichever body carries it",
    "arm_work_J": "int sum_j |tau_j qdot_j| dt over the 14 arm joints, at the physics rate",
    "collisions": "pair-steps: sum over policy steps of the counted pairs in penetration",
    "unstable": "episodes stopped on a non-finite or implausibly fast state",
}
