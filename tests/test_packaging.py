"""The package as installed: a built wheel holds detumble_jax alone (the experiments and the
scene inside it) and imports from where it is unpacked; a source checkout imports the same
names uninstalled; the citation file names the package's version and license; the README
(the package's description) stays short."""

import pathlib
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SHIPPED = ("pyproject.toml", "README.md", "LICENSE", "detumble_jax", "experiments", "scenes")
SCENE = "dual_gen3_satellite.xml"
# Imports the experiments and the scene, and prints where they came from.
PROBE = """
import sys
sys.path[:0] = sys.argv[1:2]
sys.path += sys.argv[2:]
import detumble_jax, detumble_jax.experiments
from detumble_jax.experiments import registry
from detumble_jax import model
cfg = registry.load("paper")
scene = model.scene_path(cfg.env.scene)
print(detumble_jax.__file__, detumble_jax.experiments.__file__, scene, scene.is_file(),
      model.load_model(cfg.env).nbody)
try:
  import experiments
  print("top-level experiments:", experiments.__file__)
except ImportError:
  pass
"""


def pyproject_value(key: str) -> str:
  """A top-level string value of pyproject.toml's [project] table (tomllib is 3.11+)."""
  match = re.search(rf'^{key} = "([^"]+)"$', (ROOT / "pyproject.toml").read_text(), re.M)
  assert match, key
  return match.group(1)


def probe(path_first, tmp_path) -> list:
  """PROBE run without site's .pth files (so no editable install's finder), with path_first
  ahead of the dependencies' site-packages, from a folder that holds no package."""
  libs = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
  out = subprocess.run([sys.executable, "-S", "-c", PROBE, str(path_first), *libs],
                       capture_output=True, text=True, cwd=tmp_path, check=True,
                       env={"PATH": "", "JAX_PLATFORMS": "cpu"})
  return out.stdout.split()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> pathlib.Path:
  """The wheel that pip builds from a copy of the shipped files."""
  tmp = tmp_path_factory.mktemp("wheel")
  src = tmp / "src"
  src.mkdir()
  for name in SHIPPED:
    if (ROOT / name).is_dir():
      shutil.copytree(ROOT / name, src / name,
                      ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    else:
      shutil.copy(ROOT / name, src / name)
  subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                  "-q", "-w", str(tmp / "dist"), str(src)], check=True, capture_output=True)
  (whl,) = (tmp / "dist").glob("*.whl")
  return whl


def test_wheel_installs_one_top_level_package(wheel):
  names = zipfile.ZipFile(wheel).namelist()
  dist_info = f"detumble_jax-{pyproject_value('version')}.dist-info"
  assert {n.split("/")[0] for n in names} == {"detumble_jax", dist_info}
  experiments = sorted(p.name for p in (ROOT / "experiments").glob("*.py"))
  assert sorted(pathlib.PurePath(n).name for n in names
                if n.startswith("detumble_jax/experiments/")) == experiments
  assert f"detumble_jax/scenes/{SCENE}" in names
  assert f"{dist_info}/licenses/LICENSE" in names


def test_unpacked_wheel_imports_its_experiments_and_scene(wheel, tmp_path):
  site = tmp_path / "site"
  zipfile.ZipFile(wheel).extractall(site)
  package, experiments, scene, found, nbody, *rest = probe(site, tmp_path)
  assert pathlib.Path(package) == site / "detumble_jax" / "__init__.py"
  assert pathlib.Path(experiments) == site / "detumble_jax" / "experiments" / "__init__.py"
  assert pathlib.Path(scene) == site / "detumble_jax" / "scenes" / SCENE and found == "True"
  assert int(nbody) > 1 and rest == []  # the scene loads; no top-level `experiments`


def test_uninstalled_checkout_imports_the_same_names(tmp_path):
  """Run from the repository root without installing (a Python that has the dependencies)."""
  package, experiments, scene, found, _, *_ = probe(ROOT, tmp_path)
  assert pathlib.Path(package) == ROOT / "detumble_jax" / "__init__.py"
  assert pathlib.Path(experiments) == ROOT / "experiments" / "__init__.py"
  assert pathlib.Path(scene) == ROOT / "scenes" / SCENE and found == "True"


def test_installed_package_maps_the_checkouts_folders():
  """This process: the editable install (or the checkout's finder) maps the folders."""
  import detumble_jax.experiments  # pylint: disable=import-outside-toplevel
  from detumble_jax import model  # pylint: disable=import-outside-toplevel
  assert pathlib.Path(detumble_jax.experiments.__file__) == ROOT / "experiments" / "__init__.py"
  assert model.scene_path(SCENE) == ROOT / "scenes" / SCENE


def test_citation_names_the_packages_version_and_license():
  cff = (ROOT / "CITATION.cff").read_text()
  assert re.search(rf"^version: {re.escape(pyproject_value('version'))}$", cff, re.M)
  assert re.search(rf"^license: {re.escape(pyproject_value('license'))}$", cff, re.M)
  assert 'title: "Learning to Detumble"' in cff and "Belmonte-Baeza" in cff


def test_readme_is_at_most_200_lines():
  assert len((ROOT / "README.md").read_text().splitlines()) <= 200
