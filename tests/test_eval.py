"""The NumPy policy against Brax, the evaluation statistics, and the eval command."""

import json
import math
import pathlib
import shutil
import subprocess
import sys

import jax
from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax.experiments import registry
from detumble_jax import checkpoints, eval as eval_lib, experiment, metrics, policy, replay

ROOT = pathlib.Path(__file__).resolve().parents[1]
EPISODES = 4


# --- policy --------------------------------------------------------------------------------
def brax_policy(run_dir):
  """Brax's own deterministic inference function for a run's newest checkpoint."""
  from brax.training.acme import running_statistics  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  cfg = experiment.from_dict(checkpoints.read_config(run_dir))
  _, tree, _ = checkpoints.latest(run_dir)
  nets = train.network_factory(cfg.network)(66, 20, preprocess_observations_fn=running_statistics.normalize)
  infer = ppo_networks.make_inference_fn(nets)(checkpoints.tree_to_params(tree), deterministic=True)
  return jax.jit(lambda obs: infer(obs, jax.random.PRNGKey(0))[0]), tree


def test_numpy_policy_equals_brax_inference(smoke_run):
  """On observations around the normaliser's statistics and on a replayed episode's."""
  infer, tree = brax_policy(smoke_run)
  pol = checkpoints.load_policy(smoke_run)
  norm = tree["normalizer"]
  rng = np.random.default_rng(0)
  obs = norm["mean"] + 3.0 * norm["std"] * rng.normal(size=(256, 66))
  cfg = experiment.from_dict(checkpoints.read_config(smoke_run)).env
  rp = replay.Replayer(cfg)
  ep = replay.run_episode(rp, rp.draw(rng.random(13)), pol, rng.normal(size=(21, 6)), steps=20)
  obs = np.concatenate([obs, ep["obs"]]).astype(np.float32)
  expected = np.asarray(infer(jp.asarray(obs)))
  got = np.stack([pol(o) for o in obs])
  assert got.shape == (len(obs), 20)
  assert np.max(np.abs(got - expected)) < 1e-5
  assert np.max(np.abs(pol(obs) - expected)) < 1e-5  # batched too
  assert pol.step == checkpoints.latest(smoke_run)[0]


@pytest.mark.parametrize("distribution", policy.DISTRIBUTIONS)
def test_numpy_policy_equals_brax_for_each_distribution(distribution):
  """Freshly initialised Brax networks of each distribution, with a non-trivial normaliser."""
  from brax.training.acme import running_statistics, specs  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import networks as ppo_networks  # pylint: disable=import-outside-toplevel
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  cfg = registry.load("smoke")
  cfg.network.distribution = distribution
  nets = train.network_factory(cfg.network)(
      66, 20, preprocess_observations_fn=running_statistics.normalize)
  rng = np.random.default_rng(1)
  norm = running_statistics.init_state(specs.Array((66,), jp.float32))
  norm = running_statistics.update(norm, jp.asarray(rng.normal(2.0, 3.0, (512, 66)), jp.float32))
  pol_params = nets.policy_network.init(jax.random.PRNGKey(3))
  # a mean far from zero, so the 'normal' mode leaves [-1, 1] and tanh_normal's saturates
  pol_params = jax.tree_util.tree_map(lambda x: x * 3.0, pol_params)
  params = (norm, pol_params, nets.value_network.init(jax.random.PRNGKey(4)))
  infer = ppo_networks.make_inference_fn(nets)(params[:2], deterministic=True)
  obs = jp.asarray(rng.normal(2.0, 6.0, (64, 66)), jp.float32)
  expected = np.asarray(infer(obs, jax.random.PRNGKey(0))[0])
  got = policy.from_tree(checkpoints.params_to_tree(params), cfg)(np.asarray(obs))
  np.testing.assert_allclose(got, expected, atol=1e-5)
  assert (np.abs(expected) > 1.0).any() == (distribution == "normal")


