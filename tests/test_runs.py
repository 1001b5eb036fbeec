"""Runs that cannot be lost: one owner per run directory, every check before any write, the
best/ selection, divergence, and resume (fallback, unique metrics rows, wall time)."""

import hashlib
import json
import os
import pathlib
import shutil
import subprocess

import numpy as np
import pytest

from detumble_jax.experiments import registry
from detumble_jax import checkpoints, eval as eval_lib, experiment, metrics, policy, rundir, runlog, train


# --- helpers -------------------------------------------------------------------------------
def copy_run(smoke_run, dst) -> pathlib.Path:
  shutil.copytree(smoke_run, dst)
  return dst


def snapshot(run) -> dict:
  """md5 of the run's configs and metrics, and the listing of its checkpoint folders."""
  md5 = lambda p: hashlib.md5(p.read_bytes()).hexdigest() if p.is_file() else None
  listing = lambda d: sorted(str(p.relative_to(d)) for p in d.rglob("*")) if d.is_dir() else None
  return {"config": md5(run / "config.json"), "best_config": md5(run / "best" / "config.json"),
          "metrics": md5(run / "metrics.jsonl"), "checkpoints": listing(run / "checkpoints"),
          "best": listing(run / "best"), "top": sorted(p.name for p in run.iterdir())}


def rows(run):
  return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def one_error_line(capsys) -> str:
  err = capsys.readouterr().err
  lines = err.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("error: "), err
  return lines[0]


def ckpt_steps(run_dir):
  return sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())


def dead_pid() -> int:
  proc = subprocess.Popen(["true"])
  proc.wait()
  return proc.pid


def resume_refused(run, argv, capsys) -> str:
  """Runs train --resume run argv; asserts exit 2, one error line, the run unchanged."""
  before = snapshot(run)
  assert train.main(["--resume", str(run), "--quiet", *argv]) == 2
  line = one_error_line(capsys)
  assert snapshot(run) == before
  return line


# --- 1: a resumed run keeps its network ------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ("network.policy_hidden=[64,64]", "keeps its checkpoint's network"),
    ("network.distribution=tanh_normal", "keeps its checkpoint's network"),
    ("network.activation=relu", "keeps its checkpoint's network"),
])
def test_resume_that_changes_the_network_is_refused(override, message, smoke_run, tmp_path, capsys):
  run = copy_run(smoke_run, tmp_path / "r")
  assert message in resume_refused(run, ["--set", override], capsys)
  assert train.main(["--resume", str(run), "--quiet"]) == 0  # still resumable
  assert "already complete" in capsys.readouterr().out


def test_hand_edited_layer_sizes_are_refused_against_the_checkpoint(smoke_run, tmp_path, capsys):
  run = copy_run(smoke_run, tmp_path / "r")
  cfg = json.loads((run / "config.json").read_text())
  cfg["network"]["policy_hidden"] = [64, 64]
  (run / "config.json").write_text(json.dumps(cfg))
  line = resume_refused(run, [], capsys)
  assert "does not fit the config's network" in line and "(32, 20)" in line


def test_checkpoint_shapes_match_the_network_the_config_gives(smoke_run):
  cfg = experiment.from_dict(checkpoints.read_config(smoke_run))
  _, tree, _ = checkpoints.latest(smoke_run)
  train.check_network(tree, cfg)
  cfg.network.value_hidden = (32, 32, 32)
  with pytest.raises(checkpoints.CheckpointError, match="value/params/hidden_2"):
    train.check_network(tree, cfg)


