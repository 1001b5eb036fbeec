"""The paper's experiment (section III-A and the appendix), mapped onto Brax PPO.

Isaac Lab's "2000 iterations" (rsl_rl): each iteration collects 24 steps from every env,
then runs 5 epochs of 4 minibatches. In Brax's terms, with the paper's 4096 envs:
  batch_size * num_minibatches = 1024 * 4 = 4096 unrolls = one 24-step unroll per env,
  so one Brax training step = 4096 x 24 = 98,304 env steps = one rsl_rl iteration;
  num_timesteps = 2000 x 98,304 = 196.6 M env steps; num_updates_per_batch = 5.
What we run (faster on one GPU, the same budget): 16384 envs, batch_size 1024 x 16
  minibatches = one 24-step unroll per env per iteration = 393,216 env steps; 500
  iterations = 196.6 M env steps, 5 epochs each: the paper's env steps, its 40,000
  minibatch updates and its minibatch of 24,576 samples, in a quarter of the iterations.
  180 iterations (70.8 M env steps, --set ppo.num_timesteps=70778880) trained both runs
  shipped on 2026-12-15; over three seeds they ended at 25 to 90 times this budget's
  paper ratio (README, Training runs). The paper's own mapping:
  `--set ppo.num_envs=4096 --set ppo.batch_size=1024 --set ppo.num_minibatches=4
  --set ppo.num_timesteps=196608000`.

Tuned where the paper is silent (first H100 run, 2026-12-14: lr 3e-4 fixed gave
KL 0.044 per update and a drifting deterministic policy): rsl_rl's adaptive-KL
learning rate (1e-3 start, desired KL 0.01), entropy 1e-3.
The action distribution is rsl_rl's, the paper's ("normal": one learned std per action,
0.5 at init, the sample clipped by the env). Brax's default, tanh_normal, trained every run
before 2026-12-15's normal one and left the arms holding a command that its jitter penalty paid for
(README, "Why the arms hold a command"); the same run with tanh_normal scored paper ratio
0.71 (results/training/2026-12-15-shipped-tanh), with normal 0.27
(results/training/2026-12-15-shipped-normal), both at 180 iterations.
Beyond the paper, two settings, first in the run shipped from commit ba78227 (2026-12-15):
  - the reward's system term at -0.5, r_fine's weight (rewards.system_penalty): the
    coupled system's P / M and I_c^-1 L_c. The same run without it (k = 8, 180 iterations,
    results/training/2026-12-15-k8-180it) ended at paper ratio 2.49, w_base 6.4e-3; with
    it, 0.71 (1000-episode replays, both tanh_normal), the end momentum |p| 0.15, |L| 0.07;
  - the MJX broad phase at k = 8 pairs per group (config.BROADPHASE_PAIRS), 1.15x the
    throughput of all 51 pairs; no contact pair dropped in any evaluation of seven runs.
Every GPU run and what it changed: README, Training runs; their records: results/training/.
"""

from ml_collections import config_dict

from detumble_jax.config import BROADPHASE_PAIRS, default_config

NUM_ENVS = 16384
UNROLL = 24
MINIBATCHES = 16
ITERATIONS = 500
SYSTEM_WEIGHT = -0.5  # the system term, at r_fine's weight (w_v_fine, w_w_fine)


def config() -> config_dict.ConfigDict:
  """Env, PPO and run settings of the paper experiment."""
  c = config_dict.ConfigDict()
  c.name = "paper"
  c.env = default_config()
  c.env.curriculum.fixed_level = -1.0  # the curriculum of section III-A
  c.env.solver.max_geom_pairs = BROADPHASE_PAIRS
  c.env.reward.w_v_sys = c.env.reward.w_w_sys = SYSTEM_WEIGHT
  c.network = config_dict.ConfigDict(dict(
      policy_hidden=(256, 256, 256), value_hidden=(256, 256, 256), activation="tanh",
      # Brax's action distribution (policy.DISTRIBUTIONS). "tanh_normal": tanh of a Gaussian
      # whose std the MLP outputs (softplus + 0.001). "normal": rsl_rl's, the paper's: a
      # Gaussian with one learned std per action, independent of the state, starting at
      # init_noise_std; the env clips the sample to [-1, 1].
      distribution="normal",
      init_noise_std=0.5,  # "normal" only
      # the policy's output layer at init, times this: 1 is Brax's lecun_uniform; small
      # values start PPO at about the zero action (Andrychowicz et al. 2021 advise 0.01)
      policy_head_init_scale=1.0))
  c.ppo = config_dict.ConfigDict(dict(
      num_timesteps=ITERATIONS * NUM_ENVS * UNROLL,
      num_envs=NUM_ENVS,
      unroll_length=UNROLL,
      batch_size=NUM_ENVS // MINIBATCHES,
      num_minibatches=MINIBATCHES,
      num_updates_per_batch=5,
      action_repeat=1,
      learning_rate=1e-3,
      learning_rate_schedule="ADAPTIVE_KL",
      desired_kl=0.01,
      # the adaptive rate's bounds (rsl_rl's and Brax's); it changes by 1.5x per minibatch
      learning_rate_schedule_min_lr=1e-5,
      learning_rate_schedule_max_lr=1e-2,
      entropy_cost=1e-3,
      discounting=0.99,
      gae_lambda=0.95,
      clipping_epsilon=0.2,
      max_grad_norm=1.0,
      normalize_observations=True,
      # Isaac Lab scales each step's reward by the policy dt (0.02 s).
      reward_scaling=0.02,
      # Brax's count, the start included: 10 eval points (checkpoint + evaluation), one per
      # tenth of the run; none at step 0 (train.Recorder evaluates after each interval)
      num_evals=11,
      num_eval_envs=256,
      deterministic_eval=True,
      seed=0,
  ))
  # log_training_metrics: training-episode rows in metrics.jsonl. Off by default (Brax's
  # default too): Brax hands every step's (unroll x envs) episode metrics to a host callback,
  # 38 MB and (experiments.bench, a 2-core CPU) 15 ms of host work per training step of
  # 393,216 env steps, while the GPU waits. The evaluation rows carry every reward term and
  # residual without it.
  c.run = config_dict.ConfigDict(dict(keep_checkpoints=3, log_training_metrics=False))
  return c
