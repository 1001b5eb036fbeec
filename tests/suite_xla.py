"""The XLA:CPU options of every program the suite compiles (tests/conftest.py sets them;
tests/step_fixture.py records under them): they decide the floats of every program.

The suite is compile-bound (tiny batches, MJX programs), so both options trade run time
that these sizes barely use for compile time:
  - backend optimisation level 0: LLVM's optimisations cost a third of each compile;
  - XLA:CPU's MLIR fusion emitters off (its elemental emitters instead): an 8-env MJX step
    compiles in 4.1 s instead of 7.0 s, and a smoke training takes 30 s of CPU instead of
    45 s, the same floats to within float32 rounding.
Not taken: XLA's while-loop passes off (invariant code motion, constant sinking) compile the
step in 3.4 s, but change a loop's floats, so that test_switches' unrolled GAE no longer
gives Brax's loop bit for bit (1.5e-8), as it does under XLA's own passes.
"""

FLAGS = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
# only the first: the programs that run long are compiled at another level
OPTIMISATION_FLAG = FLAGS[0]
# The signal training's level (it runs 48,000 env steps): LLVM's O1 compiles its program
# faster than XLA's default and runs it about as fast, 30 s of CPU against 35 s (24 s of
# wall against 27 s), a 2-core machine, back to back.
SIGNAL_LEVEL_FLAG = "--xla_backend_optimization_level=1"


def with_flags(flags: str) -> str:
  """An XLA_FLAGS value with the suite's options added after `flags`."""
  return " ".join((flags, *FLAGS)).strip()