# --- 2: only a run directory resumes ---------------------------------------------------------
@pytest.mark.parametrize("where, message", [
    ("best", "is the best/ checkpoint of run"),
    ("checkpoints", "is a checkpoints folder"),
    ("checkpoints/STEP", "is one checkpoint"),
    ("copied-best", "holds a best/ checkpoint"),
])
def test_resume_of_best_or_checkpoints_is_refused(where, message, smoke_run, tmp_path, capsys):
  run = copy_run(smoke_run, tmp_path / "r")
  shutil.copytree(run / "best", tmp_path / "copied-best")
  target = (tmp_path / "copied-best" if where == "copied-best"
            else run / where.replace("STEP", str(ckpt_steps(run)[-1])))
  before = snapshot(run), snapshot(tmp_path / "copied-best")
  assert train.main(["--resume", str(target), "--quiet"]) == 2
  assert message in one_error_line(capsys)
  assert (snapshot(run), snapshot(tmp_path / "copied-best")) == before
  assert not (run / "best" / "best").exists()


# --- 3, 4 and 7: new-run input refused before anything is written ----------------------------
@pytest.mark.parametrize("argv, message", [
    (["--set", "run.keep_checkpoints=0"], "run.keep_checkpoints"),
    (["--set", "ppo.entropy_cost=1e999"], "not finite: ppo.entropy_cost = inf"),
    (["--set", "env.reward.w_v=nan"], "bad value for env.reward.w_v"),
    (["--set", "network.activation=foo"], "network.activation = 'foo'"),
    (["--set", "ppo.learning_rate_schedule=FOO"], "ppo.learning_rate_schedule = 'FOO'"),
    (["--set", "network.policy_hidden=[0]"], "network.policy_hidden"),
    (["--set", "env.timing.physics_dt=0.002"], "timestep"),  # the scene's is 0.005
    (["--bogus-flag"], "unrecognized arguments: --bogus-flag"),
    (["--seed", "abc"], "--seed"),
])
def test_bad_new_run_is_one_line_and_writes_nothing(argv, message, tmp_path, capsys):
  out = tmp_path / "out"
  assert train.main(["--exp", "smoke", "--out", str(out), "--quiet", *argv]) == 2
  assert message in one_error_line(capsys)
  assert not out.exists() and not list(tmp_path.iterdir())


def test_new_run_that_fails_before_its_first_checkpoint_leaves_nothing(tmp_path, monkeypatch):
  """What a failure inside training wrote is removed: the same --out can be used again."""
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel

  def fails(**kwargs):
    raise RuntimeError("inside training")

  monkeypatch.setattr(ppo, "train", fails)
  empty = tmp_path / "empty"
  empty.mkdir()
  for out in (tmp_path / "new", empty):  # a bug: its traceback and exit code 1 (cli.run_main)
    assert train.main(["--exp", "smoke", "--out", str(out), "--quiet"]) == 1
  assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"] and not list(empty.iterdir())


def test_activations_are_the_numpy_policys_and_jaxs():
  import jax  # pylint: disable=import-outside-toplevel
  assert all(callable(getattr(jax.nn, name, None)) for name in policy.ACTIVATIONS)


def test_learning_rate_schedules_are_brax_ppos():
  from brax.training.agents.ppo import optimizer  # pylint: disable=import-outside-toplevel
  assert experiment.LR_SCHEDULES == tuple(s.value for s in optimizer.LRSchedule)


# --- 7: config files' structure and types ----------------------------------------------------
def _smoke_dict():
  return json.loads(experiment.to_json(registry.load("smoke")))


def _edited(path, value):
  d = _smoke_dict()
  node = d
  for key in path[:-1]:
    node = node[key]
  node[path[-1]] = value
  return d


@pytest.mark.parametrize("saved, message", [
    ([1, 2], "JSON object, not a list"),
    ({k: v for k, v in _smoke_dict().items() if k != "env"}, "no env section"),
    (_edited(["ppo"], [1]), "a list as its ppo section"),
    (_edited(["env", "timing", "episode_steps"], "abc"), "env.timing.episode_steps: 'abc'"),
    (_edited(["ppo", "num_envs"], 8.5), "ppo.num_envs"),
    (_edited(["ppo", "no_such_key"], 1), "unknown config key ppo.no_such_key"),
    (_edited(["network", "policy_hidden"], [32, "x"]), "network.policy_hidden"),
    (_edited(["run", "log_training_metrics"], "yes"), "run.log_training_metrics"),
])
def test_config_structure_and_types_are_one_config_error(saved, message):
  with pytest.raises(experiment.ConfigError) as e:
    experiment.validate(experiment.from_dict(saved))
  assert message in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("saved", [[1, 2], {"name": "smoke"},
                                   _edited(["env", "timing", "episode_steps"], "abc")],
                         ids=["list", "no env", "wrong type"])
