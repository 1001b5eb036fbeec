"""The package's import graph: data flows one way, and importing it prints nothing."""

import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("detumble_jax", "experiments", "tools")
# top-level folders imported under another name (pyproject.toml's package-dir)
IMPORTED_AS = {"experiments": "detumble_jax.experiments"}
EXPERIMENTS = IMPORTED_AS["experiments"]
# the command-line entry points: the only library modules that may import the experiments
CLIS = ("detumble_jax.train", "detumble_jax.eval", "detumble_jax.robustness")


def module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT).with_suffix("").parts
  parts = (*IMPORTED_AS.get(parts[0], parts[0]).split("."), *parts[1:])
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: pathlib.Path, modules) -> set:
  """Every project module a file imports, at module level or inside functions.

  `from pkg import name` imports the module pkg.name where there is one, else pkg itself.
  """
  found = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.Import):
      found.update(a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
      for a in node.names:
        sub = f"{node.module}.{a.name}"
        found.add(sub if sub in modules else node.module)
  return {n for n in found if n in modules}


def graph() -> dict:
  files = [p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")]
  modules = {module_name(p): p for p in files}
  return {m: imports_of(p, modules) - {m} for m, p in modules.items()}


def cycles(g: dict) -> list:
  """Each import cycle once, as a list of modules (depth-first search)."""
  found, state = [], {}

  def visit(m, stack):
    state[m] = "open"
    for n in sorted(g[m]):
      if state.get(n) == "open":
        found.append(stack[stack.index(n):] + [n])
      elif n not in state:
        visit(n, stack + [n])
    state[m] = "done"

  for m in sorted(g):
    if m not in state:
      visit(m, [m])
  return found


def test_no_import_cycles():
  assert cycles(graph()) == []


def test_the_library_imports_no_tool_and_experiments_only_from_clis():
  g = graph()
  assert f"{EXPERIMENTS}.registry" in g["detumble_jax.train"]  # the graph sees the renamed folder
  for m, deps in g.items():
    if m.startswith(EXPERIMENTS):
      assert not any(d.startswith("tools") for d in deps), (m, deps)
    elif m.startswith("detumble_jax"):
      assert not any(d.startswith("tools") for d in deps), (m, deps)
      if m not in CLIS:
        assert not any(d.startswith(EXPERIMENTS) for d in deps), (m, deps)


def test_importing_the_env_and_brax_prints_nothing():
  code = ("import detumble_jax; from detumble_jax import env, train, checkpoints, wrappers;"
          " from brax.training.agents.ppo import train as ppo")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       cwd=ROOT, env={"JAX_PLATFORMS": "cpu", "PATH": ""})
  assert out.stdout == "" and out.stderr == ""
