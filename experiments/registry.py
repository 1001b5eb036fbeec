"""The experiment registry: name -> function returning a fresh config (as MuJoCo Playground's).

Each config holds `name`, `env` (detumble_jax.config.default_config() with changes),
`network`, `ppo` (brax ppo.train's arguments) and `run` (checkpointing and logging).
"""

import functools

from detumble_jax.experiments import fast, flight, flight_critic, flight_estimator, flight_full
from detumble_jax.experiments import flight_history, paper, paper_rsl, signal, smoke

# the flight variants (docs/experiments.md, "A policy that flies"); each has a `_smoke`
# version, its env and step with smoke's sizes, that trains end to end on a CPU
FLIGHT_VARIANTS = {
    "flight": flight.config,
    "flight_history": flight_history.config,
    "flight_critic": flight_critic.config,
    "flight_estimator": flight_estimator.config,
    "flight_full": flight_full.config,
}


def _smoke_of(name):
  """The smoke version of experiment `name` (smoke.shrunk)."""
  return smoke.shrunk(FLIGHT_VARIANTS[name](), f"{name}_smoke")


REGISTRY = {
    **FLIGHT_VARIANTS,
    **{f"{n}_smoke": functools.partial(_smoke_of, n) for n in FLIGHT_VARIANTS},
    "fast": fast.config,
    "paper": paper.config,
    "paper_rsl": paper_rsl.config,
    "signal": signal.config,
    "smoke": smoke.config,
}


def names() -> list:
  """The registered experiment names, sorted."""
  return sorted(REGISTRY)


def load(name: str):
  """A fresh config of the named experiment; KeyError names the registered ones."""
  if name not in REGISTRY:
    raise KeyError(f"unknown experiment {name!r}; available: {', '.join(names())}")
  return REGISTRY[name]()
