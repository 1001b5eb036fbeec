"""Exported policies (ONNX, npz) compute the checkpoint's MlpPolicy; the sidecar documents them."""

import json
import pathlib
import pickle

import numpy as np
import pytest

from detumble_jax import control, export, observe, policy as policy_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAPER = ROOT / "checkpoints" / "paper"
OBSERVATIONS = 200  # recorded ones, from the replayed qualitative episode


@pytest.fixture(scope="module")
def paper():
  """(MlpPolicy, env config, 200 recorded observations) of the shipped policy."""
  mlp, cfg = export.load_checkpoint(PAPER)
  obs = export.recorded_observations(cfg, mlp, OBSERVATIONS - 1)
  assert obs.shape == (OBSERVATIONS, observe.OBS_SIZE)
  return mlp, cfg, obs


def _spread(mlp, n=200, seed=0):
  """Observations a few normaliser stds around the mean: beyond what one episode visits."""
  rng = np.random.default_rng(seed)
  return (mlp.mean + 3.0 * mlp.std * rng.standard_normal((n, observe.OBS_SIZE))).astype(np.float32)


def test_onnx_equals_the_checkpoint_policy(paper, tmp_path):
  pytest.importorskip("onnx")
  pytest.importorskip("onnxruntime")
  mlp, cfg, obs = paper
  out = tmp_path / "paper.onnx"
  export.write_export(mlp, cfg, PAPER, "onnx", out)
  onnx_policy = export.load_onnx_policy(out)
  diff = export.max_abs_difference(onnx_policy, mlp, obs)
  print(f"ONNX max abs difference over {len(obs)} recorded observations: {diff:.3g}")
  assert diff <= 1e-5
  assert export.max_abs_difference(onnx_policy, mlp, _spread(mlp)) <= 1e-5
  single = onnx_policy(obs[3])  # the replayer's call: one (66,) observation
  assert single.shape == (policy_lib.ACTION_SIZE,)
  np.testing.assert_allclose(single, export.applied_action(mlp, obs[3]), atol=1e-5)
  assert onnx_policy(obs.reshape(4, 50, -1)).shape == (4, 50, policy_lib.ACTION_SIZE)
  again = pickle.loads(pickle.dumps(onnx_policy))  # as eval's worker processes receive it
  np.testing.assert_array_equal(again(obs), onnx_policy(obs))
  assert onnx_policy.step == mlp.step == 196608000
  assert onnx_policy.metadata["observation"]["size"] == observe.OBS_SIZE


def test_npz_equals_the_checkpoint_policy(paper, tmp_path):
  mlp, cfg, obs = paper
  out = tmp_path / "paper.npz"
  export.write_export(mlp, cfg, PAPER, "npz", out)
  npz_policy = export.load_npz_policy(out)
  assert export.max_abs_difference(npz_policy, mlp, obs) <= 1e-6
  assert export.max_abs_difference(npz_policy, mlp, _spread(mlp)) <= 1e-6
  with np.load(out, allow_pickle=False) as z:  # plain arrays and a JSON string, no pickle
    assert json.loads(str(z["metadata"]))["source"]["checkpoint_step"] == mlp.step


def _random_policy(activation, distribution, seed=0):
  """A small MlpPolicy with random weights: 66 -> 16 -> 12 -> 20 (40 for tanh_normal)."""
  rng = np.random.default_rng(seed)
  out = 2 * policy_lib.ACTION_SIZE if distribution == "tanh_normal" else policy_lib.ACTION_SIZE
  sizes = [observe.OBS_SIZE, 16, 12, out]
  # Glorot-like scale: pre-activations of order 1, where a network trains and float32 rounds finely
  layers = [(rng.normal(0, 1.5 / np.sqrt(a), (a, b)), rng.normal(0, 0.3, b))
            for a, b in zip(sizes, sizes[1:])]
  return policy_lib.MlpPolicy(layers, rng.normal(0, 1, observe.OBS_SIZE),
                              rng.uniform(0.5, 2.0, observe.OBS_SIZE), activation, 7, distribution)


@pytest.mark.parametrize("distribution", policy_lib.DISTRIBUTIONS)
@pytest.mark.parametrize("activation", sorted(policy_lib.ACTIVATIONS))
def test_every_activation_and_head_exports(activation, distribution, paper, tmp_path):
  pytest.importorskip("onnx")
  pytest.importorskip("onnxruntime")
  _, cfg, _ = paper
  mlp = _random_policy(activation, distribution)
  obs = _spread(mlp, 64, seed=1)
  for fmt in export.FORMATS:
    out = tmp_path / f"p.{fmt}"
    export.write_export(mlp, cfg, "random", fmt, out)
    assert export.max_abs_difference(export.load_exported(out, fmt), mlp, obs) <= 1e-5, fmt


