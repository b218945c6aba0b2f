"""Route commands (issue 15, item 3): the world's planned route, the ``command`` observation, and
every driver following the same plan.

The turns the ego actually takes are read from its trajectory (the road lanes it is on, found
independently of the plan), and every command is checked against them.
"""

import numpy as np
import pytest
from gymnasium import spaces

from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.expert import Expert
from ocdrive_env.spec import COMMAND_DISTANCE_M, COMMANDS, FOLLOW, ROUTE_INFO_LANES
from ocdrive_env.world.route_plan import RoutePlan

SIZE = (48, 80)
HALF_LANE = 1.75


def env_of(scene="urban", **kw):
    return OCDriveEnv(scene=scene, image_size=SIZE, action_mode=kw.pop("action_mode", "continuous"), **kw)


def road_lane(world):
    """The road lane the ego is clearly on (within half a lane width, running its way) and the
    distance from its front to the stop line; found without the plan. ``(-1, -inf)`` in an
    intersection box, ``(-1, nan)`` elsewhere (between lanes)."""
    e = world.ego
    near = world.lanes.nearest(e.xy, e.heading, max_heading_diff=np.radians(60))
    if near is not None and world.lane_info[near[0]].kind == "connector":
        return -1, -np.inf
    if near is None or abs(near[2]) > HALF_LANE:
        return -1, np.nan
    lane, s = int(near[0]), float(near[1])
    to_line = world.lanes.length[lane] - world.lane_info[lane].stop_back_m - s - world.ego_params.length_m / 2
    return lane, to_line


def drive_expert(env, seed, frames, expert_seed=0, passes=None):
    """Drive the expert for ``frames`` (or until the plan has passed ``passes`` intersections);
    per frame the observed command, info and the road lane under the ego."""
    obs, info = env.reset(seed=seed)
    expert = Expert()
    expert.reset(env, seed=expert_seed)
    log = {"command": [], "intersection_m": [], "route": [], "lane": [], "to_line": []}
    for _ in range(frames):
        lane, to_line = road_lane(env.world)
        log["command"].append(int(obs["command"][0]))
        log["intersection_m"].append(info["intersection_m"])
        log["route"].append(info["route"])
        log["lane"].append(lane)
        log["to_line"].append(to_line)
        if passes is not None and env.world.route_plan.passed >= passes:
            break
        obs, _, _, _, info = env.step(expert.act(obs, env))
    return {k: np.array(v) for k, v in log.items()}


def turns_taken(world, lanes):
    """Per frame, the turn of the connector the ego takes at the next intersection it passes
    (from the sequence of road lanes it was on), or None after the last one; and the number of
    intersections passed."""
    approach = np.full(len(lanes), -1)
    last = -1
    for t, ln in enumerate(lanes):
        last = ln if ln >= 0 else last
        approach[t] = last
    out = [None] * len(lanes)
    nxt, passes = None, 0
    for t in range(len(lanes) - 1, -1, -1):
        a = approach[t]
        if t + 1 < len(lanes) and approach[t + 1] != a and approach[t + 1] >= 0 and a >= 0:
            exit_lane = approach[t + 1]
            cons = [c for c in world.lane_info[a].successors if world.lane_info[c].successors[0] == exit_lane]
            assert len(cons) == 1, f"the ego went from lane {a} to {exit_lane} through no single connector"
            nxt = world.lane_info[cons[0]].turn
            passes += 1
        out[t] = nxt
    return out, passes


@pytest.fixture(scope="module")
def urban_run():
    env = env_of(n_vehicles=10, n_pedestrians=5)
    log = drive_expert(env, seed=11, frames=2400, passes=4)
    return env, log


def test_observation_space_and_info_carry_the_route():
    for scene in ("urban", "highway"):
        env = env_of(scene)
        space = env.observation_space["command"]
        assert isinstance(space, spaces.Box) and space.dtype == np.uint8 and space.shape == (1,)
        assert space.low[0] == 0 and space.high[0] == len(COMMANDS) - 1 == 3
        obs, info = env.reset(seed=2)
        assert env.observation_space.contains(obs)
        assert info["route"].shape == (ROUTE_INFO_LANES,) and info["route"].dtype == np.int64
        assert info["route_command"] == int(obs["command"][0]) and info["route_deviations"] == 0
        assert info["command"] == (0.0, 0.0, 0.0)      # the executed command keeps its name


