"""The observation's rate encoding: invertible, identity where off, resolving rates near rest."""

from jax import numpy as jp
import numpy as np
import pytest

from detumble_jax import config as config_lib, observe


@pytest.fixture
def cfg():
  return config_lib.default_config()


def raw_observation(seed=0):
  """A 66-float observation in SI units with rates from 1e-6 to 1e-1."""
  rng = np.random.default_rng(seed)
  return rng.choice([-1.0, 1.0], 66) * 10.0 ** rng.uniform(-6, -1, 66)


@pytest.mark.parametrize("xp", [np, jp], ids=["numpy", "jax"])
def test_decode_inverts_encode(cfg, xp):
  cfg.observation.encode_qdot = True
  raw = raw_observation()
  back = np.asarray(observe.decode_rates(observe.encode_rates(xp.asarray(raw), cfg), cfg))
  tol = 1e-12 if xp is np else 1e-5
  np.testing.assert_allclose(back, raw, rtol=tol, atol=1e-12 if xp is np else 1e-9)


@pytest.mark.parametrize("encode_qdot", [False, True])
def test_only_rates_are_encoded(cfg, encode_qdot):
  cfg.observation.encode_qdot = encode_qdot
  raw = raw_observation(1)
  enc = observe.encode_rates(raw, cfg)
  mask = observe.rate_mask(cfg, np)
  assert mask.sum() == 18 + 14 * encode_qdot and mask[:18].all() and not mask[18:32].any()
  np.testing.assert_array_equal(enc[~mask], raw[~mask])  # q, the previous action (qdot)
  assert np.all(enc[mask] != raw[mask])
  cfg.observation.rate_encoding = "linear"
  np.testing.assert_array_equal(observe.encode_rates(raw, cfg), raw)


def test_rates_near_rest_are_magnified_by_one_over_the_scale(cfg):
  """A 1e-5 m/s base velocity reads as 1e-5 / 1e-4 = 0.1; a 0.1 m/s one as asinh(1000) = 7.6."""
  raw = np.zeros(66)
  raw[6], raw[7] = 1e-5, 0.1
  enc = observe.encode_rates(raw, cfg)
  assert enc[6] == pytest.approx(np.arcsinh(0.1)) and enc[7] == pytest.approx(7.6009, abs=1e-4)
  # the target estimate's scale is its noise (5e-4 m/s), coarser than 1e-4
  raw[0] = 5e-4
  assert observe.encode_rates(raw, cfg)[0] == pytest.approx(np.arcsinh(1.0))
