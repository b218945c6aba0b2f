"""One DAgger episode: the expert and the learner share the wheel, the expert labels every frame.

Per frame the expert acts with probability ``beta`` (its continuous command), else the learner
(a discrete action through the env's PID, reset at every hand-over from the expert). Every frame
records what a demonstration does plus :data:`DAGGER_FIELDS` (and, with
:attr:`MixtureSpec.record_detector`, the learned detector's columns of a labelled dataset: with
``boxes="detector"`` the boxes the learner acted on). The episode is the one driving
loop (:func:`ocdrive_agents.driving.drive`) with the learner at the wheel, the beta coin
(:class:`ExpertShare`) taking it back, and the demonstrations' recorder
(:class:`~ocdrive_agents.data.episodes.EpisodeRecorder`).

With ``takeover_s > 0`` the expert also takes over where the closed-loop protocol would
(:class:`Takeover`, the protocol's :class:`~ocdrive_agents.evaluation.protocol.Intervener`): on a
collision, an exit from the road or a stuck car (15 s without progress while nothing holds it),
the bodies are separated (a car off the road is put back on its lane), the expert drives for at
least ``takeover_s`` seconds and until it has recovered, then the learner drives again. Without
it, a learner that leaves the road drives on off the road, and one that stands at a green light
stands there for the rest of the episode: the aggregate fills with states no policy should be
in, many times over. The episode's attributes count the incidents (``takeovers``, by cause) and
the distance driven outside take-overs (``driven_m``): the round's on-policy interventions per
100 m, measured on the training locations while collecting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import IMAGE_SIZE

from ocdrive_agents.data.episodes import (ENV_SCENES, FRAME_FIELDS, FUTURE_FRAMES, Episode, EpisodeRecorder,
                                          episode_attrs, episode_seconds, fits, relevance_columns)
from ocdrive_agents.driving import Hooks, Seat, SeparateCollisions, drive_together
from ocdrive_agents.evaluation.protocol import Intervener, Protocol
from ocdrive_agents.perception.label import DETECTOR_FIELDS, detector_relevant

#: per-frame columns of the aggregate besides FRAME_FIELDS (and the writer's EXTRA_FIELDS)
DAGGER_FIELDS: dict[str, str] = {"round": "int16", "expert_acted": "bool", "learner_action": "int8"}


class DaggerError(OCDriveError):
    """A DAgger run that cannot start or go on; the message says what to do."""


@dataclass(frozen=True)
class MixtureSpec:
    """Everything that determines one DAgger episode (with the learner's weights).

    Attributes:
        env_id: ``"OCDrive-Urban-v0"`` or ``"OCDrive-Highway-v0"``.
        index: global episode index in the aggregate dataset.
        seed: the episode seed (location, traffic, route, detector noise and the who-acts coin).
        frames: frames recorded (at 12 Hz).
        round: the DAgger round.
        beta: probability that the expert acts, drawn afresh every frame.
        image_size: ``(height, width)`` of the camera.
        boxes: the box stream the learner sees (``gt`` and ``noisy`` are always recorded).
        record_detector: also record the learned detector's boxes as the labelled datasets have
            them (:data:`~ocdrive_agents.perception.label.DETECTOR_FIELDS`): with
            ``boxes="detector"`` the boxes the learner acted on, which are exactly what
            :func:`~ocdrive_agents.perception.label.label` gives for the recorded image.
        location: ``"train"`` (a random training location) or a fixed one.
        takeover_s: > 0: the expert takes over where the protocol would, for at least this many
            seconds (:class:`Takeover`); 0: never (the learner drives on after any incident).
    """

    env_id: str
    index: int
    seed: int
    frames: int
    round: int
    beta: float
    image_size: tuple[int, int] = IMAGE_SIZE
    boxes: str = "gt"
    location: str = "train"
    takeover_s: float = 0.0
    record_detector: bool = False


def make_mixture_env(spec: MixtureSpec) -> OCDriveEnv:
    """An environment for :func:`drive_mixture_episode` (continuous actions, expert labels on)."""
    return OCDriveEnv(scene=ENV_SCENES[spec.env_id], location=spec.location, boxes=spec.boxes,
                      action_mode="continuous", image_size=tuple(spec.image_size),
                      episode_s=episode_seconds(spec.frames), expert_labels=True)


def after_collision(env: OCDriveEnv, info: dict) -> dict:
    """What a mixture episode does after a collision: separate the bodies
    (:meth:`~ocdrive_env.envs.OCDriveEnv.separate_collision`, which may put the ego back on its
    lane) and observe again, so the next frame's observation and expert label are of the state
    driven on. Returns the new observation; ``info`` is updated in place (for a replay)."""
    obs, fresh = env.separate_collision(observe=True)
    info.update(fresh)
    return obs


class ExpertShare(Hooks):
    """The who-acts coin: every frame the expert takes the wheel with probability ``beta`` (its
    continuous command, ``info["expert_command"]``); at each hand-over from the expert to the
    learner the env's PID starts afresh."""

    def __init__(self, env: OCDriveEnv, beta: float, seed: int) -> None:
        self.env, self.beta = env, float(beta)
        self.coin = np.random.default_rng([int(seed), 0xDA66E4])
        self.learner_driving = False

    def choose(self, t, obs, info):
        if self.coin.random() < self.beta:
            self.learner_driving = False
            return np.asarray(info["expert_command"], dtype=np.float64)
        if not self.learner_driving:
            self.env.pid.reset()                 # a hand-over: the PID starts afresh
        self.learner_driving = True
        return None


class Takeover(Intervener):
    """The protocol's take-over inside a DAgger episode: an incident of the mixture's driving
    (outside a take-over) is counted in ``log`` and the expert drives until it has recovered
    (:class:`~ocdrive_agents.evaluation.protocol.Intervener`, with ``takeover_s`` as its shortest
    take-over). The frame after a separation starts from a new observation of the separated
    state, so that every recorded frame's label is the expert's for the image it shows."""

    def __init__(self, env: OCDriveEnv, takeover_s: float, seed: int, learner, offroad: bool) -> None:
        super().__init__(env, Protocol(takeover_min_s=float(takeover_s)), seed=int(seed) ^ 0x7A4E, agent=learner,
                         offroad=offroad)

    def stepped(self, t, obs, info):
        started = not self.intervened and not self.active
        obs, info = super().stepped(t, obs, info)
        if (started and self.active) or (self.intervened and info["new_collision"]):
            obs, fresh = self.env.separate_collision(observe=True)      # the state driven on from here
            info = {**info, **fresh}
        return obs, info

    def summary(self) -> dict:
        """``takeovers`` (incidents by cause) and ``driven_m`` (distance outside take-overs)."""
        return {"takeovers": {k: int(v) for k, v in self.log.causes.items()},
                "driven_m": round(float(self.log.distance_m), 3)}


class _MixtureRecorder(EpisodeRecorder):
    def __init__(self, env: OCDriveEnv, spec: MixtureSpec, progress) -> None:
        fields = dict(FRAME_FIELDS)
        if spec.record_detector:
            fields.update(DETECTOR_FIELDS)
        fields.update({k: (v, ()) for k, v in DAGGER_FIELDS.items()})
        super().__init__(env, int(spec.frames), fields, progress)
        self.round, self.detector = spec.round, bool(spec.record_detector)

    def columns(self, t, obs, info, action, command, driver_acted) -> dict:
        learner_action = int(action) if driver_acted and isinstance(action, (int, np.integer)) else -1
        out = {"label": int(info["expert_action"]),
               "expert_command": np.asarray(info["expert_command"], dtype=np.float64),
               "executed_command": command, "round": self.round, "expert_acted": not driver_acted,
               "learner_action": learner_action, **relevance_columns(self.env, self.env.expert_relevant)}
        if self.detector:
            out.update(self._detector(t, out["gt_relevant"]))
        return out

    def _detector(self, t: int, gt_relevant: np.ndarray) -> dict:
        """The learned detector's columns of frame ``t``: its boxes as the env observes them (the
        observation's own with ``boxes="detector"``: the detector runs once a frame) and the rows
        matching the expert's relevant object among the recorded ``gt`` boxes, as
        :func:`~ocdrive_agents.perception.label.label` writes them."""
        det = self.env.box_streams(("detector",))["detector"]
        return {"detector_boxes": det["boxes"], "detector_box_mask": det["box_mask"],
                "detector_box_class": det["box_class"], "detector_box_score": det["box_score"],
                "detector_relevant": detector_relevant(det["boxes"], det["box_mask"], det["box_class"],
                                                       self.out["gt_boxes"][t], self.out["gt_box_class"][t],
                                                       gt_relevant)}


def _check_env(spec: MixtureSpec, env: OCDriveEnv) -> None:
    if not fits(env, spec.env_id, spec.image_size) or env.boxes_mode != spec.boxes or not env.expert_labels \
            or env.action_mode != "continuous":
        raise DaggerError(f"env of scene {env.world_config.scene} at {env.camera_config.height_px}x"
                          f"{env.camera_config.width_px}, boxes {env.boxes_mode} cannot drive {spec.env_id} at "
                          f"{tuple(spec.image_size)}, boxes {spec.boxes}; use make_mixture_env(spec)")


def drive_mixture_episode(spec: MixtureSpec, learner, env: OCDriveEnv | None = None, progress=None) -> Episode:
    """Drive and record one DAgger episode: per frame the expert acts with probability ``beta``
    (its continuous command), else ``learner`` (any :class:`~ocdrive_agents.drivers.Driver`,
    usually :class:`~ocdrive_agents.drivers.PolicyDriver`; a discrete action goes through the
    env's PID, which is reset at every hand-over from the expert to the learner).

    Every frame records :data:`~ocdrive_agents.data.episodes.FRAME_FIELDS` as a demonstration does
    (``label`` and ``expert_command``: the expert's for the state the frame shows, whoever
    acted; ``executed_command``: what was executed; ``noise``/``after_noise`` false; the
    ``relevant_*`` fields: the expert's relevant object of that state) plus
    :data:`DAGGER_FIELDS`. On a collision the bodies are separated, the state observed again
    (:func:`after_collision`) and driving goes on; with ``spec.takeover_s > 0`` every incident
    of the mixture's driving also hands the wheel to the expert until it has recovered
    (:class:`Takeover`), and the attributes count them (``takeovers``, ``driven_m``).

    Args:
        spec: what to drive.
        learner: the policy being trained.
        env: an env made by :func:`make_mixture_env` for the same env id, image size and boxes,
            reused across episodes (optional).
        progress: optional callable, called with the number of frames recorded since the last call.
    """
    return drive_mixture_episodes([spec], [learner], [env], progress)[0]


def drive_mixture_episodes(specs: list[MixtureSpec], learners: list, envs: list | None = None,
                           progress=None) -> list[Episode]:
    """:func:`drive_mixture_episode` for several episodes driven together
    (:func:`~ocdrive_agents.driving.drive_together`): each frame the learners that act (no coin
    nor take-over took the wheel) act in one batched forward pass. ``learners``: one per spec
    (twins of a policy, :meth:`~ocdrive_agents.drivers.PolicyDriver.twin`); ``envs``: one per spec
    (each made by :func:`make_mixture_env`, or None for a fresh one). Each episode is the one
    :func:`drive_mixture_episode` drives for its spec alone, bit for bit."""
    envs = list(envs) if envs is not None else [None] * len(specs)
    if not len(learners) == len(envs) == len(specs):
        raise DaggerError(f"drive_mixture_episodes takes one learner and env per spec ({len(specs)}), got "
                          f"{len(learners)} and {len(envs)}")
    seats, ends = [], []
    for spec, learner, env in zip(specs, learners, envs):
        seat, end = _mixture_seat(spec, learner, env, progress)
        seats.append(seat)
        ends.append(end)
    drive_together(seats)
    return [end() for end in ends]


def _mixture_seat(spec: MixtureSpec, learner, env: OCDriveEnv | None, progress) -> tuple[Seat, object]:
    """One episode of :func:`drive_mixture_episodes`, reset and ready: its seat of the driving
    loop and ``end() -> Episode`` once it is driven."""
    if not 0.0 <= float(spec.beta) <= 1.0:
        raise DaggerError(f"beta={spec.beta!r} is out of range; give a probability in [0, 1]")
    env = env or make_mixture_env(spec)
    _check_env(spec, env)
    obs, info = env.reset(seed=int(spec.seed),
                          options={"location": spec.location, "episode_s": episode_seconds(spec.frames)})
    learner.reset(env, seed=int(spec.seed))
    recorder = _MixtureRecorder(env, spec, progress)
    share = ExpertShare(env, spec.beta, spec.seed)
    takeover = (Takeover(env, spec.takeover_s, spec.seed, learner, offroad=bool(info["offroad"]))
                if spec.takeover_s > 0 else None)
    hooks = ([takeover, share, recorder] if takeover is not None
             else [share, recorder, SeparateCollisions(env, observe=True)])

    def end() -> Episode:
        attrs = episode_attrs(env, spec.env_id, spec.index, spec.seed, spec.frames, f"dagger-round-{spec.round}")
        attrs.update({"round": int(spec.round), "beta": float(spec.beta)})
        if takeover is not None:
            attrs.update(takeover.summary())
        return Episode(frames=recorder.finish(), attrs=attrs)

    return Seat(env, learner, int(spec.frames) + FUTURE_FRAMES, obs, info, hooks), end
