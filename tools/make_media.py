"""The README's media: the shipped policy's qualitative episode as an MP4 and an animated WebP.

  MUJOCO_GL=osmesa python -m tools.make_media [--checkpoint checkpoints/paper] [--seconds 5]
      [--speed 1] [--out results/media/qualitative.mp4] [--webp results/media/qualitative.webp]
      [--webp-seconds 3]

The episode is eval's qualitative one (eval.qualitative_inputs, seed 0: nominal target,
+v_max and +w_max on every axis, the whole 15 s replayed on C MuJoCo); the video shows its
first --seconds at --speed times real time (default: 5 s at real time, 50 frames/s, the
policy rate), scene beside the residual-norm panel (detumble_jax.video). Needs a headless
GL (MUJOCO_GL=egl on a GPU, or libosmesa6) and the `video` extra. The WebP (for a README,
which shows no MP4) is the MP4's first --webp-seconds decoded again, at half size and 25
frames/s; --webp '' writes none.
"""

import argparse
import pathlib
import sys

from detumble_jax import checkpoints, cli, episodes, eval as eval_lib, replay, video

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "results" / "media" / "qualitative.mp4"
WEBP = OUT.with_suffix(".webp")
WEBP_STRIDE = 2  # every 2nd frame: 25 frames/s from 50
WEBP_SCALE = 2  # half the width and height


def parse_args(argv):
  """Command-line arguments."""
  p = cli.Parser(prog="python -m tools.make_media", description=__doc__.split("\n")[0])
  p.add_argument("--checkpoint", default=str(eval_lib.DEFAULT_CHECKPOINT))
  p.add_argument("--seconds", type=float, default=5.0, help="episode time shown (s)")
  p.add_argument("--speed", type=int, default=1, help="times real time (every k-th step)")
  p.add_argument("--out", default=str(OUT))
  p.add_argument("--webp", default=str(WEBP), help="animated WebP of the MP4's start ('': none)")
  p.add_argument("--webp-seconds", type=float, default=3.0, help="video time in the WebP (s)")
  return p.parse_args(argv)


def caption(args, mlp):
  """The panel's first line: which policy, which episode, how fast."""
  pace = "real time" if args.speed == 1 else f"{args.speed}x real time"
  return (f"{pathlib.Path(args.checkpoint).name} policy, step {mlp.step:,}; first {args.seconds:g} s "
          f"at {pace}\nnominal target, v0 = +v_max, w0 = +w_max on every axis")


def webp_from_mp4(mp4, webp, seconds, fps):
  """The first seconds of an MP4 as an animated WebP, WEBP_SCALE times smaller (Pillow)."""
  import imageio_ffmpeg  # pylint: disable=import-outside-toplevel
  from PIL import Image  # pylint: disable=import-outside-toplevel
  reader = imageio_ffmpeg.read_frames(str(mp4))
  with video.forks_quietly():  # the reader starts ffmpeg here
    width, height = next(reader)["size"]
  frames = []
  for k, raw in enumerate(reader):
    if k > seconds * fps:
      break
    if k % WEBP_STRIDE == 0:
      frame = Image.frombytes("RGB", (width, height), raw)
      frames.append(frame.resize((width // WEBP_SCALE, height // WEBP_SCALE), Image.LANCZOS))
  reader.close()
  frames[0].save(webp, save_all=True, append_images=frames[1:], loop=0, quality=70,
                 duration=round(1000 * WEBP_STRIDE / fps))


def main(argv=None) -> int:
  """Entry point (cli.run_main): one 'error: ...' line and exit code 2 on bad input."""
  return cli.run_main(_main, argv)


def _main(argv) -> int:
  """Replays the qualitative episode and writes the video."""
  args = parse_args(argv)
  load = argparse.Namespace(checkpoint=args.checkpoint, policy="ppo")
  cfg, ckpt, _ = eval_lib.load_env_config(load)
  mlp = checkpoints.load_policy(ckpt)
  rp = replay.Replayer(cfg)
  steps = cfg.timing.episode_steps
  draw, noise, flight = episodes.qualitative_inputs(rp, 0, steps)
  ep = replay.run_episode(rp, draw, mlp, noise, steps, flight)
  out = pathlib.Path(args.out)
  out.parent.mkdir(parents=True, exist_ok=True)
  video.render_video(rp, ep, out, t_end=args.seconds, speed=args.speed,
                     caption=caption(args, mlp))
  print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
  if args.webp:
    webp_from_mp4(out, args.webp, args.webp_seconds, round(1.0 / rp.policy_dt))  # the MP4's rate
    print(f"wrote {args.webp} ({pathlib.Path(args.webp).stat().st_size / 1e6:.2f} MB)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