@pytest.mark.parametrize("built", policy.DISTRIBUTIONS)
def test_policy_rejects_a_layout_of_another_distribution(built):
  """A parameter tree read as the other distribution, or as an unknown one, is one clear
  PolicyError."""
  from brax.training.acme import running_statistics, specs  # pylint: disable=import-outside-toplevel
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  cfg = registry.load("smoke")
  cfg.network.distribution = built
  nets = train.network_factory(cfg.network)(66, 20)
  norm = running_statistics.init_state(specs.Array((66,), jp.float32))
  tree = checkpoints.params_to_tree(
      (norm, nets.policy_network.init(jax.random.PRNGKey(0)), {}))
  policy.from_tree(tree, cfg)  # its own layout reads
  cfg.network.distribution, = set(policy.DISTRIBUTIONS) - {built}
  with pytest.raises(policy.PolicyError, match="lack layer"):
    policy.from_tree(tree, cfg)
  cfg.network.distribution = "beta"
  with pytest.raises(policy.PolicyError, match="distribution"):
    policy.from_tree(tree, cfg)


@pytest.mark.parametrize("name", sorted(policy.ACTIVATIONS))
def test_activations_match_jax_nn(name):
  x = np.linspace(-8.0, 8.0, 1601, dtype=np.float32)
  np.testing.assert_allclose(policy.ACTIVATIONS[name](x), np.asarray(getattr(jax.nn, name)(x)),
                             atol=2e-6, rtol=1e-5)


def test_policy_rejects_a_mismatched_network(smoke_run):
  cfg = experiment.from_dict(checkpoints.read_config(smoke_run))
  _, tree, _ = checkpoints.latest(smoke_run)
  cfg.network.policy_hidden = (64, 64)
  with pytest.raises(policy.PolicyError, match="hidden_0"):
    policy.from_tree(tree, cfg)
  cfg.network.policy_hidden = (32,)
  with pytest.raises(policy.PolicyError):
    policy.from_tree(tree, cfg)


def test_zero_and_baseline_policies():
  from detumble_jax import config as config_lib, model  # pylint: disable=import-outside-toplevel
  assert np.array_equal(policy.make_policy("zero", None, None)(np.ones(66)), np.zeros(20))
  cfg = config_lib.default_config()
  act = policy.make_policy("baseline", cfg, model.load_model(cfg))(np.zeros(66))
  assert act.shape == (20,) and np.all(np.abs(act) <= 1.0)
  with pytest.raises(policy.PolicyError, match="unknown policy"):
    policy.make_policy("lqr", None, None)


# --- statistics ------------------------------------------------------------------------------
def test_time_to_detumble():
  t = np.arange(5) * 0.02
  lo, hi = np.full(4, 1e-4), np.full(4, 1e-4)
  hi[2] = 2e-3  # one residual above the threshold
  assert metrics.time_to_detumble(np.stack([hi, lo, hi, lo, lo]), t) == pytest.approx(0.06)
  assert metrics.time_to_detumble(np.stack([lo] * 5), t) == 0.0
  assert math.isnan(metrics.time_to_detumble(np.stack([lo, lo, lo, lo, hi]), t))


def test_impulse_mean_std_ratio():
  # |(3, 4, 0)| = 5, |0| = 0, |(1, 2, 2)| = 3: (5 + 0 + 3) * 0.02 = 0.16
  assert metrics.impulse(np.array([[3.0, 4, 0], [0, 0, 0], [1, 2, 2]]), 0.02) == pytest.approx(0.16)
  s = metrics.mean_std([1.0, 2.0, 3.0, 4.0, np.nan])
  # mean 2.5; sample variance (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5 / 3
  assert s == {"mean": 2.5, "std": pytest.approx(math.sqrt(5 / 3)), "n": 4}
  assert metrics.mean_std([np.nan])["n"] == 0
  assert math.isnan(metrics.ratio(1.0, 0.0)) and metrics.ratio(3.0, 1.5) == 2.0


