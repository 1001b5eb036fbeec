"""detumble_jax.experiments and detumble_jax.scenes in a source checkout run uninstalled.

The repository keeps experiments/ and scenes/ at its top level; a wheel ships them inside
the package as detumble_jax.experiments and detumble_jax.scenes (pyproject.toml's
package-dir), and an editable install maps them there with setuptools' finder. A checkout
run without installing (`python -m ...` from its root, on a Python that has the
dependencies) has neither: this finder maps the two names onto the folders beside the
package. It is installed only in a checkout (a pyproject.toml beside the package), and asked
last, after the normal machinery (and an editable install's finder) found nothing.
"""

import importlib.abc
import importlib.util
import pathlib
import sys

PACKAGE = "detumble_jax"
SUBPACKAGES = ("experiments", "scenes")  # top-level folders of the checkout
ROOT = pathlib.Path(__file__).resolve().parents[1]


class _CheckoutFinder(importlib.abc.MetaPathFinder):
  """Finds detumble_jax.<name> as the checkout's top-level <name>/ package."""

  def find_spec(self, name, path=None, target=None):  # pylint: disable=unused-argument
    parent, _, leaf = name.rpartition(".")
    init = ROOT / leaf / "__init__.py"
    if parent != PACKAGE or leaf not in SUBPACKAGES or not init.is_file():
      return None
    return importlib.util.spec_from_file_location(name, init,
                                                  submodule_search_locations=[str(init.parent)])


def is_checkout() -> bool:
  """Whether the package runs from a source checkout (not from site-packages)."""
  return (ROOT / "pyproject.toml").is_file() and all(
      (ROOT / name / "__init__.py").is_file() for name in SUBPACKAGES)


def install() -> bool:
  """Appends the finder to sys.meta_path in a checkout (once); True if it is there."""
  if not is_checkout():
    return False
  if not any(isinstance(f, _CheckoutFinder) for f in sys.meta_path):
    sys.meta_path.append(_CheckoutFinder())
  return True