def test_resume_and_eval_of_a_broken_config_are_one_line(saved, smoke_run, tmp_path, capsys):
  run = copy_run(smoke_run, tmp_path / "r")
  (run / "config.json").write_text(json.dumps(saved))
  resume_refused(run, [], capsys)
  out = tmp_path / "eval-out"
  assert eval_lib.main(["--checkpoint", str(run), "--episodes", "1", "--out", str(out)]) == 2
  one_error_line(capsys)
  assert not out.exists()


def test_a_float_saved_as_an_int_still_takes_a_fraction():
  d = _edited(["ppo", "learning_rate"], 1)  # a hand edit: JSON's 1 for 1.0
  cfg = experiment.from_dict(d)
  experiment.apply_override(cfg, "ppo.learning_rate=3e-4")
  assert cfg.ppo.learning_rate == 3e-4


# --- 4: the best/ selection and divergence ---------------------------------------------------
GOOD = {"eval/episode_unstable": 0.0, **{f"eval/episode_final/{k}": metrics.PAPER[k][0]
                                         for k in metrics.RESIDUALS}}


@pytest.mark.parametrize("change", [
    {"eval/episode_unstable": 0.25},  # one episode in four stopped as unstable
    {"eval/episode_final/w_deb": float("nan")},
    {"eval/episode_final/v_deb": float("inf")},
    {"eval/episode_unstable": None},
])
def test_unstable_or_non_finite_evaluation_scores_as_failure(change):
  assert runlog.evaluation_score(GOOD) == pytest.approx(1.0)
  bad = {**GOOD, **change}
  bad = {k: v for k, v in bad.items() if v is not None}
  assert runlog.evaluation_score(bad) == float("inf")
  # even with every residual at zero, as the env reports an unstable episode's
  zero = {**bad, **{f"eval/episode_final/{k}": 0.0 for k in metrics.RESIDUALS}}
  if "eval/episode_unstable" in change:
    assert runlog.evaluation_score(zero) == float("inf")


def _recorder(tmp_path):
  cfg = registry.load("smoke")
  return runlog.Recorder(cfg, tmp_path, 0, True, None)


def _params(smoke_run):
  _, tree, _ = checkpoints.latest(smoke_run)
  return checkpoints.tree_to_params(tree)


def test_best_holds_one_step_and_never_an_unstable_one(smoke_run, tmp_path):
  recorder = _recorder(tmp_path)
  params = _params(smoke_run)
  try:
    recorder.keep_if_best(10, params, recorder.meta(10), {**GOOD, "eval/episode_unstable": 1.0,
                                                           "eval/episode_final/v_deb": 0.0})
    assert checkpoints.steps(tmp_path / "best") == []
    recorder.keep_if_best(20, params, recorder.meta(20), GOOD)
    worse = {**GOOD, "eval/episode_final/v_deb": 10 * GOOD["eval/episode_final/v_deb"]}
    recorder.keep_if_best(30, params, recorder.meta(30), worse)
    better = {**GOOD, "eval/episode_final/v_deb": 0.1 * GOOD["eval/episode_final/v_deb"]}
    recorder.keep_if_best(40, params, recorder.meta(40), better)
  finally:
    recorder.close()
  assert checkpoints.steps(tmp_path / "best") == [40]
  assert checkpoints.latest_meta(tmp_path / "best")["paper_ratio"] == pytest.approx(0.775)


