"""Array functions of one episode applied to a block of episodes (a leading episode axis).

The shared functions of observe, control and rewards broadcast over leading axes
(arrays.py), so a block of episodes is one call. `Block` checks that on its first call of
two or more episodes, by comparing the whole-block call with the per-episode one, and keeps
the answer: a function that does not broadcast runs once per episode, so results are the
per-episode ones either way.

Every positional argument of a mapped function has the episode axis first; a NamedTuple
(observe.Kinematics) has it in each field; None (a state a config does not have) stays None.
Results may be arrays, scalars, None, NamedTuples, tuples or dicts of them.
"""

import numpy as np

RTOL, ATOL = 1e-9, 1e-12  # float64 round-off between a batched and a per-row evaluation


def _is_tuple(x):
  return isinstance(x, tuple)


def _like(x, items):
  """A tuple of x's type (plain or NamedTuple) holding items."""
  items = list(items)
  return type(x)(*items) if hasattr(x, "_fields") else tuple(items)


def count(args) -> int:
  """The number of episodes (leading length) of the first argument."""
  a = args[0]
  return len(a[0]) if _is_tuple(a) else len(a)


def row(x, i):
  """Episode i (or the episodes of an index array) of an argument."""
  if x is None:
    return None
  if _is_tuple(x):
    return _like(x, (row(f, i) for f in x))
  return x[i]


def stack(results):
  """Per-episode results -> one result with the episode axis first."""
  first = results[0]
  if first is None:
    return None
  if isinstance(first, dict):
    return {k: stack([r[k] for r in results]) for k in first}
  if _is_tuple(first):
    return _like(first, (stack([r[j] for r in results]) for j in range(len(first))))
  return np.stack([np.asarray(r) for r in results])


def put(x, i, values) -> None:
  """Writes values into the episodes i of x in place (the inverse of row(x, i))."""
  if x is None:
    return
  if _is_tuple(x):
    for f, v in zip(x, values):
      put(f, i, v)
    return
  x[i] = values


def per_row(fn):
  """fn of one episode's arguments -> fn of a block's (a loop over the episodes)."""
  def each(*args):
    return stack([fn(*(row(a, i) for a in args)) for i in range(count(args))])
  return each


def same(a, b) -> bool:
  """Equal structure and shapes, and values within float64 round-off."""
  if a is None or b is None:
    return a is None and b is None
  if isinstance(a, dict):
    return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
  if _is_tuple(a):
    return (_is_tuple(b) and len(a) == len(b)
            and all(same(x, y) for x, y in zip(a, b)))
  a, b = np.asarray(a), np.asarray(b)
  if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
    return False
  if a.dtype.kind != "f":
    return bool(np.array_equal(a, b))
  return bool(np.allclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True))


class Block:
  """fn on a block of episodes: fn itself once it has given the per-episode results on a
  block of two or more, per_row(fn) otherwise."""

  def __init__(self, fn):
    self.fn = fn
    self.each = per_row(fn)
    self.broadcasts = None  # unknown until a call with two or more episodes

  def __call__(self, *args):
    if self.broadcasts:
      return self.fn(*args)
    expected = self.each(*args)
    if self.broadcasts is None and count(args) >= 2:
      self.broadcasts = _agrees(self.fn, args, expected)
    return expected


def _agrees(fn, args, expected) -> bool:
  """Whether fn on the whole block gives the per-episode results."""
  try:
    with np.errstate(all="ignore"):
      whole = fn(*args)
  except Exception:  # pylint: disable=broad-except
    # a function written for one episode may fail in any way on a block: it is per-row then
    return False
  return same(whole, expected)
