"""Watch a policy detumble the target live: the C MuJoCo replayer in MuJoCo's viewer.

  python -m detumble_jax.view [--checkpoint DIR] [--policy ppo|baseline|zero]
                              [--episodes N] [--seed S] [--steps T]

Episode i is eval's episode i (the same target draw and noise, default_rng([seed, i]));
replay.run_episode steps the replayer's MjData, which mujoco.viewer.launch_passive shows,
and the viewer is synced before every policy step, paced to real time (50 Hz policy).
One line per episode gives its final residuals. Closing the window ends the replay.

Needs a display: without one (no DISPLAY or WAYLAND_DISPLAY), or when the viewer cannot
open, one 'error:' line and exit code 2; eval --video renders an MP4 headless instead.
"""

import math
import os
import queue
import sys
import threading
import time
import warnings

from detumble_jax import cli

EXIT_BAD_INPUT = cli.EXIT_BAD_INPUT
LAUNCH_TIMEOUT_S = 30.0  # the viewer's window normally opens in about a second
PAUSE_S = 1.0  # between episodes: the final state stays on screen


class ViewError(ValueError):
  """No display, a viewer that does not open, or bad command-line input."""


class ViewerClosed(Exception):
  """The user closed the viewer window."""


def parse_args(argv):
  """Command-line arguments, checked."""
  from detumble_jax import policy as policy_lib  # pylint: disable=import-outside-toplevel
  p = cli.Parser(prog="python -m detumble_jax.view", description=__doc__.split("\n")[0])
  p.add_argument("--checkpoint", default=None,
                 help="run directory (config.json + checkpoints/); default checkpoints/paper")
  p.add_argument("--policy", default="ppo", choices=policy_lib.KINDS)
  p.add_argument("--episodes", type=int, default=1, help="episodes, one after another")
  p.add_argument("--seed", type=int, default=0, help="seed of the episode draws (>= 0)")
  p.add_argument("--steps", type=int, default=None,
                 help="policy steps per episode (default: the config's timing.episode_steps)")
  args = p.parse_args(argv)
  for name, low in (("episodes", 1), ("seed", 0), ("steps", 1)):
    value = getattr(args, name)
    if value is not None and value < low:
      raise ViewError(f"--{name} must be >= {low}, got {value}")
  return args


# --- the window ----------------------------------------------------------------------------
def check_display():
  """ViewError unless a display is named (DISPLAY or WAYLAND_DISPLAY; always true off Linux)."""
  if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                               or os.environ.get("WAYLAND_DISPLAY")):
    raise ViewError("no display for the viewer (DISPLAY and WAYLAND_DISPLAY are unset); "
                    "python -m detumble_jax.eval --video renders an MP4 without one")


def _glfw_ready():
  """ViewError unless GLFW initialises (it reaches the display) in this, the main, thread.

  The viewer's own thread would raise there instead, leaving launch_passive waiting forever.
  """
  import glfw  # pylint: disable=import-outside-toplevel
  with warnings.catch_warnings():  # GLFW reports its error as a warning, then returns False
    warnings.simplefilter("ignore")
    ok = glfw.init()
  if not ok:
    shown = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or "the display"
    raise ViewError(f"the viewer cannot open a window on {shown} (GLFW did not initialise)")


def open_viewer(model, data, timeout=LAUNCH_TIMEOUT_S):
  """mujoco.viewer.launch_passive's handle, or ViewError in one line."""
  import mujoco.viewer  # pylint: disable=import-outside-toplevel
  check_display()
  _glfw_ready()
  result = queue.Queue(1)

  def launch():
    try:
      result.put(mujoco.viewer.launch_passive(model, data))
    except Exception as e:  # pylint: disable=broad-except
      result.put(e)

  threading.Thread(target=launch, daemon=True).start()
  try:
    handle = result.get(timeout=timeout)
  except queue.Empty:
    raise ViewError(f"the viewer did not open within {timeout:.0f} s") from None
  if isinstance(handle, Exception):
    why = f"{type(handle).__name__}: {handle}".splitlines()[0]
    raise ViewError(f"the viewer cannot open: {why}")
  return handle