def test_non_finite_parameters_are_not_saved(smoke_run, tmp_path):
  import jax  # pylint: disable=import-outside-toplevel
  norm, pol, value = _params(smoke_run)
  pol = jax.tree.map(lambda x: x * np.nan, pol)
  recorder = _recorder(tmp_path)
  try:
    with pytest.raises(runlog.TrainingError, match="not finite.*no checkpoint was saved"):
      recorder.save(64, None, (norm, pol, value))
  finally:
    recorder.close()
  assert checkpoints.steps(tmp_path) == [] and not (tmp_path / "metrics.jsonl").exists()


def fake_ppo(monkeypatch, diverge):
  """Brax's ppo.train replaced by one that trains nothing: it hands the restored parameters
  to policy_params_fn at the start, and (diverge) NaN ones after its budget. Returns the
  keyword arguments it was called with."""
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  calls = {}

  def fake(**kwargs):
    calls.update(kwargs)
    params = kwargs["restore_params"]
    kwargs["policy_params_fn"](0, None, params)
    if diverge:
      nan = lambda x: x * np.nan if np.issubdtype(x.dtype, np.floating) else x
      kwargs["policy_params_fn"](kwargs["num_timesteps"], None, jax.tree.map(nan, params))
    return None, params, {}

  monkeypatch.setattr(ppo, "train", fake)
  return calls


def test_diverging_run_stops_with_one_line_and_keeps_its_last_checkpoint(
    smoke_run, tmp_path, capsys, monkeypatch):
  run = copy_run(smoke_run, tmp_path / "r")
  first = ckpt_steps(run)[0]
  for s in ckpt_steps(run)[1:]:
    shutil.rmtree(run / "checkpoints" / str(s))
  before = snapshot(run)
  fake_ppo(monkeypatch, diverge=True)
  assert train.main(["--resume", str(run), "--quiet"]) == 2
  line = one_error_line(capsys)
  assert "training diverged" in line and f"env step {first}, is intact" in line
  after = snapshot(run)
  assert after["checkpoints"] == before["checkpoints"] and after["best"] == before["best"]
  assert checkpoints.is_finite(checkpoints.latest(run)[1])
  assert len(checkpoints.steps(run / "best")) == 1 and not (run / rundir.LOCK_FILE).exists()


# --- 5: one owner per run directory ----------------------------------------------------------
def test_resume_of_a_live_run_is_refused(smoke_run, tmp_path, capsys):
  run = copy_run(smoke_run, tmp_path / "r")
  with rundir.locked(run):  # as a training process holds it
    before = snapshot(run)
    assert train.main(["--resume", str(run), "--quiet"]) == 2
    assert f"is in use by pid {os.getpid()}" in one_error_line(capsys)
    assert snapshot(run) == before
  assert not (run / rundir.LOCK_FILE).exists()


def test_stale_lock_of_a_dead_process_is_taken_over_with_one_warning(smoke_run, tmp_path, capsys):
  run = copy_run(smoke_run, tmp_path / "r")
  pid = dead_pid()
  (run / rundir.LOCK_FILE).write_text(f"{pid} somehost\n")
  assert train.main(["--resume", str(run), "--quiet"]) == 0
  out = capsys.readouterr()
  assert "already complete" in out.out
  (warning,) = out.err.strip().splitlines()
  assert warning.startswith("warning: ") and f"pid {pid} on somehost" in warning
  assert not (run / rundir.LOCK_FILE).exists()


def test_lock_is_exclusive_and_released(tmp_path):
  with rundir.locked(tmp_path) as lock:
    assert lock.stale_owner is None
    assert (tmp_path / rundir.LOCK_FILE).read_text().split()[0] == str(os.getpid())
    with pytest.raises(rundir.RunDirError, match="is in use by"):
      rundir.acquire(tmp_path)
    assert rundir.is_empty(tmp_path)
  assert not list(tmp_path.iterdir())
  with rundir.locked(tmp_path):  # free again
    pass


