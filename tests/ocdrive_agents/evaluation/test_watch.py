"""``python -m ocdrive_agents.rollout --watch`` (issue 29, item 1): one rollout of a shipped model
in a real window on a virtual X display (Xvfb), at the env's frame rate, showing the policy's
view (boxes by selector weight, the selected ones labelled, the action) beside the map; one line
without a display. The window tests skip, saying so, where Xvfb is not installed."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.spec import FRAME_HZ
from ocdrive_env.viewer import Viewer

from ocdrive_agents.drivers import ExpertPID, load_agent, top_boxes
from ocdrive_agents.driving import command_of
from ocdrive_agents.evaluation import watch as W
from ocdrive_agents.evaluation.protocol import Protocol
from ocdrive_agents.evaluation.report import draw_attention_frame
from ocdrive_agents.evaluation.report.frames import model_view
from ocdrive_agents.evaluation.rollout import _Agents, _plan, main

pytestmark = pytest.mark.usefixtures("one_thread")
WATCH = ["--model", "sparse", "--watch", "--env", "OCDrive-Urban-v0", "--locations", "urban/test-0"]


def _one_line(capsys, argv, code) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    return err


def test_watch_without_a_display_is_one_line(no_display, capsys):
    err = _one_line(capsys, WATCH, 1)
    assert "--watch needs a display; neither DISPLAY nor WAYLAND_DISPLAY is set" in err and "--video" in err
    assert "drop --video" in _one_line(capsys, WATCH + ["--video"], 2)


def test_the_seed_is_the_evaluations_rollout_0(tmp_path):
    agents = _Agents({"urban": None}, {}, {"urban": {}})
    for seed in (0, 7):
        job = _plan("expert", [("urban", "urban/test-0")], "gt", Protocol(rollouts=2), tmp_path, agents, seed,
                    False, False)[0]
        assert job.k == 0 and job.seed == W.rollout_seed(seed)


def _frame(model: str):
    """A frame of the town with several boxes, the agent having acted on it."""
    agent = load_agent(model, None, "urban")
    env = OCDriveEnv(scene="urban", location="test-0", action_mode="continuous")
    obs, _ = env.reset(seed=5)
    agent.reset(env, 5)
    for _ in range(40):
        action = agent.act(obs, env)
        if obs["box_mask"].sum() >= 4:
            return env, obs, agent, action
        obs, *_ = env.step(np.asarray(command_of(env, action), np.float32))
    raise AssertionError("no frame with 4 boxes")


def test_the_frame_is_the_policys_view_with_its_selected_boxes_beside_the_map():
    for model in ("sparse", "dense"):
        env, obs, agent, action = _frame(model)
        weights, selected, attention = model_view(agent, obs, intervened=False)
        real = obs["box_mask"].astype(bool)
        k = agent.model.config.k
        assert weights is not None and attention is None and selected.sum() == min(k, real.sum())
        if model == "sparse":
            assert np.array_equal(selected, agent.last.kept[0].numpy())      # the head's own top-k
        else:                                                                # dense keeps all: its k largest
            assert np.array_equal(selected, top_boxes(weights[None], real[None], obs["boxes"][None], k)[0])
        frame = W.watch_frame(env, obs, agent, action, intervened=False)
        view = draw_attention_frame(obs["image"], obs["boxes"], obs["box_mask"], weights=weights, kept=selected,
                                    action=int(action), scale=W.SCALE, speed=float(obs["speed"][0]))
        plain = draw_attention_frame(obs["image"], obs["boxes"], obs["box_mask"], action=int(action),
                                     scale=W.SCALE, speed=float(obs["speed"][0]))
        h, w = view.shape[:2]
        assert frame.shape == (h, w + h, 3)
        assert np.array_equal(frame[:, :w], view) and not np.array_equal(view, plain)   # boxes by weight
        assert np.array_equal(frame[:, w:], env.top_down(h))
    assert model_view(agent, obs, intervened=True) == (None, None, None)   # the expert's frames: no weights
    assert model_view(ExpertPID(), obs, intervened=False) == (None, None, None)


class _Grabbing(Viewer):
    """A viewer that also checks, at frame ``at``, that the X server's screen shows the frame."""

    def __init__(self, display, at: int, close_at: int | None = None) -> None:
        super().__init__("test", fps=FRAME_HZ)
        self.display, self.at, self.close_at, self.found = display, at, close_at, None

    def show(self, frame, wait=True) -> bool:
        shown = super().show(frame, wait)
        if self.frames == self.at:
            self.found = self.display.find(frame)
        if shown and self.frames == self.close_at:      # as if its close button were clicked
            self.pg.event.post(self.pg.event.Event(self.pg.QUIT))
        return shown


def test_watch_drives_one_rollout_in_a_window_at_the_frame_rate(x_display):
    viewer = _Grabbing(x_display, at=6)
    lines = []
    start = time.perf_counter()
    rec = W.watch("sparse", "urban", "urban/test-0", minutes=1.0 / 60, viewer=viewer, echo=lines.append)
    elapsed = time.perf_counter() - start
    frames = int(round(FRAME_HZ))
    assert rec is not None and rec["frames"] == frames == viewer.frames
    assert viewer.found is not None, "the window does not show the frame it was given"
    assert elapsed >= (frames - 1) / FRAME_HZ and viewer.closed
    assert lines[0].startswith("watching sparse on gt boxes at urban/test-0") and "intervention" in lines[1]


def test_closing_the_window_stops_the_rollout(x_display):
    viewer = _Grabbing(x_display, at=-1, close_at=3)
    lines = []
    assert W.watch("sparse", "urban", "urban/test-0", minutes=0.5, viewer=viewer, echo=lines.append) is None
    assert viewer.frames == 3 and lines[-1].startswith("window closed after 3 frames")


def test_the_command_watches(x_display, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(WATCH + ["--minutes", str(0.5 / 60)]) == 0
    out = capsys.readouterr().out
    assert "watching sparse" in out and " m in " in out
    assert list(Path(tmp_path).iterdir()) == []                                # writes nothing


def test_the_expert_has_no_model_view():
    """The privileged expert keeps its own state in ``last`` (no selector): nothing to draw,
    and no error (it once failed every expert evaluation that recorded incident frames)."""
    from ocdrive_env.expert import Expert

    env = OCDriveEnv(scene="urban", location="test-0", action_mode="continuous")
    obs, _ = env.reset(seed=0)
    expert = Expert()
    expert.reset(env, seed=0)
    expert.act(obs, env)
    assert expert.last is not None
    assert model_view(expert, obs, intervened=False) == (None, None, None)
    env.close()
