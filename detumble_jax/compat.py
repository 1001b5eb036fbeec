"""The one place that bridges Brax 0.14.2 and newer jax.

Brax 0.14.2's ppo.train calls `jax.device_put_replicated`, which jax removed in 0.10.0
(it lives on as `jax._src.api.device_put_replicated` in 0.10/0.11, the GPU image's jax).
"""

import jax
from jax import numpy as jp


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
