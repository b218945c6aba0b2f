"""Traffic lights: which intersections have them, their phases, and which lanes each one governs.

A *signal* is the light of one approach (one arm) of a signalised intersection; it governs the
road lanes of that approach, at their stop line. Every signalised node runs a two-group cycle:

```
 group 0 (east-west approaches)  GREEN ........ YELLOW . RED (all red) ......................
 group 1 (north-south)           RED ................... RED (all red) GREEN ........ YELLOW .
                                 |<- green_s ->|<-y_s->|<- all_red_s ->|<- green_s ->|<-y_s->|<- all_red_s
```

so one cycle lasts ``2 * (green_s + yellow_s + all_red_s)``. Each node's cycle starts at a
seeded offset (per episode), so neighbouring lights are not in step. Left turns on green yield to
oncoming traffic (the priority rules of :mod:`.town_lanes` still apply within a green group).

Pedestrians on a crosswalk walk parallel to the traffic of one group: a crosswalk over a north
or south arm (it crosses the north-south road) walks with the east-west green, and the other way
round. They may *start* crossing only while their group is green with enough green left to
cross: the *flashing don't-walk* of a crosswalk lasts the time to cross it at the slowest
crossing pace (:data:`CLEAR_PACE_MPS`) less the yellow, at least ``walk_clear_s``, and leaves
at least :data:`MIN_WALK_S` of walk (:attr:`Signals.clear_s`). So the last walkers are off
before the yellow ends, and a turning car waiting for them can take its turn on the yellow.

Who obeys (:func:`held_by_light`, the one rule for traffic and the expert): a vehicle before its
stop line does not enter the intersection on red, nor on yellow while it can still stop
comfortably before the line (``v^2 / (2 decel) < distance``); one that already holds its path
(traffic's reservation) goes on. On green, priority rules apply only among vehicles the lights
let go (a car facing red is not yielded to).

Which nodes get lights (``WorldConfig.traffic_lights``): ``"major"`` (default) every node of
three or more arms where a major road meets another road; ``"all"`` every node of three or
more arms; ``"none"`` no lights (priority rules only, as before lights existed).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GREEN, YELLOW, RED = 0, 1, 2
"""Light states (``uint8``)."""
LIGHT_NAMES: tuple[str, ...] = ("green", "yellow", "red")
"""Name of each light state, indexed by state."""
NO_LIGHT = -1
"""The state of a lane (or an ego) that no light governs."""
LIGHT_MODES: tuple[str, ...] = ("none", "major", "all")
"""Accepted values of ``WorldConfig.traffic_lights``."""
CLEAR_PACE_MPS = 1.25
"""The slowest pedestrian crossing pace (m/s) the flashing don't-walk is timed for."""
MIN_WALK_S = 4.0
"""Every green leaves pedestrians at least this long to start crossing."""


def held_by_light(light: np.ndarray, speed: np.ndarray, to_line: np.ndarray, decel: float) -> np.ndarray:
    """``bool[n]``: vehicles that must stop at their stop line for the light.

    Args:
        light: ``int[n]`` the light governing each vehicle's lane (:data:`NO_LIGHT` where none).
        speed: ``float[n]`` m/s. to_line: ``float[n]`` metres from the front bumper to the stop
            line (negative once past it). decel: the comfortable deceleration, m/s^2.

    Red holds a vehicle that has not passed its line; yellow holds one that can still stop
    comfortably before it (``speed^2 / (2 decel) < to_line``).
    """
    light, speed, to_line = np.asarray(light), np.asarray(speed), np.asarray(to_line)
    before = to_line > -0.3
    return before & ((light == RED) | ((light == YELLOW) & (speed * speed / (2.0 * decel) < to_line)))


