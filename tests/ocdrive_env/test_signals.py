"""Traffic lights (ocdrive_env.world.signals): phases, seeded offsets, and who obeys them
(traffic, pedestrians, the expert)."""

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.expert import Expert
from ocdrive_env.locations import parse_location
from ocdrive_env.spec import frames_for
from ocdrive_env.world.pedestrians import CROSS, WAIT
from ocdrive_env.world.signals import (CLEAR_PACE_MPS, GREEN, MIN_WALK_S, NO_LIGHT, RED, YELLOW, SignalTiming, Signals,
                                       held_by_light)
from ocdrive_env.world.sim import World, cached_town

TIMING = SignalTiming()


def _world(location, seed, **kw):
    w = World(WorldConfig(scene="urban", **kw), parse_location("urban", location))
    w.reset(seed)
    return w


def _town_with_lights(first=0):
    for seed in range(first, first + 20):
        w = _world(seed, seed)
        if w.signals is not None and len(w.signals.nodes) >= 2:
            return w
    raise AssertionError("no town with two signalised nodes among 20 seeds")


# --------------------------------------------------------------------------- phases
def test_phase_sequence_durations_and_all_red():
    w = _town_with_lights()
    sig = w.signals
    dt = 0.05
    ts = np.arange(0.0, 2 * TIMING.cycle_s, dt)
    states = np.array([sig.states(t) for t in ts])          # [T, S]
    group = np.array([s.group for s in sig.signals])
    node = np.array([s.node for s in sig.signals])
    for c in sig.nodes:
        for g in (0, 1):
            mine = states[:, (node == c) & (group == g)]
            # every approach of a group shows the same light
            assert (mine == mine[:, :1]).all()
        ew = states[:, (node == c) & (group == 0)][:, 0]
        ns = states[:, (node == c) & (group == 1)]
        if ns.shape[1] == 0:
            continue
        ns = ns[:, 0]
        # at no time are both groups of a node not red; both red (all-red) twice a cycle
        assert not ((ew != RED) & (ns != RED)).any()
        both_red = (ew == RED) & (ns == RED)
        assert both_red.sum() * dt == pytest.approx(2 * 2 * TIMING.all_red_s, abs=4 * dt)
    for k in range(len(sig)):
        run = states[:, k]
        # green -> yellow -> red -> green, never another order
        change = np.nonzero(np.diff(run.astype(int)))[0]
        for i in change:
            assert (run[i], run[i + 1]) in ((GREEN, YELLOW), (YELLOW, RED), (RED, GREEN))
        for state, dur in ((GREEN, TIMING.green_s), (YELLOW, TIMING.yellow_s),
                           (RED, TIMING.cycle_s - TIMING.green_s - TIMING.yellow_s)):
            assert (run == state).sum() * dt == pytest.approx(2 * dur, abs=4 * dt)
    # remaining_s counts down to the next change
    t = 3.3
    rem = sig.remaining_s(t)
    assert (rem > 0).all() and (rem <= TIMING.cycle_s).all()
    assert (sig.states(t + rem - 0.01) == sig.states(t)).all()
    assert (sig.states(t + rem + 0.01) != sig.states(t)).all()


def test_offsets_are_seeded_deterministic_and_differ():
    a, b, c = _town_with_lights(), None, None
    loc = a.location.seed
    b, c = _world(loc, 0), _world(loc, 1)
    b2 = _world(loc, 0)
    assert b.signals.offset_s == b2.signals.offset_s
    assert b.signals.offset_s != c.signals.offset_s          # another episode, other offsets
    offs = list(b.signals.offset_s.values())
    assert len(set(offs)) == len(offs)                       # nodes are not in step
    assert all(0.0 <= o < TIMING.cycle_s for o in offs)