def hand_episode(final_norm, unstable=False):
  """A 2-step episode: v_deb along x, wrench (3, 4, 0 | 0, 0, 1), p0 = (0.5, 0, 0)."""
  ep = {k: np.zeros((3, 3)) for k in metrics.RESIDUALS}
  ep["v_deb"][:, 0] = [0.01, 0.005, final_norm]
  ep.update(time=np.array([0.0, 0.02, 0.04]), wrench=np.array([[3.0, 4, 0, 0, 0, 1]] * 2),
            p0=np.array([0.5, 0, 0]), L0=np.array([0, 0.2, 0]),
            p_final=np.full(3, np.nan) if unstable else np.array([0.03, 0, 0.04]),
            L_final=np.full(3, np.nan) if unstable else np.array([0, 0.01, 0]),
            arm_work=np.array([0.1, 0.3]),
            collisions=np.array([0.0, 2.0]), reward=np.array([1.0, 2.0]),
            unstable=np.array([False, unstable]), steps=2)
  return ep


def test_episode_summary_by_hand():
  s = metrics.episode_summary(hand_episode(5e-4), 0.02)
  assert s["final_v_deb"] == pytest.approx(5e-4) and s["final_w_base"] == 0.0
  assert s["success"] and s["time_to_detumble"] == pytest.approx(0.04)
  assert s["thrust_impulse"] == pytest.approx(2 * 5 * 0.02)  # |(3, 4, 0)| over two steps
  assert s["thrust_ratio"] == pytest.approx(0.2 / 0.5)
  assert s["wheel_impulse"] == pytest.approx(0.04) and s["wheel_ratio"] == pytest.approx(0.2)
  assert s["arm_work"] == pytest.approx(0.4) and s["collisions"] == 2 and s["return"] == 3.0
  assert s["p_final"] == pytest.approx(0.05) and s["L_final"] == pytest.approx(0.01)  # |(.03, 0, .04)|
  bad = metrics.episode_summary(hand_episode(5e-4, unstable=True), 0.02)
  assert bad["unstable"] and not bad["success"] and math.isnan(bad["final_v_deb"])
  assert math.isnan(bad["L_final"])


def test_summarize_by_hand():
  rows = [metrics.episode_summary(hand_episode(x), 0.02) for x in (5e-4, 2e-3)]
  rows.append(metrics.episode_summary(hand_episode(1e-4, unstable=True), 0.02))
  stats = metrics.summarize(metrics.stack(rows))
  # stable episodes only: v_deb 5e-4 and 2e-3 -> mean 1.25e-3, sample std 1.5e-3 / sqrt(2)
  assert stats["residuals"]["v_deb"]["mean"] == pytest.approx(1.25e-3)
  assert stats["residuals"]["v_deb"]["std"] == pytest.approx(1.5e-3 / math.sqrt(2))
  assert stats["residuals"]["v_deb"]["n"] == 2
  assert stats["success_rate"] == pytest.approx(1 / 3)  # of all three episodes
  assert stats["time_to_detumble"] == {"mean": pytest.approx(0.04), "std": 0.0, "n": 1, "of": 2}
  assert stats["impulse_ratio"]["thrust"]["median"] == pytest.approx(0.4)
  assert stats["collisions"] == {"pair_steps": 6, "episodes": 3} and stats["unstable"] == 1
  assert stats["final_momentum"]["linear_kgm_s"] == {"mean": pytest.approx(0.05), "std": 0.0, "n": 2}


# --- the command -----------------------------------------------------------------------------
def run_main(args, capsys):
  """eval.main in this process: (exit code, stdout, stderr)."""
  rc = eval_lib.main([str(a) for a in args])
  out = capsys.readouterr()
  return rc, out.out, out.err


@pytest.fixture(scope="module")
def eval_run(smoke_run, tmp_path_factory):
  """One evaluation of the smoke policy in this process (--workers 1)."""
  out = tmp_path_factory.mktemp("eval") / "w1"
  rc = eval_lib.main(["--checkpoint", str(smoke_run), "--episodes", str(EPISODES),
                      "--workers", "1", "--seed", "3", "--out", str(out)])
  assert rc == 0
  return out


