"""detumble_jax: GPU-accelerated RL for post-capture detumbling of space debris (MJX + Brax)."""

from detumble_jax import compat as _compat
from detumble_jax.config import default_config
from detumble_jax.env import DetumbleEnv
from detumble_jax.wrappers import wrap_for_training

_compat.ensure_device_put_replicated()

__all__ = ["DetumbleEnv", "default_config", "wrap_for_training"]