def test_new_directory_is_the_only_way_to_a_run_dir(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  first = rundir.new_directory(None, "stem")
  assert first.parent == pathlib.Path("runs") and first.name.startswith("stem-") and first.is_dir()
  (first / "x").write_text("")
  second = rundir.new_directory(None, "stem")  # in the same second: a suffix
  assert second != first and rundir.is_empty(second)
  with pytest.raises(FileExistsError, match="not empty"):
    rundir.new_directory(first, "stem")
  with pytest.raises(FileExistsError, match="not a directory"):
    rundir.new_directory(first / "x", "stem")
  assert rundir.new_directory(tmp_path / "a" / "b", "stem").is_dir()


# --- smaller: metrics rows, wall time, fallback ----------------------------------------------
def test_metrics_rows_stay_unique_per_source_and_step(tmp_path):
  """A resume drops the rows after its checkpoint (Brax's training-episode rows too), and a
  row whose (source, env_steps) is written already is not written again."""
  made = [{"source": s, "env_steps": n, "wall_s": 1.0}
          for n in (64, 128, 192) for s in ("train", "eval")]
  (tmp_path / "metrics.jsonl").write_text(
      "".join(json.dumps(r) + "\n" for r in made + made[:1]) + '{"source": "ev')  # torn line
  assert runlog.trim_metrics(tmp_path, 128) == 3
  assert [runlog.row_key(r) for r in rows(tmp_path)] == [
      ("train", 64), ("eval", 64), ("train", 128), ("eval", 128)]
  recorder = _recorder(tmp_path)
  try:
    recorder.done_before = 128
    recorder.progress(0, {"episode/sum_reward": 1.0})  # ('train', 128): written already
    recorder.progress(64, {"episode/sum_reward": 1.0})
    recorder.progress(64, {"episode/sum_reward": 2.0})
  finally:
    recorder.close()
  keys = [runlog.row_key(r) for r in rows(tmp_path)]
  assert keys[-1] == ("train", 192) and len(keys) == len(set(keys)) == 5


def test_resume_falls_back_past_a_corrupt_checkpoint(smoke_run, tmp_path, capsys, monkeypatch):
  """The newest checkpoint is corrupt: one warning line, it is moved aside, and the resume
  starts from the older one, whose rows it keeps (the later ones dropped)."""
  run = copy_run(smoke_run, tmp_path / "r")
  older, newest = ckpt_steps(run)[-2:]
  for f in (run / "checkpoints" / str(newest) / "params").rglob("*"):
    if f.is_file() and "manifest" in f.name:
      f.write_bytes(b"garbage")
  calls = fake_ppo(monkeypatch, diverge=False)
  assert train.main(["--resume", str(run), "--quiet"]) == 0
  (warning,) = capsys.readouterr().err.strip().splitlines()
  assert warning.startswith("warning: ") and f"checkpoint {newest} (unreadable" in warning
  assert f"resuming from env step {older}" in warning
  assert (run / checkpoints.UNREADABLE_DIR / str(newest)).is_dir()
  assert ckpt_steps(run) == [older] and checkpoints.latest(run)[0] == older
  _, tree, _ = checkpoints.latest(run)
  np.testing.assert_array_equal(calls["restore_params"][0].mean, tree["normalizer"]["mean"])
  assert calls["num_timesteps"] == checkpoints.read_config(run)["ppo"]["num_timesteps"] - older
  assert max(r["env_steps"] for r in rows(run)) == older


def test_records_name_the_project_s_files_relative_to_its_root(tmp_path, monkeypatch):
  root = rundir.PROJECT_ROOT
  assert rundir.recorded_path(root / "checkpoints" / "paper") == "checkpoints/paper"
  monkeypatch.chdir(root)
  assert rundir.recorded_path("checkpoints/paper/../paper") == "checkpoints/paper"
  assert rundir.recorded_path(tmp_path / "run" / "best") == str((tmp_path / "run" / "best").resolve())
