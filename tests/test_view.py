"""The live viewer: one error line and exit 2 without a display; the paced replay with a stand-in."""

import contextlib

import pytest

from detumble_jax import view


def _no_display(monkeypatch):
  monkeypatch.setattr(view.sys, "platform", "linux")
  monkeypatch.delenv("DISPLAY", raising=False)
  monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


def _one_error_line(capsys):
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("error: "), err
  return err[0]


def test_no_display_is_one_error_line_and_exit_2(monkeypatch, capsys):
  _no_display(monkeypatch)
  assert view.main(["--episodes", "2"]) == view.EXIT_BAD_INPUT
  assert "no display" in _one_error_line(capsys)


def test_a_viewer_that_cannot_open_is_one_error_line(monkeypatch, capsys):
  monkeypatch.setenv("DISPLAY", ":99")

  def fail(model, data):
    raise view.ViewError("the viewer cannot open a window on :99 (GLFW did not initialise)")
  monkeypatch.setattr(view, "open_viewer", fail)
  assert view.main(["--policy", "zero"]) == view.EXIT_BAD_INPUT
  assert "cannot open" in _one_error_line(capsys)


@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--policy", "nope"], "argument --policy: invalid choice: 'nope'"),
    (["--checkpoint", "/no/such/run"], "checkpoint directory /no/such/run does not exist")])
def test_bad_input_is_one_error_line(argv, message, monkeypatch, capsys):
  monkeypatch.setenv("DISPLAY", ":99")
  monkeypatch.setattr(view, "open_viewer", lambda m, d: pytest.fail("opened"))
  assert view.main(argv) == view.EXIT_BAD_INPUT
  assert message in _one_error_line(capsys)


class FakeViewer:
  """launch_passive's handle, counting syncs; closes itself after `close_after` of them."""

  def __init__(self, close_after=None):
    self.syncs, self.close_after, self.closed = 0, close_after, False
    self.cam = type("Cam", (), {"lookat": [0.0, 0.0, 0.0]})()

  def is_running(self):
    return not self.closed and (self.close_after is None or self.syncs < self.close_after)

  def sync(self):
    self.syncs += 1

  def lock(self):
    return contextlib.nullcontext()

  def close(self):
    self.closed = True


def test_episodes_replay_into_the_viewer_step_by_step(monkeypatch, capsys):
  monkeypatch.setenv("DISPLAY", ":99")
  monkeypatch.setattr(view, "PAUSE_S", 0.0)
  fake = FakeViewer()
  monkeypatch.setattr(view, "open_viewer", lambda m, d: fake)
  assert view.main(["--policy", "zero", "--episodes", "2", "--steps", "3"]) == 0
  assert fake.syncs == 2 * (3 + 1)  # every state of each episode, t_0 .. t_3
  assert fake.closed
  out = capsys.readouterr().out.splitlines()
  assert [line.split(":")[0] for line in out] == ["episode 0", "episode 1"]
  assert "3 steps" in out[0] and "|w_deb|" in out[0]


def test_closing_the_window_ends_the_replay(monkeypatch, capsys):
  monkeypatch.setenv("DISPLAY", ":99")
  fake = FakeViewer(close_after=2)
  monkeypatch.setattr(view, "open_viewer", lambda m, d: fake)
  assert view.main(["--policy", "zero", "--episodes", "3", "--steps", "5"]) == 0
  assert capsys.readouterr().out.strip() == "viewer closed after 0 of 3 episodes"