def test_sidecar_documents_observation_action_config_and_source(paper, tmp_path):
  mlp, cfg, _ = paper
  side = export.write_export(mlp, cfg, PAPER, "npz", tmp_path / "p.npz")
  assert side == tmp_path / "p.npz.json"
  doc = json.loads(side.read_text())
  obs = doc["observation"]
  slices = [e["slice"] for e in obs["entries"]]
  assert slices[0][0] == 0 and slices[-1][1] == observe.OBS_SIZE
  assert all(a[1] == b[0] for a, b in zip(slices, slices[1:]))  # contiguous, in order
  enc = obs["encoding"]
  assert enc["rate_encoding"] == cfg.observation.rate_encoding == "asinh"
  assert enc["encoded"] == list(np.asarray(observe.rate_mask(cfg, np)))
  np.testing.assert_allclose(enc["scale"], observe.rate_scales(cfg, np))
  # the documented encoding is the one observe applies
  raw = np.random.default_rng(2).normal(0, 1e-2, observe.OBS_SIZE)
  mine = np.where(enc["encoded"], np.arcsinh(raw / np.asarray(enc["scale"])), raw)
  np.testing.assert_allclose(mine, observe.encode_rates(raw, cfg))
  act = doc["action"]
  slices = [e["slice"] for e in act["entries"]]
  assert slices == [[0, control.N_JOINTS], [control.N_JOINTS, 17], [17, policy_lib.ACTION_SIZE]]
  assert doc["config"]["action"] == {"dq_max": cfg.action.dq_max, "kappa": cfg.action.kappa}
  assert doc["config"]["platform"]["f_max"] == cfg.platform.f_max
  assert doc["policy"]["layer_sizes"] == [66, 256, 256, 256, 20]
  assert doc["policy"]["rate_hz"] == pytest.approx(50.0)
  assert doc["source"]["checkpoint_step"] == 196608000
  assert doc["source"]["checkpoint"] == "checkpoints/paper"  # relative: it is the project's


def test_command_line_writes_checks_and_reports(tmp_path, capsys):
  out = tmp_path / "paper.npz"
  assert export.main(["--checkpoint", str(PAPER), "--format", "npz", "--out", str(out),
                      "--check-steps", "20"]) == 0
  lines = capsys.readouterr().out.splitlines()
  assert lines[0].startswith(f"wrote {out}") and out.is_file()
  assert "max abs difference" in lines[1] and "21 recorded observations" in lines[1]


@pytest.mark.parametrize("argv, message", [
    (["--format", "npz", "--checkpoint", "/no/such/run"], "does not exist"),
    (["--format", "tflite"], "invalid choice"),
    (["--checkpoint", str(PAPER)], "required: --format"),
    (["--format", "npz", "--out", "/no/such/dir/p.npz"], "does not exist"),
    (["--format", "npz", "--check-steps", "-1"], ">= 0"),
])
def test_bad_input_is_one_error_line_and_exit_2(argv, message, capsys):
  assert export.main(argv) == export.EXIT_BAD_INPUT
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


def test_a_corrupt_config_is_one_error_line(tmp_path, capsys):
  (tmp_path / "config.json").write_text("{not json")
  assert export.main(["--format", "npz", "--checkpoint", str(tmp_path)]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "not valid JSON" in err[0]


@pytest.mark.parametrize("fmt", ["onnx"])
def test_eval_replays_an_exported_policy_as_the_checkpoint(paper, tmp_path, fmt):
  """`eval --policy FORMAT:FILE` gives the checkpoint's residual table on the same episodes."""
  if fmt == "onnx":
    pytest.importorskip("onnxruntime")
  from detumble_jax import eval as eval_lib  # pylint: disable=import-outside-toplevel
  mlp, cfg, _ = paper
  exported = tmp_path / f"paper.{fmt}"
  export.write_export(mlp, cfg, PAPER, fmt, exported)
  common = ["--episodes", "3", "--steps", "40", "--workers", "1"]
  assert eval_lib.main([*common, "--out", str(tmp_path / "ckpt")]) == 0
  assert eval_lib.main([*common, "--policy", f"{fmt}:{exported}", "--out", str(tmp_path / fmt)]) == 0
  ref, got = (json.loads((tmp_path / d / "eval.json").read_text()) for d in ("ckpt", fmt))
  for k in ("v_deb", "v_base", "w_deb", "w_base"):
    np.testing.assert_allclose(got["residuals"][k]["mean"], ref["residuals"][k]["mean"], rtol=1e-3)


def test_eval_refuses_a_missing_exported_file(tmp_path, capsys):
  from detumble_jax import eval as eval_lib  # pylint: disable=import-outside-toplevel
  assert eval_lib.main(["--policy", f"npz:{tmp_path / 'none.npz'}", "--out", str(tmp_path / "o")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("error:") and "no file" in err[0]
