"""The learning signal: on a tiny configuration PPO's policy beats the zero action.

experiments/signal.py (its docstring says why the env is set up so) is trained with Brax
PPO through train.ppo_train_args, the env, wrapper, networks and PPO settings that
`python -m detumble_jax.train` passes, without its checkpoints and evaluations (the
evaluation's compile would add about 45 s). Then the trained policy (Brax's deterministic
action, NumPy) and the zero action play the same 64 episodes on the C MuJoCo replayer.
The training runs in conftest's signal_chain subprocess, started with the session.
"""

from detumble_jax.experiments import signal
from tools import signal_check

MIN_Z = 3.0  # standard errors of the paired difference, fixed before any run


def test_trained_policy_beats_the_zero_action(signal_training):
  trees = signal_training
  cfg = signal.config()
  assert trees[0][0] == 0 and trees[-1][0] == cfg.ppo.num_timesteps
  g = signal_check.gains(cfg, trees)
  first, se0 = g["step0"]
  gain, se = g["trained"]
  assert first < MIN_Z * se0, g  # the untrained policy is about the zero action: the gain is learned
  assert gain > MIN_Z * se, f"trained - zero action = {gain:.1f} +- {se:.1f}"