def test_eval_writes_results(eval_run):
  names = {p.name for p in eval_run.iterdir()}
  assert names == {"eval.json", "episodes.npz", "qualitative.npz", "fig2_velocities.png",
                   "fig3_wrench.png"}
  res = json.loads((eval_run / "eval.json").read_text())
  assert res["episodes"] == EPISODES and res["policy"] == "ppo" and res["steps"] == 20
  assert set(res["residuals"]) == set(metrics.RESIDUALS)
  for key in ("success_rate", "time_to_detumble", "impulse_ratio", "arm_work_J", "collisions",
              "unstable", "wall_s"):
    assert key in res
  ep = np.load(eval_run / "episodes.npz")
  assert ep["norms"].shape == (EPISODES, 21, 4) and ep["v0"].shape == (EPISODES, 3)
  for i, k in enumerate(metrics.RESIDUALS):
    np.testing.assert_allclose(ep[f"final_{k}"], ep["norms"][:, -1, i], rtol=1e-6)
    assert res["residuals"][k]["mean"] == pytest.approx(float(np.mean(ep[f"final_{k}"])))
  assert len(set(ep["target_mass"].tolist())) == EPISODES  # randomized inertia
  for png in ("fig2_velocities.png", "fig3_wrench.png"):
    data = (eval_run / png).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
  q = np.load(eval_run / "qualitative.npz")
  np.testing.assert_allclose(q["v0"], 0.01)
  np.testing.assert_allclose(q["w0"], 0.05)


def test_workers_do_not_change_results(eval_run, smoke_run, tmp_path, capsys):
  rc, out, _ = run_main(["--checkpoint", smoke_run, "--episodes", EPISODES, "--workers", 2,
                         "--seed", 3, "--out", tmp_path / "w2"], capsys)
  assert rc == 0 and "1.7e-03 +/- 7.0e-04" in out  # the paper's column
  a, b = np.load(eval_run / "episodes.npz"), np.load(tmp_path / "w2" / "episodes.npz")
  for k in ("norms", "thrust_impulse", "arm_work", "v0", "target_inertia"):
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_nominal_zero_policy_without_checkpoint(tmp_path, capsys, monkeypatch):
  """--policy zero needs no checkpoint: the paper experiment's config, nominal target."""
  monkeypatch.setattr(eval_lib, "DEFAULT_CHECKPOINT", tmp_path / "missing")
  rc, out, _ = run_main(["--policy", "zero", "--episodes", 2, "--steps", 5, "--workers", 1,
                         "--nominal", "--out", tmp_path / "zero"], capsys)
  assert rc == 0 and "zero policy" in out
  res = json.loads((tmp_path / "zero" / "eval.json").read_text())
  assert res["checkpoint"] is None and res["config_source"] == "experiments/paper.py"
  assert res["impulse"]["thrust_Ns"]["mean"] == 0.0
  # no wrench, so the coupled system ends with the momentum it started with: measured 5.5e-7
  # (linear) and 4.0e-6 (angular) off after 5 steps, while the soft welds catch the target
  for k in ("linear_kgm_s", "angular_kgm2_s"):
    assert res["final_momentum"][k]["mean"] == pytest.approx(res["initial_momentum"][k]["mean"],
                                                             rel=2e-5)
  assert "system momentum, start -> end" in out
  ep = np.load(tmp_path / "zero" / "episodes.npz")
  assert np.all(ep["target_mass"] == 30.0)


def test_video_or_one_warning(smoke_run, tmp_path, capsys):
  rc, _, err = run_main(["--checkpoint", smoke_run, "--episodes", 1, "--workers", 1, "--video",
                         "--out", tmp_path / "v"], capsys)
  assert rc == 0 and (tmp_path / "v" / "eval.json").exists()
  res = json.loads((tmp_path / "v" / "eval.json").read_text())
  if res["qualitative"]["video"]:
    assert (tmp_path / "v" / "qualitative.mp4").stat().st_size > 1000
  else:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: video not written: ")
    assert not (tmp_path / "v" / "qualitative.mp4").exists()


def _copy_run(smoke_run, dst):
  shutil.copytree(smoke_run, dst)
  return dst


def _corrupt(run):
  for f in (run / "checkpoints").rglob("*"):
    if f.is_file() and "params" in f.parts:
      f.write_bytes(b"not a checkpoint")
  return run


def _mismatched(run):
  cfg = json.loads((run / "config.json").read_text())
  cfg["env"]["timing"]["physics_dt"] = 0.002  # the scene's timestep is 0.005
  (run / "config.json").write_text(json.dumps(cfg))
  return run


