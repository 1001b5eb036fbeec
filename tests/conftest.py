"""Shared, expensive fixtures: one env and one smoke training run per test session."""

import os
import pathlib
import pickle
import subprocess
import sys

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# The suite is compile-bound (tiny batches, MJX programs): XLA:CPU's backend optimisations
# cost a third of each compile and buy little at these sizes.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import pytest  # pylint: disable=wrong-import-position


@pytest.fixture(scope="session", autouse=True)
def xla_cache(tmp_path_factory):
  """A persistent compile cache private to this test session (CPU programs compile slowly)."""
  import jax  # pylint: disable=import-outside-toplevel
  jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla")))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  yield


ROOT = pathlib.Path(__file__).parents[1]


@pytest.fixture(scope="session", autouse=True)
def signal_training(request, tmp_path_factory):
  """A callable that waits for the `signal` training, started in a subprocess with the session.

  It runs beside the compile-bound tests, on the other core, and without this file's
  --xla_backend_optimization_level=0, which saves seconds of compile but runs MJX about
  four times slower there. Not started when test_learning_signal is not selected.
  """
  if not any(item.path.name == "test_learning_signal.py" for item in request.session.items):
    yield None
    return
  out = tmp_path_factory.mktemp("signal") / "params.pkl"
  flags = os.environ.get("XLA_FLAGS", "").replace("--xla_backend_optimization_level=0", "")
  child_env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=flags.strip())
  log = out.with_suffix(".log")
  with open(log, "w") as f:
    proc = subprocess.Popen([sys.executable, "-m", "experiments.signal", "--params", str(out)],
                            cwd=ROOT, env=child_env, stdout=f, stderr=subprocess.STDOUT)

  def result():
    assert proc.wait() == 0, f"experiments.signal failed:\n{log.read_text()[-3000:]}"
    with open(out, "rb") as f:
      return pickle.load(f)

  yield result
  if proc.poll() is None:
    proc.kill()
    proc.wait()


@pytest.fixture(scope="session")
def env():
  """The default DetumbleEnv (full initial-velocity ranges)."""
  import detumble_jax  # pylint: disable=import-outside-toplevel
  return detumble_jax.DetumbleEnv()


def committed(fn):
  """fn with every argument committed to the device, so that jit compiles it once per shape.

  jit compiles again for each new mix of committed and uncommitted arguments: a state made
  eagerly or by another jit, then the state that the step itself returns, would cost two.
  """
  import jax  # pylint: disable=import-outside-toplevel
  device = jax.devices()[0]
  return lambda *args: fn(*jax.device_put(args, device))


@pytest.fixture(scope="session")
def step(env):
  """jit(env.step), compiled once for every test module."""
  import jax  # pylint: disable=import-outside-toplevel
  return committed(jax.jit(env.step))


# XLA:CPU's default level, for the one program that runs long: test_env and test_baseline step
# 8 envs through two 750-step episodes, where level 0's code runs 5.7 times slower (0.080 s
# against 0.014 s a step on a 2-core machine) and level 3 compiles 11 s longer (43 s).
RUNTIME_BOUND = {"xla_backend_optimization_level": 3}


@pytest.fixture(scope="session")
def vstep(env):
  """jit(vmap(env.step)), compiled optimised once per batch size for every test module."""
  import jax  # pylint: disable=import-outside-toplevel
  return committed(jax.jit(jax.vmap(env.step), compiler_options=RUNTIME_BOUND))


@pytest.fixture(scope="session")
def vreset(env):
  """jit(vmap(env.reset))."""
  import jax  # pylint: disable=import-outside-toplevel
  return jax.jit(jax.vmap(env.reset))


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory) -> pathlib.Path:
  """The run directory of one `--exp smoke` training (a few seconds of PPO on the CPU)."""
  from detumble_jax import train  # pylint: disable=import-outside-toplevel
  out = tmp_path_factory.mktemp("smoke") / "run"
  assert train.main(["--exp", "smoke", "--out", str(out), "--quiet"]) == 0
  return out