def test_commands_match_the_turns_the_expert_takes(urban_run):
    env, log = urban_run
    turns, passes = turns_taken(env.world, log["lane"])
    checked = {"follow": 0, "turn": 0}
    kinds = set()
    for t, turn in enumerate(turns):
        if turn is None:
            continue
        d = log["to_line"][t]
        if np.isnan(d):
            continue
        if np.isfinite(d):     # on a road lane: the plan measures the same distance
            assert abs(d - log["intersection_m"][t]) < 0.3
        if abs(d - COMMAND_DISTANCE_M) < 0.5:
            continue           # at the threshold a sub-metre projection difference decides
        if d < COMMAND_DISTANCE_M:     # near the stop line, or in the box (not on a road lane)
            assert log["command"][t] == COMMANDS.index(turn), f"frame {t}: {COMMANDS[log['command'][t]]} before {turn}"
            checked["turn"] += 1
            kinds.add(turn)
        else:
            assert log["command"][t] == FOLLOW, f"frame {t}: {d:.1f} m before the stop line"
            checked["follow"] += 1
    assert checked["turn"] > 100 and checked["follow"] > 50, checked
    assert len(kinds) >= 2, kinds
    assert passes >= 3
    assert env.world.route_plan.deviations == 0 and env.world.route_plan.passed == passes


def test_the_route_info_is_the_plan_ahead(urban_run):
    env, log = urban_run
    info = env.world.lane_info
    for t in range(0, len(log["route"]), 7):
        r = log["route"][t]
        real = r[r >= 0]
        assert len(real) == ROUTE_INFO_LANES
        for a, b in zip(real, real[1:]):      # a chain of the lane graph
            assert b in info[a].successors
        assert info[real[0]].kind == "road"


def test_highway_always_follows():
    env = env_of("highway")
    log = drive_expert(env, seed=4, frames=120)
    assert (log["command"] == FOLLOW).all()
    assert np.isinf(log["intersection_m"]).all()
    assert (log["route"][:, 0] >= 0).all() and (log["route"][:, 1:] == -1).all()


def test_expert_pid_labeller_and_take_over_follow_one_plan():
    from ocdrive_agents.drivers import ExpertPID

    env = env_of(action_mode="discrete", expert_labels=True, n_vehicles=10, n_pedestrians=5)
    obs, info = env.reset(seed=8)
    labeller = env.unwrapped._expert
    driver = ExpertPID()
    driver.reset(env, seed=5)           # another seed than the labeller's: the plan decides
    plan = env.world.route_plan
    compared, took_over = 0, False
    for t in range(1800):
        if plan.passed == 1 and not took_over:   # an incident: a fresh expert takes over from here
            driver, took_over = ExpertPID(), True
            driver.reset(env, seed=77)
        action = driver.act(obs, env)
        mine, theirs = driver.expert.route.lanes, labeller.route.lanes
        n = min(len(mine), len(theirs))
        assert n >= 3 and mine[:n] == theirs[:n], f"frame {t}: {mine} vs {theirs}"
        if mine[0] == plan.current:
            ahead = [int(x) for x in plan.ahead() if x >= 0]
            k = min(len(ahead), len(mine))
            assert mine[:k] == ahead[:k]
            compared += 1
        obs, _, _, _, info = env.step(action)
        if plan.passed >= 3:
            break
    assert took_over and compared > 100
    assert plan.passed >= 3 and plan.deviations == 0


def _wrong_exit(world):
    """A road lane the current approach leads to through a connector the plan did not choose."""
    plan, info = world.route_plan, world.lane_info
    chosen = plan.choice(plan.current)
    others = [c for c in info[plan.current].successors if c != chosen]
    return int(info[others[0]].successors[0]) if others else None


