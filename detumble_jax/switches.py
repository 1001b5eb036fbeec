"""Switches that change how Brax's PPO programs are built, not what PPO computes.

This module imports JAX and Brax only when a switch is built (experiment reads PRECISIONS).

Each is off by default and is one config key (`--set KEY=VALUE`):

- `network.matmul_precision`: the policy's and the value function's matmuls (in the rollout's
  inference, the update's forward and backward passes and the evaluations) run under
  `jax.default_matmul_precision(value)`; the physics keeps XLA's default. None: XLA's default
  for float32 (on a CUDA GPU it may round operands to TF32). PRECISIONS lists the values:
  JAX's names ("float32": full float32) and its dot algorithms ("BF16_BF16_F32": bfloat16
  operands, float32 sums). XLA:CPU computes float32 dots in float32 whatever is asked,
  and refuses BF16_BF16_F32 where it emits a small dot itself (optimisation level 0).
- `run.unroll_gae`: Brax's GAE recursion (a lax.scan over the unroll, run in every minibatch
  step: 24 steps x 80 minibatch steps per paper training step) is traced unrolled, as
  straight-line code; the same operations in the same order.
"""

import contextlib
import dataclasses
import functools

# JAX's matmul precision names and the dot algorithms of jax.lax.DotAlgorithmPreset that
# make sense for float32 networks
PRECISIONS = ("bfloat16", "tensorfloat32", "float32", "BF16_BF16_F32", "BF16_BF16_F32_X3",
              "TF32_TF32_F32", "F32_F32_F32")


def matmul_precision(net):
  """The networks' matmul precision of a network config (None: XLA's default)."""
  return net.get("matmul_precision", None)


def with_matmul_precision(network, precision):
  """A Brax FeedForwardNetwork whose apply traces its matmuls under precision (None: itself)."""
  if precision is None:
    return network
  import jax  # pylint: disable=import-outside-toplevel
  apply = network.apply

  def precise(*args, **kwargs):
    with jax.default_matmul_precision(precision):
      return apply(*args, **kwargs)

  return dataclasses.replace(network, apply=precise)


def unroll_gae(cfg) -> bool:
  """Whether a config asks for Brax's GAE scan unrolled."""
  return bool(cfg.run.get("unroll_gae", False))


@contextlib.contextmanager
def unrolled_gae():
  """Within: Brax's PPO loss computes its GAE with lax.scan(..., unroll=True).

  Brax's compute_ppo_loss calls its module's compute_gae, which runs one lax.scan; the
  wrapper gives that scan unroll=True while compute_gae is traced.
  """
  import jax  # pylint: disable=import-outside-toplevel
  from brax.training.agents.ppo import losses  # pylint: disable=import-outside-toplevel
  gae = losses.compute_gae

  @functools.wraps(gae)
  def unrolled(*args, **kwargs):
    scan = jax.lax.scan
    jax.lax.scan = functools.partial(scan, unroll=True)
    try:
      return gae(*args, **kwargs)
    finally:
      jax.lax.scan = scan

  losses.compute_gae = unrolled
  try:
    yield
  finally:
    losses.compute_gae = gae


def applied(cfg):
  """The context in which ppo.train runs with cfg's switches (the network's are built in
  train.network_factory)."""
  return unrolled_gae() if unroll_gae(cfg) else contextlib.nullcontext()
