"""Training: smoke run, checkpoints, resume, bad input, and a learning signal."""

import json
import pathlib
import shutil

from brax.training.agents.ppo import networks as ppo_networks
import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax.experiments import registry
from detumble_jax import checkpoints, config as config_lib, experiment, initial, metrics, policy
from detumble_jax import runlog, train


def rows(run_dir):
  return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def inference_fn(run_dir):
  """Brax's deterministic policy rebuilt from a run's config and newest checkpoint."""
  cfg = experiment.from_dict(checkpoints.read_config(run_dir))
  _, tree, _ = checkpoints.latest(run_dir)
  from brax.training.acme import running_statistics  # pylint: disable=import-outside-toplevel
  net = train.network_factory(cfg.network)(66, 20, preprocess_observations_fn=running_statistics.normalize)
  params = checkpoints.tree_to_params(tree)
  return ppo_networks.make_inference_fn(net)(params[:2], deterministic=True)


def test_smoke_run_writes_everything(smoke_run):
  for name in ("config.json", "metrics.jsonl", "training_curve.png"):
    assert (smoke_run / name).is_file(), name
  cfg = checkpoints.read_config(smoke_run)
  assert cfg["name"] == "smoke" and cfg["env"]["curriculum"]["fixed_level"] == -1.0
  step, tree, meta = checkpoints.latest(smoke_run)
  assert step == meta["env_steps"] == cfg["ppo"]["num_timesteps"]
  assert meta["curriculum_level"] == 1.0
  evals = [r for r in rows(smoke_run) if r["source"] == "eval"]
  total, n = cfg["ppo"]["num_timesteps"], cfg["ppo"]["num_evals"]
  # one per interval after the start: the first training step waits for no evaluation
  assert [r["env_steps"] for r in evals] == [k * total // (n - 1) for k in range(1, n)]
  assert len(list((smoke_run / "checkpoints").iterdir())) == n - 1  # one per evaluation
  for key in ("eval/episode_reward", "eval/episode_reward/wide", "eval/episode_final/v_deb",
              "curriculum_level"):
    assert key in evals[-1], key
  assert all(r["source"] == "eval" for r in rows(smoke_run))  # run.log_training_metrics off


def test_brax_training_episode_log_becomes_train_rows(tmp_path):
  """With run.log_training_metrics, Brax's episode logger hands its means to Recorder.progress."""
  from brax.training import logger  # pylint: disable=import-outside-toplevel
  from detumble_jax.env import METRIC_KEYS  # pylint: disable=import-outside-toplevel
  cfg = registry.load("smoke")
  recorder = runlog.Recorder(cfg, tmp_path, 0, True, None)
  log = logger.EpisodeMetricsLogger(steps_between_logging=1, progress_fn=recorder.progress)
  n = 4  # finished episodes, with the keys of Brax's EpisodeWrapper and of the env
  episode = {k: np.arange(n, dtype=np.float32) for k in ("sum_reward", "length", *METRIC_KEYS)}
  log.update_episode_metrics(episode, np.ones(n), {})
  recorder.close()
  (row,) = rows(tmp_path)
  assert row["source"] == "train" and row["env_steps"] == n
  assert row["episode/sum_reward"] == row["episode/reward/fine"] == pytest.approx(1.5)


def test_best_checkpoint_is_the_best_evaluated_one(smoke_run):
  """best/ holds the checkpoint whose evaluation had the lowest paper ratio, and the config."""
  scored = {r["env_steps"]: metrics.paper_ratio(
      {k: r[f"eval/episode_final/{k}"] for k in metrics.RESIDUALS})
            for r in rows(smoke_run) if r["source"] == "eval"}
  best_step = min(scored, key=scored.get)
  step, _, meta = checkpoints.latest(smoke_run / checkpoints.BEST_DIR)
  assert step == best_step and meta["paper_ratio"] == pytest.approx(scored[best_step])
  assert checkpoints.latest_meta(smoke_run / checkpoints.BEST_DIR) == meta
  assert runlog.best_score(smoke_run) == pytest.approx(scored[best_step])
  assert checkpoints.read_config(smoke_run / checkpoints.BEST_DIR) == checkpoints.read_config(smoke_run)


def test_checkpoint_loads_into_a_policy_that_acts(smoke_run):
  policy = inference_fn(smoke_run)
  obs = jax.random.normal(jax.random.PRNGKey(0), (5, 66))
  action, _ = policy(obs, jax.random.PRNGKey(1))
  assert action.shape == (5, 20) and np.all(np.isfinite(action))
  assert not np.allclose(action[0], action[1])  # it reads its observation
  if checkpoints.read_config(smoke_run)["network"]["distribution"] == "tanh_normal":
    assert np.all(np.abs(action) <= 1.0)  # the env clips a "normal" policy's mean instead


TIMING = ("eval/epoch_eval_time", "eval/sps", "eval/walltime")  # wall-clock, not results


def evaluation(row) -> dict:
  """A metrics row's evaluation results (its eval/ fields but the timings)."""
  return {k: v for k, v in row.items() if k.startswith("eval/") and k not in TIMING}


def test_resume_after_first_checkpoint_matches_straight_run(smoke_run, tmp_path, monkeypatch):
  """Killed while evaluating its first checkpoint, the run resumes from it: the evaluation it
  makes up is the straight run's row for that checkpoint, value for value (one device, the
  evaluator's fixed key), its training env starts at the curriculum level the straight run
  had there, and the rows, checkpoints and best/ are the straight run's."""
  killed = tmp_path / "killed"
  shutil.copytree(smoke_run, killed)
  steps = sorted(int(p.name) for p in (killed / "checkpoints").iterdir() if p.name.isdigit())
  for s in steps[1:]:  # as if killed right after the first checkpoint
    shutil.rmtree(killed / "checkpoints" / str(s))
  # a half-written checkpoint beyond it must never be picked
  (killed / "checkpoints" / "999999.orbax-checkpoint-tmp-0").mkdir()
  # killed during the first checkpoint's evaluation: no row for it yet
  kept = [r for r in rows(killed) if r["env_steps"] != steps[0]]
  (killed / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in kept))
  assert checkpoints.latest(killed)[0] == steps[0]
  wall_before = checkpoints.latest(killed)[2]["wall_s"]
  built = []  # the envs the resumed run trains on: ppo.train's arguments
  original = train.ppo_train_args
  monkeypatch.setattr(train, "ppo_train_args",
                      lambda cfg, done: built.append(original(cfg, done)) or built[-1])
  assert train.main(["--resume", str(killed), "--quiet"]) == 0
  straight = {(r["source"], r["env_steps"]): r for r in rows(smoke_run)}
  resumed = {(r["source"], r["env_steps"]): r for r in rows(killed)}
  made_up, want = resumed["eval", steps[0]], straight["eval", steps[0]]
  assert evaluation(want) and evaluation(made_up) == evaluation(want)
  assert made_up["curriculum_level"] == want["curriculum_level"] < 1.0  # mid-ramp
  (args,) = built
  env = args["environment"]
  num_envs = checkpoints.read_config(smoke_run)["ppo"]["num_envs"]
  assert env.schedule.start_steps_per_env * num_envs == steps[0]
  level = float(initial.curriculum_level(env.schedule.start_steps_per_env, env.config,
                                         env.schedule))
  assert level == pytest.approx(want["curriculum_level"])
  _, _, straight_meta = checkpoints.latest(smoke_run)
  _, _, resumed_meta = checkpoints.latest(killed)
  assert resumed_meta["env_steps"] == straight_meta["env_steps"]
  # the first checkpoint's row made up, the killed run's later ones written again, once;
  # wall_s counts on
  keys = [(r["source"], r["env_steps"]) for r in rows(killed)]
  assert len(keys) == len(set(keys)) and sorted(keys) == sorted(straight)
  assert resumed_meta["wall_s"] > wall_before and rows(killed)[-1]["wall_s"] > wall_before
  assert len(checkpoints.steps(killed / checkpoints.BEST_DIR)) == 1