@dataclass(frozen=True)
class SignalTiming:
    """Phase durations in seconds (one cycle is ``2 * (green_s + yellow_s + all_red_s)``).

    Attributes:
        green_s: green time of each group. yellow_s: yellow after it. all_red_s: all-red
            clearance before the other group's green. walk_clear_s: pedestrians do not start
            crossing with less green than this left (the shortest flashing don't-walk; longer
            crosswalks get longer, :func:`clearance_s`).
    """

    green_s: float = 14.0
    yellow_s: float = 3.0
    all_red_s: float = 2.0
    walk_clear_s: float = 5.0

    @property
    def cycle_s(self) -> float:
        return 2.0 * (self.green_s + self.yellow_s + self.all_red_s)


@dataclass
class Signal:
    """The light of one approach.

    Attributes:
        index: position in :attr:`Signals.signals`. node: the intersection. arm: the neighbour
            node the approach comes from. direction: the arm's direction seen from ``node``
            (0 E, 1 N, 2 W, 3 S). group: 0 east-west, 1 north-south.
        lanes: the road lanes it governs (they end at its stop line).
        stop_xy: ``float[2]`` the middle of its stop line.
        heads_xyz: ``float[h, 3]`` the centres of its signal heads (x, y, z up).
        heads_yaw: ``float[h]`` the direction each head faces (towards the approaching traffic).
    """

    index: int
    node: int
    arm: int
    direction: int
    group: int
    lanes: list[int]
    stop_xy: np.ndarray
    heads_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    heads_yaw: np.ndarray = field(default_factory=lambda: np.zeros(0))


def signalised_nodes(town, mode: str) -> list[int]:
    """The nodes of ``town`` that get lights under ``mode`` (see :data:`LIGHT_MODES`)."""
    if mode == "none":
        return []
    out = []
    for c, (i, j) in enumerate(town.grid_index):
        arms = town.arms[c]
        if len(arms) < 3:
            continue
        if mode == "all":
            out.append(c)
            continue
        ew_major = j in town.major_x and any(d in arms for d in (0, 2))
        ns_major = i in town.major_y and any(d in arms for d in (1, 3))
        meets_other = (ew_major and any(d in arms for d in (1, 3))) or (ns_major and any(d in arms for d in (0, 2)))
        if meets_other:
            out.append(c)
    return out