def aim_camera(handle, model, data):
  """The viewer's camera as the video's: above and beside the arms, aimed at the target."""
  from detumble_jax import video  # pylint: disable=import-outside-toplevel
  from detumble_jax import model as model_lib  # pylint: disable=import-outside-toplevel
  idx = model_lib.scene_index(model)
  with handle.lock():
    cam = handle.cam
    cam.distance, cam.azimuth, cam.elevation = (video.CAMERA[k] for k in
                                                ("distance", "azimuth", "elevation"))
    cam.lookat[:] = video.lookat(data, idx)


# --- replay ---------------------------------------------------------------------------------
class Paced:
  """The policy wrapped for a live view: before each action, show the state and keep time.

  replay.run_episode calls the policy once per policy step, with the replayer's MjData at
  that step's state, so the viewer shows every state of the episode but the last (show()).
  """

  def __init__(self, policy, handle, dt):
    self.policy, self.handle, self.dt = policy, handle, dt
    self.due = None  # wall-clock time at which the next state is shown

  def show(self):
    """Syncs the viewer once its state's time has come; ViewerClosed if it was closed."""
    if not self.handle.is_running():
      raise ViewerClosed
    now = time.perf_counter()
    self.due = now if self.due is None else self.due + self.dt
    if self.due > now:
      time.sleep(self.due - now)
    self.handle.sync()

  def restart(self):
    """The next show() starts a new real-time clock."""
    self.due = None

  def reset(self):
    """A new episode: the wrapped policy's reset() where it keeps a state."""
    from detumble_jax import replay  # pylint: disable=import-outside-toplevel
    if replay.is_stateful(self.policy):
      self.policy.reset()

  def __call__(self, obs):
    self.show()
    return self.policy(obs)


def episode_line(i, ep, rp):
  """'episode 0: final |v_deb| ..., detumbled at 0.32 s' of one replayed episode."""
  from detumble_jax import metrics  # pylint: disable=import-outside-toplevel
  s = metrics.episode_summary(ep, rp.policy_dt)
  finals = "  ".join(f"|{k}| {s[f'final_{k}']:.2e}" for k in metrics.RESIDUALS)
  t = s["time_to_detumble"]
  when = f"detumbled at {t:.2f} s" if math.isfinite(t) else "not detumbled"
  return f"episode {i}: {ep['steps']} steps, final {finals}; {when}"


def replay_live(rp, pol, handle, args, steps):
  """Episodes 0 .. N-1 in the viewer; returns how many ran to the end."""
  from detumble_jax import episodes, replay  # pylint: disable=import-outside-toplevel
  paced = Paced(pol, handle, rp.policy_dt)
  for i in range(args.episodes):
    draw, noise, flight = episodes.episode_inputs(rp, args.seed, i, steps, nominal=False)
    try:
      ep = replay.run_episode(rp, draw, paced, noise, steps, flight)
      paced.show()  # the last state
    except ViewerClosed:
      return i
    print(episode_line(i, ep, rp), flush=True)
    time.sleep(PAUSE_S)
    paced.restart()
  return args.episodes


def prepare(args):
  """(Replayer, policy, steps): everything that can fail on bad input."""
  from ml_collections import config_dict  # pylint: disable=import-outside-toplevel
  from detumble_jax import checkpoints, eval as eval_lib, policy as policy_lib, replay  # pylint: disable=import-outside-toplevel
  cfg, ckpt, _ = eval_lib.load_env_config(args)
  mlp = checkpoints.load_policy(ckpt) if args.policy == "ppo" else None
  rp = replay.Replayer(cfg)
  pol = policy_lib.make_policy(args.policy, config_dict.FrozenConfigDict(cfg), rp.model, mlp)
  steps = args.steps or cfg.timing.episode_steps
  per_step = cli.bytes_per_step(lambda t: replay.records(t, rp.model.nq, rp.model.nv, rp.obs_size))
  cli.check_memory(f"--steps {steps}", float(per_step) * (steps + 1),
                   f"{per_step} bytes per policy step of an episode's records")
  return rp, pol, steps


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input or
  without a display."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  args = parse_args(argv)
  check_display()  # before loading anything
  rp, pol, steps = prepare(args)
  handle = open_viewer(rp.model, rp.data)
  try:
    aim_camera(handle, rp.model, rp.data)
    done = replay_live(rp, pol, handle, args, steps)
  finally:
    handle.close()
  if done < args.episodes:
    print(f"viewer closed after {done} of {args.episodes} episodes")
  return 0


if __name__ == "__main__":
  sys.exit(main())
