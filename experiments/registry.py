"""The experiment registry: name -> function returning a fresh config (as MuJoCo Playground's).

Each config holds `name`, `env` (detumble_jax.config.default_config() with changes),
`network`, `ppo` (brax ppo.train's arguments) and `run` (checkpointing and logging).
"""

from detumble_jax.experiments import flight, paper, paper_rsl, signal, smoke

REGISTRY = {
    "flight": flight.config,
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
