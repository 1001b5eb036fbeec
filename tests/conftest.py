"""Shared, expensive fixtures: one env and one smoke training run per test session."""

import os
import pathlib

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import pytest  # pylint: disable=wrong-import-position


@pytest.fixture(scope="session")
def env():
  """The default DetumbleEnv (full initial-velocity ranges)."""
  import detumble_jax  # pylint: disable=import-outside-toplevel
  return detumble_jax.DetumbleEnv()


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> pathlib.Path:
  """The run directory of one `--exp smoke` training (a few seconds of PPO on the CPU)."""
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  out = tmp_path_factory.mktemp("smoke") / "run"
  assert train.main(["--exp", "smoke", "--out", str(out), "--quiet"]) == 0
  return out
