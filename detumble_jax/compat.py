"""The one place that bridges Brax 0.14.2 and newer jax.

Brax 0.14.2's ppo.train calls `jax.device_put_replicated`, which jax removed in 0.10.0
(it lives on as `jax._src.api.device_put_replicated` in 0.10/0.11, the GPU image's jax);
and, on jax >= 0.9, ppo.train would compile its training epoch and its evaluation twice
each (compile_once), and its evaluation twice again for a weak-typed init (strongly_typed).
"""

import contextlib

import jax
from jax import numpy as jp
from jax.sharding import Mesh, NamedSharding, PartitionSpec
import numpy as np

PMAP_AXIS = "i"  # the axis name of Brax's pmaps (brax.training.agents.ppo.train)


def _replicate(x, devices):
  """Stacks one copy of x per device (the leading axis that pmap shards)."""
  return jp.stack([jp.asarray(x)] * len(devices))


def device_put_replicated_fallback(tree, devices):
  """jax.device_put_replicated for jax versions that have neither it nor the private one."""
  return jax.tree.map(lambda x: _replicate(x, devices), tree)


def ensure_device_put_replicated() -> str:
  """Puts `jax.device_put_replicated` back where missing; returns where it came from."""
  if hasattr(jax, "device_put_replicated"):
    return "jax"
  try:
    from jax._src.api import device_put_replicated  # pylint: disable=import-outside-toplevel
    source = "jax._src.api"
  except ImportError:
    device_put_replicated = device_put_replicated_fallback
    source = "fallback"
  jax.device_put_replicated = device_put_replicated
  return source


def device_put_replicated_on_pmap_axis(tree, devices):
  """jax.device_put_replicated onto a mesh whose axis has the name of Brax's pmap axis.

  jax >= 0.9 runs pmap as jit on a mesh of that name and compiles again for an input on a
  mesh of another name, as jax's own device_put_replicated makes: Brax's training epoch
  would compile twice, for its first call and for the later ones.
  """
  sharding = NamedSharding(Mesh(np.array(devices), (PMAP_AXIS,)), PartitionSpec(PMAP_AXIS))
  return jax.tree.map(lambda x: jax.device_put(_replicate(x, devices), sharding), tree)


def evaluation_device():
  """The device of the in-run evaluation (committed_evaluator's): this process's first."""
  return jax.local_devices()[0]


def committed_evaluator(evaluator_cls):
  """A subclass of Brax's Evaluator whose first eval state and parameters are committed to
  evaluation_device(), so that its program compiles once and is the same program for every
  caller.

  Brax's Evaluator keeps the state its last evaluation returned, committed to the device by
  the (committed) policy params it ran with; its first state, from a reset on uncommitted
  keys, is not: the evaluation program would compile twice, for the first call and the rest.
  The parameters go to the device as one array each: those that Brax's training returns, or
  hands over in a multi-process run, are laid out over its pmap mesh, and would lower to
  another program (another cache key) than a run's parameters do.
  """

  class CommittedEvaluator(evaluator_cls):

    def __init__(self, *args, **kwargs):
      super().__init__(*args, **kwargs)
      self._eval_state_to_donate = jax.device_put(self._eval_state_to_donate,
                                                  evaluation_device())

    def run_evaluation(self, policy_params, *args, **kwargs):
      return super().run_evaluation(jax.device_put(policy_params, evaluation_device()),
                                    *args, **kwargs)

  return CommittedEvaluator


@contextlib.contextmanager
def compile_once():
  """Within: Brax's ppo.train compiles its training epoch and its evaluation once each.

  jax.device_put_replicated is device_put_replicated_on_pmap_axis, and brax's
  acting.Evaluator commits its first state.
  """
  from brax.training import acting  # pylint: disable=import-outside-toplevel
  ensure_device_put_replicated()  # on jax >= 0.10 reading the attribute raises until then
  saved = jax.device_put_replicated, acting.Evaluator
  jax.device_put_replicated = device_put_replicated_on_pmap_axis
  acting.Evaluator = committed_evaluator(saved[1])
  try:
    yield
  finally:
    jax.device_put_replicated, acting.Evaluator = saved


def strongly_typed(params):
  """params with no weak-typed leaf.

  Brax's LogParam (the 'normal' distribution's log std) inits weak-typed; jit keys on weak
  types, so Brax's evaluation would compile again once Adam's first update made it strong.
  """
  return jax.tree.map(lambda x: x.astype(x.dtype), params)
