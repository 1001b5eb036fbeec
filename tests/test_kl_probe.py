"""The KL probe: PPO from a trained run moves the policy further at a higher rate; bad input."""

import json

from experiments import kl_probe


def test_higher_rate_moves_the_policy_further(smoke_run, tmp_path):
  out = tmp_path / "kl.json"
  argv = ["--checkpoint", str(smoke_run), "--envs", "8", "--iterations", "1",
          "--variant", "2:1e-6", "2:1e-2", "--out", str(out)]
  assert kl_probe.main(argv) == 0
  slow, fast = (v["rows"][-1]["training/kl_mean"] for v in json.loads(out.read_text())["variants"])
  # one Adam step moves each parameter by about the rate, so 1e4 x the rate is far more KL
  assert 0.0 <= slow < fast and fast > 100 * slow


def test_bad_input_is_one_line_error(tmp_path, capsys):
  assert kl_probe.main(["--checkpoint", str(tmp_path / "nothing")]) == 2
  assert "no config.json" in capsys.readouterr().err
  (tmp_path / "taken.json").write_text("{}")
  assert kl_probe.main(["--out", str(tmp_path / "taken.json")]) == 2
  err = capsys.readouterr().err.strip()
  assert "exists" in err and len(err.splitlines()) == 1
  # checked before any variant trains: the valid 2-minibatch variant first would take minutes
  assert kl_probe.main(["--checkpoint", str(tmp_path / "nothing"), "--envs", "6",
                        "--variant", "2:1e-5", "4:1e-5"]) == 2
  assert "not a multiple of 4 minibatches" in capsys.readouterr().err