def test_evaluator_env_is_the_same_at_every_resume_point():
  """So that a resumed run finds the evaluator's program in the compile cache; the training
  env's curriculum starts where the resume does, and the saved config holds no run state."""
  cfg = registry.load("smoke")
  saved, fresh, eval_env = train.prepared(cfg, 0)
  half = cfg.ppo.num_timesteps // 2
  saved_half, resumed, eval_env_half = train.prepared(cfg, half)
  assert saved_half == saved == experiment.to_json(registry.load("smoke"))
  per_env = cfg.ppo.num_timesteps // cfg.ppo.num_envs
  assert fresh["environment"].schedule == initial.Schedule(per_env, 0)
  assert resumed["environment"].schedule == initial.Schedule(per_env, half // cfg.ppo.num_envs)
  assert eval_env.config == eval_env_half.config and eval_env.schedule == eval_env_half.schedule
  assert eval_env.config.curriculum.fixed_level == 1.0  # the full distribution


def test_resume_of_a_finished_run_does_nothing(smoke_run, capsys):
  assert train.main(["--resume", str(smoke_run), "--quiet"]) == 0
  assert "already complete" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--exp", "nope"], "unknown experiment 'nope'"),
    (["--exp", "smoke", "--set", "ppo.no_such_key=1"], "unknown config key"),
    (["--exp", "smoke", "--set", "env.action.kappa=2.0"], "action.kappa"),
    (["--exp", "smoke", "--set", "ppo.learning_rate=fast"], "bad value for ppo.learning_rate"),
    (["--exp", "smoke", "--set", "ppo.learning_rate_schedule_min_lr=0.1"],
     "learning_rate_schedule_min_lr"),
    (["--exp", "smoke", "--out", "/proc/forbidden/run"],
     "No such file or directory: /proc/forbidden"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
  assert train.main(argv + ["--quiet"]) == 2
  err = capsys.readouterr().err.strip()
  assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("text, value", [("false", False), ("True", True), ("False", False)])
def test_set_reads_booleans_as_python_and_shells_write_them(text, value):
  cfg = registry.load("smoke")
  experiment.apply_override(cfg, f"run.log_training_metrics={text}")
  assert cfg.run.log_training_metrics is value


def test_corrupt_checkpoint_is_a_clear_error(smoke_run, tmp_path, capsys):
  """Every checkpoint corrupt (with an intact older one, resume falls back to it: test_runs)."""
  broken = tmp_path / "broken"
  shutil.copytree(smoke_run, broken)
  for f in (broken / "checkpoints").rglob("*"):
    if f.is_file() and "params" in f.parts and "manifest" in f.name:
      f.write_bytes(b"garbage")
  assert train.main(["--resume", str(broken), "--quiet"]) == 2
  assert "unreadable" in capsys.readouterr().err


def test_existing_results_are_never_overwritten(smoke_run, capsys):
  assert train.main(["--exp", "smoke", "--out", str(smoke_run), "--quiet"]) == 2
  assert "not empty" in capsys.readouterr().err


def test_missing_run_directory_is_a_clear_error(tmp_path, capsys):
  assert train.main(["--resume", str(tmp_path / "nothing"), "--quiet"]) == 2
  assert "no config.json" in capsys.readouterr().err


def test_gpu_xla_flags_are_added_and_never_replace_the_users(monkeypatch):
  monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_triton_gemm_any=True --xla_dump_to=/tmp/x")
  assert train.set_gpu_xla_flags() == "--xla_gpu_triton_gemm_any=True --xla_dump_to=/tmp/x"
  monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
  assert train.set_gpu_xla_flags() == "--xla_dump_to=/tmp/x " + " ".join(train.GPU_XLA_FLAGS)
  monkeypatch.delenv("XLA_FLAGS")
  assert train.set_gpu_xla_flags() == " ".join(train.GPU_XLA_FLAGS)


def test_config_saved_before_a_key_existed_replays_as_it_ran():
  """A saved env without the keys added later gets their old behaviour, not today's default."""
  saved = json.loads(experiment.to_json(registry.load("paper")))
  del saved["env"]["observation"]
  saved["env"]["solver"]["max_geom_pairs"] = 2
  cfg = experiment.from_dict(saved)
  assert cfg.env.observation.rate_encoding == "linear"
  assert not cfg.env.observation.encode_qdot
  assert cfg.env.solver.max_geom_pairs == 2  # saved values win over defaults
  assert cfg.env.solver.iterations == saved["env"]["solver"]["iterations"]
  del saved["env"]["solver"]["max_geom_pairs"]
  assert experiment.from_dict(saved).env.solver.max_geom_pairs == -1  # every pair, as it ran
  saved["env"]["curriculum"].update(total_steps_per_env=12000, start_steps_per_env=6000)
  curriculum = experiment.from_dict(saved).env.curriculum  # the run state, once in the config
  assert "total_steps_per_env" not in curriculum and "start_steps_per_env" not in curriculum
  paper = registry.load("paper")
  today = experiment.from_dict(json.loads(experiment.to_json(paper)))
  for dotted in experiment.LEGACY_VALUES:  # a config saved today replays with today's values
    assert config_lib.lookup(today.env, dotted) == config_lib.lookup(paper.env, dotted)


def test_settings_saved_before_a_key_existed_replay_as_they_ran():
  """A saved network, PPO or run section without a key added later gets the value its run
  had (experiment.LEGACY_SETTINGS), and a config of today keeps its own."""
  saved = json.loads(experiment.to_json(registry.load("paper")))
  for dotted in experiment.LEGACY_SETTINGS:
    section, key = dotted.split(".")
    del saved[section][key]
  cfg = experiment.from_dict(saved)
  experiment.validate(cfg)
  for dotted, old in experiment.LEGACY_SETTINGS.items():
    assert config_lib.lookup(cfg, dotted) == old, dotted
  today = registry.load("paper")
  again = experiment.from_dict(json.loads(experiment.to_json(today)))
  assert experiment.to_json(again) == experiment.to_json(today)


@pytest.mark.parametrize("name", registry.names())
def test_every_experiment_loads_validates_and_round_trips(name):
  cfg = registry.load(name)
  experiment.validate(cfg)
  assert cfg.name == name
  assert experiment.to_json(experiment.from_dict(json.loads(experiment.to_json(cfg)))) == experiment.to_json(cfg)


@pytest.mark.parametrize("saved", sorted(pathlib.Path(__file__).parents[1].glob("results/training/*/config.json")),
                         ids=lambda p: p.parent.name)
def test_recorded_training_runs_configs_rebuild(saved):
  """The configs of the recorded GPU runs (results/training) still rebuild and validate."""
  experiment.validate(experiment.from_dict(json.loads(saved.read_text())))


def _flat(d, prefix=""):
  """A nested dict as {dotted key: value}."""
  out = {}
  for k, v in d.items():
    out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
  return out


def test_paper_rsl_is_paper_with_rsl_rl_update_structure():
  """It differs from paper where its docstring says: 20 Adam steps per iteration, and paper's
  settings of its day (260 iterations, no system term, tanh_normal)."""
  paper = _flat(json.loads(experiment.to_json(registry.load("paper"))))
  rsl = _flat(json.loads(experiment.to_json(registry.load("paper_rsl"))))
  changed = {k for k in paper if paper[k] != rsl[k]}
  assert changed == {"name", "ppo.num_minibatches", "ppo.batch_size", "ppo.num_timesteps",
                     "env.reward.w_v_sys", "env.reward.w_w_sys", "network.distribution"}
  assert rsl["env.reward.w_v_sys"] == rsl["env.reward.w_w_sys"] == 0.0  # as it was trained
  assert rsl["network.distribution"] == "tanh_normal"
  assert rsl["ppo.num_timesteps"] == 102_236_160
  assert rsl["ppo.num_minibatches"] * rsl["ppo.num_updates_per_batch"] == 20
  assert rsl["ppo.batch_size"] * rsl["ppo.num_minibatches"] == paper["ppo.num_envs"]


@pytest.mark.parametrize("distribution", policy.DISTRIBUTIONS)
def test_policy_head_init_scale_scales_only_the_output_layer(distribution):
  """Scale 1 is Brax's init; 0.01 shrinks the output layer alone, so the first deterministic
  actions are 1 % of Brax's (about the zero action)."""
  from brax.training.acme import running_statistics, specs  # pylint: disable=import-outside-toplevel
  cfg = registry.load("smoke")
  cfg.network.distribution = distribution
  brax_init = train.network_factory(cfg.network)(66, 20)
  cfg.network.policy_head_init_scale = 0.01
  small = train.network_factory(cfg.network)(66, 20)
  key = jax.random.PRNGKey(0)
  p1, p2 = brax_init.policy_network.init(key), small.policy_network.init(key)
  head = "/".join(policy.output_layer(distribution, len(cfg.network.policy_hidden)))
  for (path, a), (_, b) in zip(jax.tree_util.tree_leaves_with_path(p1),
                               jax.tree_util.tree_leaves_with_path(p2)):
    name = "/".join(k.key for k in path)
    np.testing.assert_allclose(b, a * (0.01 if name.startswith(f"params/{head}/") else 1.0),
                               rtol=1e-6)
  obs = jax.random.normal(jax.random.PRNGKey(1), (64, 66))
  norm = running_statistics.init_state(specs.Array((66,), jp.float32))
  act = lambda nets, p: np.asarray(ppo_networks.make_inference_fn(nets)(
      (norm, p), deterministic=True)(obs, key)[0], np.float64)
  a1, a2 = act(brax_init, p1), act(small, p2)
  expected = np.tanh(0.01 * np.arctanh(a1)) if distribution == "tanh_normal" else 0.01 * a1
  np.testing.assert_allclose(a2, expected, rtol=1e-3, atol=1e-6)
  assert np.abs(a1).max() > 0.3 and np.abs(a2).max() < 0.03


def test_frozen_heap_freezes_within_and_leaves_a_callers_freeze_alone():
  import gc  # pylint: disable=import-outside-toplevel
  gc.unfreeze()  # the session's own freeze (conftest), made again at the end
  try:
    with train.frozen_heap():
      assert gc.get_freeze_count() > 0
    assert gc.get_freeze_count() == 0
    gc.freeze()  # a caller's
    before = gc.get_freeze_count()
    with train.frozen_heap():
      pass
    assert gc.get_freeze_count() >= before
  finally:
    gc.freeze()
