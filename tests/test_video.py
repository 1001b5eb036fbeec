"""The episode video: frames that decode, and one-line VideoErrors without GL or encoder.

Rendering runs in a subprocess: MuJoCo picks its GL backend once per process (and PyOpenGL
its platform), so this test process stays as it was.
"""

import ctypes.util
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from detumble_jax import video

ROOT = pathlib.Path(__file__).resolve().parents[1]
# subprocess forks and at once executes Python: JAX's threads (loaded by other tests) stay out
pytestmark = pytest.mark.filterwarnings(r"ignore:os\.fork\(\) was called:RuntimeWarning")
# A 2-step episode of the zero policy (3 states), rendered to argv[1]; prints the VideoError.
RENDER = """
import sys
import numpy as np
from detumble_jax import config, replay, video
rp = replay.Replayer(config.default_config())
draw = rp.nominal(np.full(3, 0.01), np.full(3, 0.05))
ep = replay.run_episode(rp, draw, lambda obs: np.zeros(20), np.zeros((3, 6)), 2)
try:
  video.render_video(rp, ep, sys.argv[1])
except video.VideoError as e:
  print(f"VideoError: {e}")
"""


def _render(path, env):
  return subprocess.run([sys.executable, "-c", RENDER, str(path)], cwd=ROOT, env=env,
                        capture_output=True, text=True, timeout=300, check=False)


def _headless_env(**extra):
  """This environment without a display, plus extra."""
  env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
  env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **extra)
  return env


def headless_gl():
  """The MUJOCO_GL to render with: the user's, else video.default_gl(), else Mesa's EGL where
  it is installed (its llvmpipe driver renders on the CPU, no GPU needed); None without."""
  if "MUJOCO_GL" in os.environ:
    return os.environ["MUJOCO_GL"]
  return video.default_gl() or ("egl" if ctypes.util.find_library("EGL_mesa") else None)


def test_three_frames_decode(tmp_path):
  pytest.importorskip("imageio")
  imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
  gl = headless_gl()
  if gl is None:
    pytest.skip("no headless GL here (no GPU for EGL, no libOSMesa, no Mesa EGL)")
  out = tmp_path / "ep.mp4"
  res = _render(out, _headless_env(MUJOCO_GL=gl))
  assert res.returncode == 0 and "VideoError" not in res.stdout, res.stdout + res.stderr[-2000:]
  frames, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
  assert frames == 3
  assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left
  reader = imageio_ffmpeg.read_frames(str(out))
  meta = next(reader)
  width, height = video.VIDEO_SIZE[1] + video.PANEL_WIDTH, video.VIDEO_SIZE[0]
  assert meta["size"] == (width, height)
  first = np.frombuffer(next(reader), np.uint8).reshape(height, width, 3)
  reader.close()
  scene = first[:, :video.VIDEO_SIZE[1]].astype(np.float64)
  assert scene.std() > 10.0  # the rendered scene, not a blank frame


def test_no_gl_is_one_line_video_error(tmp_path):
  # GLFW needs a display: without one there is no context (nor with glfw absent)
  res = _render(tmp_path / "ep.mp4", _headless_env(MUJOCO_GL="glfw"))
  assert res.returncode == 0, res.stderr[-2000:]
  lines = res.stdout.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("VideoError: "), res.stdout
  assert "MUJOCO_GL" in lines[0] or "imageio" in lines[0]  # whichever is missing first
  assert not (tmp_path / "ep.mp4").exists()


def test_no_encoder_is_one_line_video_error(monkeypatch):
  monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import raises ImportError
  with pytest.raises(video.VideoError) as e:
    video.render_video(None, {}, "unused.mp4")
  assert "\n" not in str(e.value) and "imageio-ffmpeg" in str(e.value)


def test_select_gl_keeps_the_users_choice(monkeypatch):
  monkeypatch.setenv("MUJOCO_GL", "egl")
  assert video.select_gl() == "egl"
  monkeypatch.delenv("MUJOCO_GL")
  monkeypatch.setattr(video, "default_gl", lambda: "osmesa")
  assert video.select_gl() == "osmesa" and os.environ["MUJOCO_GL"] == "osmesa"


def test_frame_rows_cut_and_speed_up():
  ep = {"qpos": np.zeros((11, 2)), "time": np.arange(11) * 0.02}
  ep["qpos"][9:] = np.nan  # an unstable stop
  assert list(video.frame_rows(ep, 0.02)) == list(range(9))
  assert list(video.frame_rows(ep, 0.02, t_end=0.1)) == [0, 1, 2, 3, 4, 5]
  assert list(video.frame_rows(ep, 0.02, speed=3)) == [0, 3, 6]


def test_panel_frames_are_images_that_change():
  t = np.arange(51) * 0.02
  norms = np.exp(-t[:, None] * np.array([5.0, 6.0, 7.0, 8.0])) * 1e-2
  panel = video.Panel(t, norms, 240, 200, caption="test")
  first, later = panel.frame(0), panel.frame(40)
  assert first.shape == later.shape == (240, 200, 3) and first.dtype == np.uint8
  assert np.any(first != later)