def _bad_json(run):
  (run / "config.json").write_text("{not json")
  return run


BAD_INPUTS = {  # (run dir, tmp dir) -> (arguments before --out, what the error line says)
    "missing checkpoint": lambda run, tmp: (
        ["--checkpoint", tmp / "nowhere"],
        f"checkpoint directory {tmp / 'nowhere'} does not exist"),
    "corrupt checkpoint": lambda run, tmp: (
        ["--checkpoint", _corrupt(_copy_run(run, tmp / "c"))], "unreadable"),
    "scene mismatch": lambda run, tmp: (
        ["--checkpoint", _mismatched(_copy_run(run, tmp / "m"))],
        "timestep is 0.005, config says 0.002"),
    "config not json": lambda run, tmp: (
        ["--checkpoint", _bad_json(_copy_run(run, tmp / "j"))], "config.json is not valid JSON"),
    "zero episodes": lambda run, tmp: (
        ["--checkpoint", run, "--episodes", 0], "--episodes must be >= 1, got 0"),
    "negative seed": lambda run, tmp: (["--checkpoint", run, "--seed", -1],
                                       "--seed must be >= 0, got -1"),
    "unknown flag": lambda run, tmp: (["--checkpoint", run, "--episodez", 3],
                                      "unrecognized arguments: --episodez 3"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_is_one_error_line(case, smoke_run, tmp_path, capsys):
  out = tmp_path / "out" / "results"
  argv, message = BAD_INPUTS[case](smoke_run, tmp_path)
  rc, stdout, err = run_main(argv + ["--out", out], capsys)
  lines = err.strip().splitlines()
  assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
  assert message in lines[0], err
  assert stdout == "" and not (tmp_path / "out").exists()


def test_unwritable_or_used_out_is_one_error_line(smoke_run, tmp_path, capsys):
  blocker = tmp_path / "file"
  blocker.write_text("")
  used = tmp_path / "used"
  used.mkdir()
  (used / "eval.json").write_text("{}")
  for out in (blocker / "results", used, blocker):
    rc, _, err = run_main(["--checkpoint", smoke_run, "--episodes", 1, "--out", out], capsys)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
  assert (used / "eval.json").read_text() == "{}" and sorted(p.name for p in used.iterdir()) == ["eval.json"]
  assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


def test_missing_default_checkpoint_and_baseline(tmp_path, capsys, monkeypatch):
  """Without the shipped checkpoint, --policy ppo is one line naming --checkpoint; without
  detumble_jax/baseline.py (made unimportable here), --policy baseline one naming it."""
  import detumble_jax  # pylint: disable=import-outside-toplevel
  monkeypatch.setattr(eval_lib, "DEFAULT_CHECKPOINT", tmp_path / "missing")
  rc, _, err = run_main(["--out", tmp_path / "o"], capsys)
  assert rc == 2 and err.count("\n") == 1 and "--checkpoint" in err
  monkeypatch.setitem(sys.modules, "detumble_jax.baseline", None)  # import: ModuleNotFoundError
  monkeypatch.delattr(detumble_jax, "baseline", raising=False)
  rc, _, err = run_main(["--policy", "baseline", "--out", tmp_path / "o"], capsys)
  assert rc == 2 and err.count("\n") == 1 and "baseline.py" in err, err
  assert not (tmp_path / "o").exists()


def test_cli_corrupt_checkpoint_is_one_line(smoke_run, tmp_path):
  """As a process: one stderr line (no Orbax thread noise), exit code 2."""
  run = _corrupt(_copy_run(smoke_run, tmp_path / "c"))
  proc = subprocess.run([sys.executable, "-m", "detumble_jax.eval", "--checkpoint", str(run),
                         "--out", str(tmp_path / "o")], capture_output=True, text=True,
                        cwd=ROOT, timeout=300, check=False)
  assert proc.returncode == 2
  assert proc.stderr.count("\n") == 1 and proc.stderr.startswith("error: "), proc.stderr
  assert not (tmp_path / "o").exists()
