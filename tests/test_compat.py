"""The jax/brax compatibility shim: device_put_replicated exists and replicates."""

import types

import jax
from jax import numpy as jp
import numpy as np

from detumble_jax import compat


def test_present_after_import():
  import detumble_jax.env  # pylint: disable=import-outside-toplevel,unused-import
  assert callable(jax.device_put_replicated)


def test_restored_when_jax_lacks_it(monkeypatch):
  """A jax without the public function (>= 0.10) gets it back."""
  bare = types.SimpleNamespace(tree=jax.tree)
  monkeypatch.setattr(compat, "jax", bare)
  source = compat.ensure_device_put_replicated()
  assert source in ("jax._src.api", "fallback")
  out = bare.device_put_replicated({"a": jp.arange(3.0)}, jax.local_devices())
  assert out["a"].shape == (len(jax.local_devices()), 3)


def test_fallback_stacks_one_copy_per_device():
  devices = jax.local_devices() * 2
  out = compat.device_put_replicated_fallback({"w": np.ones((2, 2)), "b": 3.0}, devices)
  assert out["w"].shape == (2, 2, 2) and out["b"].shape == (2,)
  np.testing.assert_array_equal(out["w"][1], np.ones((2, 2)))


def test_compile_once_replicates_on_the_pmap_axis_and_is_undone():
  from brax.training import acting  # pylint: disable=import-outside-toplevel
  saved = jax.device_put_replicated, acting.Evaluator
  with compat.compile_once():
    out = jax.device_put_replicated({"w": np.arange(4.0)}, jax.local_devices())
    assert issubclass(acting.Evaluator, saved[1])
  assert (jax.device_put_replicated, acting.Evaluator) == saved
  assert out["w"].sharding.mesh.axis_names == (compat.PMAP_AXIS,)
  np.testing.assert_array_equal(out["w"], np.arange(4.0)[None].repeat(len(jax.local_devices()), 0))


def test_pmap_axis_is_brax_ppo_s():
  from brax.training.agents.ppo import train as ppo  # pylint: disable=import-outside-toplevel
  assert compat.PMAP_AXIS == ppo._PMAP_AXIS_NAME  # pylint: disable=protected-access


def test_committed_evaluator_commits_its_first_state():
  class Stub:
    def __init__(self):
      self._eval_state_to_donate = {"x": jp.zeros(2)}

  assert not Stub()._eval_state_to_donate["x"].committed
  assert compat.committed_evaluator(Stub)()._eval_state_to_donate["x"].committed
