"""The paper's experiment (section III-A and the appendix), mapped onto Brax PPO.

Isaac Lab's "2000 iterations" (rsl_rl): each iteration collects 24 steps from every env,
then runs 5 epochs of 4 minibatches. In Brax's terms, with the paper's 4096 envs:
  batch_size * num_minibatches = 1024 * 4 = 4096 unrolls = one 24-step unroll per env,
  so one Brax training step = 4096 x 24 = 98,304 env steps = one rsl_rl iteration;
  num_timesteps = 2000 x 98,304 = 196.6 M env steps; num_updates_per_batch = 5.
What this config runs (faster on one GPU, the same budget): 16384 envs, batch_size 1024 x 16
  minibatches = one 24-step unroll per env per iteration = 393,216 env steps; 500
  iterations = 196.6 M env steps, 5 epochs each: the paper's env steps, its 40,000
  minibatch updates and its minibatch of 24,576 samples, in a quarter of the iterations.
  The paper's own mapping: `--set ppo.num_envs=4096 --set ppo.batch_size=1024
  --set ppo.num_minibatches=4`.

Where the paper is silent: rsl_rl's adaptive-KL learning rate (1e-3 start, desired KL 0.01)
and entropy cost 1e-3. The action distribution is rsl_rl's, the paper's ("normal": one
learned std per action, 0.5 at init, the sample clipped by the env). Two settings go beyond
the paper: the reward's system term at r_fine's weight (rewards.system_penalty: the coupled
system's P / M and I_c^-1 L_c), and MJX-JAX's broad phase at k = 8 pairs per group
(config.BROADPHASE_PAIRS; MJX-Warp ignores it). What each of these changed, run by run:
docs/experiments.md.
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
      policy_head_init_scale=1.0,
      # the networks' matmuls: None is XLA's default; detumble_jax.switches lists the others
      matmul_precision=None))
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
  # 38 MB and (tools.bench, a 2-core CPU) 15 ms of host work per training step of
  # 393,216 env steps, while the GPU waits. The evaluation rows carry every reward term and
  # residual without it.
  # unroll_gae: Brax's GAE scan traced unrolled (detumble_jax.switches), the same arithmetic.
  c.run = config_dict.ConfigDict(dict(keep_checkpoints=3, log_training_metrics=False,
                                      unroll_gae=False))
  return c
