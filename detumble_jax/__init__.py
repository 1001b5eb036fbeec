"""detumble_jax: GPU-accelerated RL for post-capture detumbling of space debris (MJX + Brax).

The package's names load lazily, so the CPU replayer's worker processes (which import
detumble_jax.replay, never the env) do not pay for importing JAX and MJX.
"""

import importlib

from detumble_jax import _checkout, _quiet

_quiet.install()
_checkout.install()

_EXPORTS = {"DetumbleEnv": "detumble_jax.env", "default_config": "detumble_jax.config",
            "wrap_for_training": "detumble_jax.wrappers", "load_policy": "detumble_jax.checkpoints"}

__all__ = list(_EXPORTS)


def __getattr__(name):
  if name in _EXPORTS:
    return getattr(importlib.import_module(_EXPORTS[name]), name)
  raise AttributeError(f"module 'detumble_jax' has no attribute {name!r}")