def test_walk_phase_follows_the_crosswalks_group():
    w = _town_with_lights()
    sig = w.signals
    lit = np.nonzero(sig.crosswalk_group >= 0)[0]
    assert len(lit)
    for t in np.arange(0.0, TIMING.cycle_s, 0.25):
        walk = sig.walk(t)
        assert walk[sig.crosswalk_group < 0].all()
        st = sig.states(t)
        rem = sig.remaining_s(t)
        for ci in lit:
            cw = w.geometry.crosswalks[ci]
            g = sig.crosswalk_group[ci]
            k = [s.index for s in sig.signals if s.node == cw.node and s.group == g][0]
            assert walk[ci] == (st[k] == GREEN and rem[k] > sig.clear_s[ci])
    # the flashing don't-walk lasts the crossing at the slowest pace (less the yellow), bounded
    ends = np.array([cw.ends for cw in w.geometry.crosswalks])
    need = np.hypot(*(ends[:, 1] - ends[:, 0]).T) / CLEAR_PACE_MPS - TIMING.yellow_s
    assert np.allclose(sig.clear_s, np.clip(need, TIMING.walk_clear_s, TIMING.green_s - MIN_WALK_S))
    assert (sig.clear_s > TIMING.walk_clear_s).any()


def test_held_by_light_rule():
    light = np.array([RED, RED, YELLOW, YELLOW, GREEN, NO_LIGHT])
    v = np.array([5.0, 5.0, 5.0, 5.0, 5.0, 5.0])
    to_line = np.array([10.0, -1.0, 10.0, 3.0, 10.0, 10.0])    # 5 m/s stops in 4.2 m at 3 m/s^2
    assert held_by_light(light, v, to_line, 3.0).tolist() == [True, False, True, False, False, False]


def test_no_lights_mode_gives_priority_rules_only():
    w = _world(3, 3, traffic_lights="none")
    assert len(w.signals) == 0
    assert (w.lane_light == NO_LIGHT).all()
    assert w.signals.walk(5.0).all()
    assert not w.pedestrians.lit.any()
    for _ in range(24):
        w.step(0, 0, 1)
    assert not w.traffic.held.any()
    lit = _world(3, 3)
    assert (lit.lane_light != NO_LIGHT).any()


# --------------------------------------------------------------------------- traffic and pedestrians
def test_traffic_and_pedestrians_obey_the_lights():
    w = _town_with_lights()
    w.ego.x, w.ego.y = 1e4, 1e4          # traffic only
    lit_cw = w.signals.crosswalk_group >= 0
    entries = {GREEN: 0, YELLOW: 0, RED: 0}
    held_seen = 0
    lit_starts = lit_waits = 0
    for _ in range(frames_for(60.0)):
        tr, peds = w.traffic, w.pedestrians
        light = w.lane_light.copy()
        walk = w.signals.walk(w.time_s)
        before = dict(zip(tr.ids.tolist(), tr.reserved))
        pre = {int(i): (int(ln), float(v), float(d), float(g))
               for i, ln, v, d, g in zip(tr.ids, tr.lane, tr.v, tr.to_stop_line(), tr.waited_green)}
        was_waiting = {int(i): int(c) for i, s, c in zip(peds.ids, peds.state, peds.crosswalk) if s == WAIT}
        w.step(0, 0, 1)
        assert w.traffic_collisions() == 0
        held_seen += int(w.traffic.held.sum())
        for i, r in zip(w.traffic.ids.tolist(), w.traffic.reserved):
            if r >= 0 and before.get(i, -2) == -1 and i in pre:
                ln, v, d, waited_green = pre[i]
                if light[ln] == NO_LIGHT:
                    continue
                entries[int(light[ln])] += 1
                if waited_green >= tr.p.clear_after_s:     # waited through the green: its turn now
                    continue
                assert light[ln] != RED, "a vehicle reserved its path on red"
                if light[ln] == YELLOW:
                    assert v * v / (2 * tr.p.decel_comfort) >= d, "entered on a yellow it could stop for"
        for i, s, c in zip(peds.ids, peds.state, peds.crosswalk):
            cw = was_waiting.get(int(i))
            if cw is not None and lit_cw[cw]:
                if s == CROSS:
                    lit_starts += 1
                    assert walk[cw], "a pedestrian started crossing against the light"
                else:
                    lit_waits += 1
    assert entries[GREEN] >= 5
    assert held_seen > 0
    assert lit_starts >= 3 and lit_waits > 0


