"""The policy step reproduces its recorded outputs exactly (tests/step_fixture.py): the MJX
env's reset and steps under the default and flight configs, the CPU replayer's episode
under the paper's env config and every flight condition, the episode engine's block under the
shipped policy and under the flight baseline."""

import jax
import numpy as np
import pytest

import step_fixture


@pytest.fixture(scope="module")
def computed(env, step):
  """The fixture's arrays from the code as it is now (the session's default env and step)."""
  from detumble_jax import env as env_lib  # pylint: disable=import-outside-toplevel
  flight = env_lib.DetumbleEnv(step_fixture.mjx_configs()["flight"])
  return step_fixture.compute({"default": (env, step), "flight": (flight, jax.jit(flight.step))})


@pytest.fixture(scope="module")
def recorded():
  with np.load(step_fixture.PATH) as f:
    return dict(f)


def test_the_fixture_covers_every_part(computed, recorded):
  assert sorted(computed) == sorted(recorded)
  for part in ("mjx/default/6/obs", "mjx/flight/6/info/sensors/0", "replay/paper/obs",
               "replay/flight_all/obs", "engine/paper-ppo/obs", "engine/flight_all-baseline/obs"):
    assert part in recorded, part


@pytest.mark.parametrize("part", ["mjx/default", "mjx/flight", "replay", "engine"])
def test_the_step_reproduces_its_recorded_outputs_bit_for_bit(computed, recorded, part):
  keys = [k for k in recorded if k.startswith(part + "/")]
  assert keys
  for k in keys:
    np.testing.assert_array_equal(computed[k], recorded[k], err_msg=k)


def test_the_smoke_training_reproduces_its_recorded_rows(smoke_run):
  """Brax's PPO on the env, seed 0: every recorded value of every evaluation row, exactly."""
  import json  # pylint: disable=import-outside-toplevel
  recorded = json.loads(step_fixture.SMOKE_ROWS.read_text())
  rows = [json.loads(line) for line in (smoke_run / "metrics.jsonl").read_text().splitlines()]
  assert len(rows) == len(recorded)
  for row, want in zip(rows, recorded):
    assert {k: row.get(k) for k in want} == want