def test_leaving_the_plan_replans_from_where_the_car_is():
    env = env_of(n_vehicles=10, n_pedestrians=5)
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        wrong = _wrong_exit(env.world)
        if wrong is not None:
            break
    w = env.world
    plan = w.route_plan
    approach = plan.current
    # the ego ends up on an exit the plan did not lead to (as after a wrong turn)
    xy, h = w.lanes.pose(np.array([wrong]), np.array([4.0]))
    w.ego.x, w.ego.y, w.ego.heading = float(xy[0, 0]), float(xy[0, 1]), float(h[0])
    expert = Expert()
    expert.reset(env, seed=1)
    obs, _, _, _, info = env.step(np.array([0.0, 0.0, 1.0]))
    assert plan.deviations == 1 and plan.current == wrong and info["route_deviations"] == 1
    assert plan.visits[approach] == 1            # its choice was forgotten: a revisit draws afresh
    assert info["route"][0] == wrong and info["route"][1] == plan.choice(wrong)
    for _ in range(1800):                         # the expert drives the new plan from here
        obs, _, _, _, info = env.step(expert.act(obs, env))
        if plan.passed:
            break
    assert plan.passed == 1 and plan.deviations == 1


def test_choices_are_seeded_order_free_and_fresh_on_each_visit():
    env = env_of()
    env.reset(seed=3)
    w = env.world
    lanes = [li.index for li in w.lane_info if li.kind == "road" and len(li.successors) > 1]
    a = RoutePlan(w.lanes, w.lane_info, np.random.default_rng(9), True)
    b = RoutePlan(w.lanes, w.lane_info, np.random.default_rng(9), True)
    c = RoutePlan(w.lanes, w.lane_info, np.random.default_rng(10), True)
    first = [a.choice(ln) for ln in lanes]
    assert [b.choice(ln) for ln in reversed(lanes)][::-1] == first     # who asks first does not matter
    assert [c.choice(ln) for ln in lanes] != first                     # another seed, another route
    assert all(ch in w.lane_info[ln].successors for ln, ch in zip(lanes, first))
    seen = set()
    for _ in range(30):                                                # a choice is forgotten once passed
        seen.add(a.choice(lanes[0]))
        a._forget(lanes[0])
    assert len(seen) >= 2


def test_same_seed_same_commands():
    logs = [drive_expert(env_of(n_vehicles=10, n_pedestrians=5), seed=8, frames=1500, passes=1) for _ in range(2)]
    for key in ("command", "route", "intersection_m"):
        assert np.array_equal(logs[0][key], logs[1][key])
    assert len(set(logs[0]["route"][:, 0])) >= 2       # an intersection was passed


def test_a_dataset_without_commands_still_loads(tmp_path):
    from ocdrive_agents.data.dataset import open_dataset
    from ocdrive_agents.data.manifest import write_manifest
    from ocdrive_agents.data.shards import ShardWriter, shard_name
    from ocdrive_agents.data.episodes import EpisodeSpec, drive_episode
    from ocdrive_agents.training.frames import frame_fields

    ep = drive_episode(EpisodeSpec("OCDrive-Urban-v0", index=0, seed=5, frames=36, image_size=SIZE))
    assert ep.frames["command"].dtype == np.uint8 and set(ep.frames["command"]) <= set(range(len(COMMANDS)))
    old = type(ep)({k: v for k, v in ep.frames.items() if k != "command"}, ep.attrs)
    for name, episode in (("new", ep), ("old", old)):
        d = tmp_path / name
        d.mkdir()
        with ShardWriter(d / shard_name(0), attrs={"env_id": "OCDrive-Urban-v0"}) as w:
            w.write(episode)
        write_manifest(d, {"kind": "collection", "env_id": "OCDrive-Urban-v0", "scene": "urban",
                           "image_size": list(SIZE), "frames_requested": 36, "n_frames": 36, "n_episodes": 1,
                           "n_shards": 1, "complete": True,
                           "shards": [{"file": shard_name(0), "frames": 36, "episodes": 1, "first_episode": 0}]})
    new_ds, old_ds = open_dataset(tmp_path / "new"), open_dataset(tmp_path / "old")
    assert new_ds.has_commands and np.array_equal(new_ds.column("command"), ep.frames["command"])
    assert not old_ds.has_commands and "command" not in old_ds[0]
    fields = frame_fields("gt")
    assert np.array_equal(old_ds.get([0, 35], fields=fields)["image"], new_ds.get([0, 35], fields=fields)["image"])