# --------------------------------------------------------------------------- the expert
def _first_red_start():
    """A town and episode where the ego starts governed by a red light."""
    for seed in range(30):
        w = _world(seed, seed)
        sig = w.governing_signal()
        if sig >= 0 and w.signals.states(0.0)[sig] == RED and w.signals.remaining_s(0.0)[sig] > 6.0:
            return w, seed, sig
    raise AssertionError("no episode starting at a red light among 30 seeds")


def test_expert_stops_at_red_and_goes_at_green():
    w, seed, sig = _first_red_start()
    e = Expert()
    e.reset(w, seed)
    stopped_at_red = False
    for _ in range(frames_for(60.0)):
        state = w.signals.states(w.time_s)[sig]
        governed = w.governing_signal() == sig
        ev = w.step(*e.act(None, w))
        assert ev.red_light < 0, "the expert ran a red light"
        assert not ev.new_collision
        if governed and state == RED and w.ego.speed < 0.05:
            assert e.last.reason == "red-light"
            near = w.lanes.nearest(w.ego.xy, w.ego.heading, max_heading_diff=np.radians(45))
            lane, s = int(near[0]), float(near[1])
            to_line = w.lanes.length[lane] - w.lane_info[lane].stop_back_m - s - w.ego_params.length_m / 2
            stopped_at_red = stopped_at_red or 0.0 < to_line < 3.0
        if stopped_at_red and w.governing_signal() != sig:
            assert w.signals.states(w.time_s)[sig] != RED
            break
    else:
        raise AssertionError(f"the expert did not stop at the red light and then go (stopped: {stopped_at_red})")


@pytest.mark.parametrize("seed", [21, 22, 23])
def test_expert_runs_no_red_light_and_keeps_moving(seed):
    w = _world(seed, seed)
    e = Expert()
    e.reset(w, seed)
    dist, still, longest = 0.0, 0.0, 0.0
    for _ in range(frames_for(60.0)):
        ev = w.step(*e.act(None, w))
        assert ev.red_light < 0, "the expert ran a red light"
        assert not ev.new_collision, f"the expert collided ({ev.collision})"
        assert w.traffic_collisions() == 0
        dist += max(ev.progress_m, 0.0)
        still = still + w.config.dt if w.ego.speed < 0.3 else 0.0
        longest = max(longest, still)
    assert dist > 60.0, f"only {dist:.0f} m in 60 s"
    assert longest < 2 * TIMING.cycle_s, f"stood still {longest:.0f} s"


def test_same_seed_same_lights_traffic_and_pedestrians():
    def run():
        w = _town_with_lights()
        e = Expert()
        e.reset(w, 1)
        out = []
        for _ in range(frames_for(20.0)):
            w.step(*e.act(None, w))
            out.append(np.concatenate([w.ego.xy, w.traffic.xy.ravel(), w.pedestrians.xy.ravel(),
                                       w.lane_light.astype(float)]))
        return out

    a, b = run(), run()
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_signals_class_without_lights_is_empty():
    w = _world(3, 3)
    town = cached_town(w.location.seed, w.config.town)
    s = Signals(town, "none", TIMING, np.random.default_rng(0))
    assert len(s) == 0 and (s.lane_signal < 0).all() and len(s.states(1.0)) == 0
    s_all = Signals(town, "all", TIMING, np.random.default_rng(0))
    assert set(w.signals.nodes) <= set(s_all.nodes)


# --------------------------------------------------------------------------- the turn on the yellow
def _left_turn_at_a_light():
    """A world, a signalised road lane with a left-turn connector, and that connector."""
    for seed in range(20):
        w = _world(seed, seed)
        if w.signals is None:
            continue
        for sig in w.signals.signals:
            for lane in sig.lanes:
                left = [c for c in w.lane_info[lane].successors if w.lane_info[c].turn == "left"]
                if left:
                    return w, lane, left[0]
    raise AssertionError("no signalised lane with a left turn among 20 seeds")


def _turner_at_the_line(w, lane, left):
    """Traffic reduced to one vehicle standing 0.5 m before the stop line of ``lane``, turning left."""
    tr, info = w.traffic, w.lane_info
    tr.remove(np.arange(len(tr)))
    tr.add(10_000, lane, 1.0, v=0.0)
    tr.routes[0] = [left] + list(info[left].successors[:1])
    tr.s[0] = w.lanes.length[lane] - info[lane].stop_back_m - tr.length[0] / 2 - 0.5
    tr._update_pose()
    return tr