class Signals:
    """The lights of one town for one episode.

    Args:
        town: the :class:`~ocdrive_env.world.town.Town`.
        mode: which nodes get lights (:data:`LIGHT_MODES`).
        timing: phase durations.
        rng: draws each node's cycle offset.

    Attributes:
        signals: one :class:`Signal` per approach of every signalised node.
        nodes: the signalised nodes. offset_s: per signalised node, its cycle offset.
        lane_signal: ``int64[n_lanes]`` the signal governing each lane, or -1.
        crosswalk_group: ``int64[n_crosswalks]`` the group a crosswalk walks with, or -1 when it
            is not at a signalised node.
        clear_s: ``float64[n_crosswalks]`` the flashing don't-walk of each crosswalk: seconds
            before the end of the green when pedestrians stop starting (see the module docstring).
    """

    def __init__(self, town, mode: str, timing: SignalTiming, rng: np.random.Generator) -> None:
        from .signal_heads import place_heads

        self.timing = timing
        self.nodes = signalised_nodes(town, mode)
        self.offset_s = {c: float(rng.uniform(0.0, timing.cycle_s)) for c in self.nodes}
        self.signals: list[Signal] = []
        self.lane_signal = np.full(len(town.lane_info), -1, np.int64)
        for c in self.nodes:
            for d, p in sorted(town.arms[c].items()):
                lanes = [li.index for li in town.lane_info
                         if li.kind == "road" and li.node == c and li.start_node == p]
                ends = np.array([town.lanes.polyline(ln)[-1] for ln in lanes])
                back = town.lane_info[lanes[0]].stop_back_m
                u = (ends.mean(0) - town.nodes[c])
                u = u / max(np.hypot(*u), 1e-9)
                sig = Signal(index=len(self.signals), node=c, arm=p, direction=d, group=0 if d in (0, 2) else 1,
                             lanes=lanes, stop_xy=ends.mean(0) + u * back)
                self.signals.append(sig)
                self.lane_signal[lanes] = sig.index
        for sig in self.signals:
            sig.heads_xyz, sig.heads_yaw = place_heads(town, sig)
        self.crosswalk_group = np.full(len(town.crosswalks), -1, np.int64)
        signalised = set(self.nodes)
        for ci, cw in enumerate(town.crosswalks):
            if cw.node in signalised:
                d = [k for k, v in town.arms[cw.node].items() if v == cw.arm][0]
                self.crosswalk_group[ci] = 0 if d in (1, 3) else 1
        lit = self.crosswalk_group >= 0
        self._crosswalk_lit = lit
        self.clear_s = np.array([clearance_s(float(np.hypot(*(cw.ends[1] - cw.ends[0]))), timing)
                                 for cw in town.crosswalks], np.float64).reshape(-1)
        self._crosswalk_offset = np.array([self.offset_s[cw.node] if ok else 0.0
                                           for cw, ok in zip(town.crosswalks, lit)], np.float64)
        self._node_of = np.array([s.node for s in self.signals], np.int64)
        self._group_of = np.array([s.group for s in self.signals], np.int64)
        self._offset_of = np.array([self.offset_s[s.node] for s in self.signals], np.float64)

    def __len__(self) -> int:
        return len(self.signals)

    # ------------------------------------------------------------------ phases
    def _phase_time(self, t: float) -> np.ndarray:
        """Per signal, seconds since the start of its own group's green, in ``[0, cycle)``."""
        tm = self.timing
        half = tm.green_s + tm.yellow_s + tm.all_red_s
        return (t + self._offset_of - self._group_of * half) % tm.cycle_s

    def states(self, t: float) -> np.ndarray:
        """``uint8[S]`` the state of every signal at time ``t`` (seconds since the episode start)."""
        tm = self.timing
        tau = self._phase_time(t)
        out = np.full(len(self.signals), RED, np.uint8)
        out[tau < tm.green_s + tm.yellow_s] = YELLOW
        out[tau < tm.green_s] = GREEN
        return out

    def remaining_s(self, t: float) -> np.ndarray:
        """``float[S]`` seconds until each signal next changes state."""
        tm = self.timing
        tau = self._phase_time(t)
        return np.where(tau < tm.green_s, tm.green_s - tau,
                        np.where(tau < tm.green_s + tm.yellow_s, tm.green_s + tm.yellow_s - tau, tm.cycle_s - tau))

    def lane_states(self, t: float) -> np.ndarray:
        """``int8[n_lanes]``: the light governing each lane (:data:`GREEN`, :data:`YELLOW`,
        :data:`RED`), or :data:`NO_LIGHT`."""
        out = np.full(len(self.lane_signal), NO_LIGHT, np.int8)
        governed = self.lane_signal >= 0
        out[governed] = self.states(t)[self.lane_signal[governed]]
        return out

    def walk(self, t: float) -> np.ndarray:
        """``bool[C]`` per crosswalk: pedestrians may start crossing now (always true at a
        crosswalk without lights)."""
        tm = self.timing
        half = tm.green_s + tm.yellow_s + tm.all_red_s
        tau = (t + self._crosswalk_offset - np.maximum(self.crosswalk_group, 0) * half) % tm.cycle_s
        return ~self._crosswalk_lit | (tau < tm.green_s - self.clear_s)


def clearance_s(length_m: float, timing: SignalTiming) -> float:
    """The flashing don't-walk (seconds) of a crosswalk ``length_m`` long: the crossing time at
    :data:`CLEAR_PACE_MPS` less the yellow, within ``[walk_clear_s, green_s - MIN_WALK_S]``
    (the lower bound wins a conflict)."""
    need = length_m / CLEAR_PACE_MPS - timing.yellow_s
    return float(max(timing.walk_clear_s, min(need, timing.green_s - MIN_WALK_S)))