def _traffic_tick(w, lane, light, claim=()):
    lane_light = np.full(len(w.lane_info), NO_LIGHT, np.int8)
    lane_light[lane] = light
    w.traffic.step(w.config.dt, np.zeros((0, 2)), np.zeros(0), np.zeros(len(w.geometry.crosswalks), bool),
                   np.array([1e4, 1e4]), ego_claim=frozenset(claim), lane_light=lane_light)


def test_traffic_left_turner_waiting_on_green_takes_its_turn_on_the_yellow():
    """Regression (town 10004): a left-turner stood at its line through every green (the oncoming
    traffic kept a conflicting path taken, its last car through the yellow) and was held by every
    yellow and red, so the queue behind it (the expert) never moved. Now it takes its turn on the
    yellow or the all-red; one that only arrived on the yellow stops, and the window closes."""
    w, lane, left = _left_turn_at_a_light()
    conflict = sorted(w.geometry.conflicts[left])[0]
    tr = _turner_at_the_line(w, lane, left)
    assert tr.p.clear_window_s == TIMING.yellow_s + TIMING.all_red_s
    for _ in range(frames_for(3.0)):
        _traffic_tick(w, lane, GREEN, claim={conflict})       # the oncoming path stays taken
    assert tr.reserved[0] == -1 and tr.v[0] < 0.1 and tr.waited_green[0] >= tr.p.clear_after_s
    for _ in range(frames_for(TIMING.yellow_s)):
        _traffic_tick(w, lane, YELLOW, claim={conflict})      # ... through the yellow
    assert tr.reserved[0] == -1 and not tr.held[0]
    for _ in range(frames_for(0.5)):
        _traffic_tick(w, lane, RED)                            # the all-red: the box is clear
    assert tr.reserved[0] == left and not tr.held[0]
    tr = _turner_at_the_line(w, lane, left)                    # arrived on the yellow: held
    for _ in range(frames_for(2.0)):
        _traffic_tick(w, lane, YELLOW)
    assert tr.reserved[0] == -1 and tr.held[0]
    tr = _turner_at_the_line(w, lane, left)                    # waited on green, the window passed: held
    for _ in range(frames_for(2.0)):
        _traffic_tick(w, lane, GREEN, claim={conflict})
    for _ in range(frames_for(tr.p.clear_window_s + 0.5)):
        _traffic_tick(w, lane, RED, claim={conflict})
    _traffic_tick(w, lane, RED)
    assert tr.reserved[0] == -1 and tr.held[0] and tr.waited_green[0] == 0.0


def test_expert_waiting_on_green_may_turn_on_the_yellow_never_on_red():
    """Regression (town 10018): the expert waited at its line for a left turn through the green
    (a right-turner from the other side held the shared exit while pedestrians crossed) and
    gave up its turn at every yellow, until the hard stuck limit. Now a wait at the line on green
    lets it go on the yellow; a red still holds it, and so does a yellow it did not wait through."""
    from ocdrive_env.expert.right_of_way import RightOfWay

    w, lane, _ = _left_turn_at_a_light()
    dt = w.config.dt
    rw = RightOfWay(Expert().cfg)
    w.lane_light[lane] = YELLOW
    assert rw.light_hold(w, lane, 0.0, 0.5, False) == "yellow-light"
    w.lane_light[lane] = GREEN
    for _ in range(frames_for(2.0)):
        rw._count_green_wait(w, lane, 0.0, 0.5, dt)
    w.lane_light[lane] = YELLOW
    rw._count_green_wait(w, lane, 0.0, 0.5, dt)
    assert rw.light_hold(w, lane, 0.0, 0.5, False) == ""
    w.lane_light[lane] = RED
    rw._count_green_wait(w, lane, 0.0, 0.5, dt)
    assert rw.light_hold(w, lane, 0.0, 0.5, False) == "red-light"
    w.lane_light[lane] = YELLOW                                 # the next yellow: it waited on red, not green
    assert rw.light_hold(w, lane, 0.0, 0.5, False) == "yellow-light"
