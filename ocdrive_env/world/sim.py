"""The simulator: one scene, its traffic and pedestrians, and the ego, stepped at the frame rate.

``World`` is what the Gymnasium environments wrap. It knows nothing about cameras or policies:
it takes ``(throttle, steer, brake)`` and reports, per frame, what happened (:class:`FrameEvents`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from ..spec import COLLISION_KINDS, NO_COLLISION, frames_for
from .ego import Ego, EgoParams
from .geometry import boxes_overlap, overlapping_near, points_in_convex, polygon_edges
from .highway import Highway, HighwayLayout, generate_highway
from .infractions import RedLightWatch, ego_held, ego_lane, governing
from .lanes import paths_passing
from .parked import ParkedCars
from .pedestrians import Pedestrians
from .roster import AgentRoster
from .route_plan import RoutePlan
from .scene import AgentArrays, StaticScene, box_corners
from .signals import GREEN, NO_LIGHT, Signals
from .town import Town, TownLayout, generate_town
from .traffic import Traffic, params_for_lights

if TYPE_CHECKING:
    from ..config import WorldConfig
    from ..locations import Location

VEHICLE_COLLISION, PEDESTRIAN_COLLISION, STATIC_COLLISION = COLLISION_KINDS
CROSSING_PEDESTRIAN_R = 1.6
"""Half size (m) a pedestrian on the road counts for in traffic's corridors."""


@lru_cache(maxsize=8)
def cached_town(seed: int, layout: TownLayout) -> Town:
    return generate_town(seed, layout)


@lru_cache(maxsize=4)
def cached_highway(seed: int, layout: HighwayLayout) -> Highway:
    return generate_highway(seed, layout)


@dataclass(frozen=True)
class FrameEvents:
    """What happened to the ego during one frame.

    Attributes:
        collision: ``"none"``, ``"vehicle"``, ``"pedestrian"`` or ``"static"`` (a building or barrier):
            what the ego is in contact with at the end of the frame (most severe first: pedestrian,
            vehicle, static). Contact lasts while the bodies overlap; an incident starts on the first
            frame of contact (``new_collision``).
        new_collision: contact began this frame.
        collided_ids: ids of the road users in contact (static objects have none).
        offroad: the ego's centre is outside the drivable surface.
        progress_m: metres driven along the road this frame (the displacement projected on the
            direction of the lane under the ego; 0 when no lane runs the ego's way).
        x, y, heading, speed: ego pose and speed after the frame.
        red_light: the signal whose red light the ego ran this frame, or -1
            (:class:`~ocdrive_env.world.infractions.RedLightWatch`).
    """

    collision: str
    new_collision: bool
    collided_ids: tuple[int, ...]
    offroad: bool
    progress_m: float
    x: float
    y: float
    heading: float
    speed: float
    red_light: int = -1


def _connector_points(lanes, cons: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The polylines of connectors ``cons`` end to end: ``(cons int64[c], points float[M, 2],
    first point of each int64[c], points of each int64[c])``."""
    counts = np.array([lanes.point_offset[c + 1] - lanes.point_offset[c] for c in cons], np.int64)
    pts = np.concatenate([lanes.polyline(c) for c in cons]) if cons else np.zeros((0, 2))
    return np.array(cons, np.int64), pts, np.cumsum(counts) - counts, counts


_SIXTY_DEG = float(np.radians(60))


class World:
    """A scene with traffic, pedestrians and the ego.

    Args:
        config: population and timing.
        location: where (see :mod:`ocdrive_env.locations`).
    """

    def __init__(self, config: WorldConfig, location: Location) -> None:
        self.config = config
        self.location_spec = location
        self.ego_params = EgoParams()
        self._roster = AgentRoster()
        self.rng = np.random.default_rng(0)
        self.location: Location | None = None
        self.geometry: Town | Highway | None = None

    # ------------------------------------------------------------------ geometry
    @property
    def scene(self) -> StaticScene:
        return self.geometry.scene

    @property
    def network(self):
        """The highway-env ``RoadNetwork`` of the current location."""
        return self.geometry.network

    @property
    def lanes(self):
        return self.geometry.lanes

    @property
    def lane_info(self):
        return self.geometry.lane_info

    @property
    def is_urban(self) -> bool:
        return self.config.scene == "urban"

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; the same seed gives the same episode, bit for bit."""
        self.rng = np.random.default_rng(seed)
        # independent streams for the parts added after the first wave (lights, route, parked
        # cars), so that each draws the same whatever the others do
        root = seed if seed is not None else int(self.rng.integers(2 ** 62))
        self.sub_rngs = {name: np.random.default_rng(np.random.SeedSequence([int(root), k]))
                         for k, name in enumerate(("signals", "route", "parked", "spare"))}
        loc = self.location_spec.resolve(self.rng)
        self.location = loc
        cfg = self.config
        if self.is_urban:
            self.geometry = cached_town(loc.seed, cfg.town)
        else:
            self.geometry = cached_highway(loc.seed, cfg.highway)
        g = self.geometry
        self._drivable = np.array(g.drivable)
        self._drivable_edges = polygon_edges(self._drivable)
        fps = g.scene.building_footprints
        self._static = fps
        self._static_centre = fps.mean(axis=1) if len(fps) else np.zeros((0, 2))
        self._static_radius = np.linalg.norm(fps - self._static_centre[:, None], axis=-1).max(1) if len(fps) else np.zeros(0)
        self.time_s = 0.0
        self.frame = 0
        self.time_of_day_h = cfg.time_of_day_h if cfg.time_of_day_h is not None else float(self.rng.uniform(8.0, 19.0))
        self._next_id = 1
        if self.is_urban:
            self._node_connectors = [[] for _ in g.nodes]
            for li in g.lane_info:
                if li.kind == "connector":
                    self._node_connectors[li.node].append(li.index)
            self._node_paths = [_connector_points(g.lanes, cons) for cons in self._node_connectors]
        self.signals = Signals(g, cfg.traffic_lights, cfg.signal_timing, self.sub_rngs["signals"]) \
            if self.is_urban else None
        self.lane_light = self._lane_lights()
        self.traffic = Traffic(g.lanes, g.lane_info, getattr(g, "conflicts", None), self.rng, cfg.speed_limit,
                               params_for_lights(cfg.signal_timing))
        self.parked = ParkedCars.place(g.parking, cfg.parked_fraction, self.sub_rngs["parked"]) \
            if self.is_urban else ParkedCars.empty()
        self.pedestrians = Pedestrians(*self._ped_graph(), rng=self.rng, midblock_prob=cfg.midblock_crossing_prob,
                                       lit_crosswalks=self.signals.crosswalk_group >= 0) if self.is_urban else None
        self._place_ego()
        self.route_plan = RoutePlan(g.lanes, g.lane_info, self.sub_rngs["route"], self.is_urban)
        self.route_plan.start(self.ego.xy, self.ego.heading)
        self._claim: frozenset[int] = frozenset()
        self._ego_wait_s = 0.0
        self._ego_light_held = False   # standing before a red or yellow stop line (pedestrians walk past)
        self._in_contact: tuple[int, ...] | str = ()
        self._contact_kind = NO_COLLISION
        self._populate(initial=True)
        self._red_watch = RedLightWatch()
        self._red_watch.arm(self)

    def _lane_lights(self) -> np.ndarray:
        """``int8[n_lanes]``: the light governing each lane now, or ``NO_LIGHT``."""
        if self.signals is None:
            return np.full(len(self.lane_info), NO_LIGHT, np.int8)
        return self.signals.lane_states(self.time_s)

    def governing_signal(self) -> int:
        """The signal governing the ego now (that of the road lane under it, before the stop
        line), or -1."""
        if self.signals is None:
            return -1
        return governing(self, ego_lane(self))

    def _ped_graph(self):
        t: Town = self.geometry
        pairs: dict[tuple[int, int], tuple[int, int]] = {}
        by_edge: dict[int, list[tuple[int, int]]] = {}
        for a, b, eid in t.ped_sidewalk_edges:
            by_edge.setdefault(eid, []).append((a, b))
        for sides in by_edge.values():
            if len(sides) == 2:
                (a1, b1), (a2, b2) = sides
                pairs[(a1, b1)], pairs[(b1, a1)] = (a2, b2), (b2, a2)
                pairs[(a2, b2)], pairs[(b2, a2)] = (a1, b1), (b1, a1)
        centres = np.array([cw.quad.mean(0) for cw in t.crosswalks])
        return t.ped_nodes, t.ped_edges, pairs, centres

    def _place_ego(self) -> None:
        g, rng = self.geometry, self.rng
        loc_rng = np.random.default_rng(np.random.SeedSequence([self.location.seed, 0xE60]))
        if self.is_urban:
            # the location's intersection: an interior node chosen by the location seed
            interior = [k for k, (i, j) in enumerate(g.grid_index)
                        if 0 < i < g.layout.nx - 1 and 0 < j < g.layout.ny - 1] or list(range(len(g.nodes)))
            self.start_node = int(interior[loc_rng.integers(len(interior))])
            approach = [li for li in g.lane_info if li.kind == "road" and li.node == self.start_node]
            li = approach[rng.integers(len(approach))]
            s = max(2.0, float(g.lanes.length[li.index] - rng.uniform(20.0, 35.0)))
            speed = 0.0
        else:
            self.start_node = -1
            station = float(loc_rng.uniform(0, g.length_m))
            k = int(rng.integers(g.n_lanes))
            li = g.lane_info[k]   # direction A lanes come first
            s = station
            speed = self.config.speed_limit * 0.8
        xy, h = g.lanes.pose(np.array([li.index]), np.array([s]))
        self.ego = Ego(x=float(xy[0, 0]), y=float(xy[0, 1]), heading=float(h[0]), speed=speed, params=self.ego_params)
        self.start_pose = (self.ego.x, self.ego.y, self.ego.heading)

    def _new_id(self) -> int:
        i = self._next_id
        self._next_id += 1
        return i

    # ------------------------------------------------------------------ population
    def _ego_station(self) -> float:
        g: Highway = self.geometry
        d = (g.centre[:, 0] - self.ego.x) ** 2 + (g.centre[:, 1] - self.ego.y) ** 2
        return float(np.argmin(d))

    def _populate(self, initial: bool = False) -> None:
        """Keep the density: spawn vehicles (and pedestrians) out of the ego's sight up to the
        configured numbers, a few tries per frame (many at the start of an episode)."""
        if self.is_urban:
            self._populate_town(initial)
        else:
            self._populate_highway(initial)

    def _populate_town(self, initial: bool) -> None:
        cfg, rng, tr = self.config, self.rng, self.traffic
        ego = self.ego.xy
        g: Town = self.geometry
        road = tr.road_lanes
        weights = g.lanes.length[road] / g.lanes.length[road].sum()
        tries = 0
        while len(tr) < cfg.n_vehicles and tries < (4 * cfg.n_vehicles if initial else 2):
            tries += 1
            lane = int(rng.choice(road, p=weights))
            L = g.lanes.length[lane]
            if L < 12:
                continue
            s = float(rng.uniform(4.0, L - 8.0))
            xy, _ = g.lanes.pose(np.array([lane]), np.array([s]))
            far = 20.0 if initial else 45.0
            if np.hypot(*(xy[0] - ego)) < far or not tr.free_spot(lane, s):
                continue
            tr.add(self._new_id(), lane, s)
        # once a second, despawn vehicles stuck for long, out of the ego's way
        if not initial and self.frame % max(1, frames_for(1.0, cfg.frame_hz)) == 0 and len(tr):
            stuck = np.nonzero((tr.stopped_for > 40.0) & (np.hypot(*(tr.xy - ego).T) > 40.0))[0]
            if len(stuck):
                tr.remove(stuck)
        peds = self.pedestrians
        tries = 0
        edges = g.ped_sidewalk_edges
        while len(peds) < cfg.n_pedestrians and tries < (4 * cfg.n_pedestrians if initial else 2):
            tries += 1
            a, b, _ = edges[rng.integers(len(edges))]
            if rng.random() < 0.5:
                a, b = b, a
            # a share start a few metres before the crossing at the end of their block: groups
            # gather at the corners
            corner = rng.random() < cfg.corner_pedestrian_share
            frac = float(rng.uniform(0.88, 0.98) if corner else rng.uniform(0.05, 0.95))
            p = g.ped_nodes[a] + frac * (g.ped_nodes[b] - g.ped_nodes[a])
            if np.hypot(*(p - ego)) < (8.0 if initial else 40.0):
                continue
            peds.add(self._new_id(), a, b, frac)

    def _populate_highway(self, initial: bool) -> None:
        """Vehicles far (320 m) from the ego are despawned; new ones appear 150-260 m ahead or
        behind (anywhere within 220 m at the start)."""
        cfg, rng, tr = self.config, self.rng, self.traffic
        g: Highway = self.geometry
        n_c = len(g.centre)
        ego_st = self._ego_station()
        if len(tr):
            st = self._stations()
            rel = (st - ego_st + n_c / 2) % n_c - n_c / 2
            far = np.nonzero(np.abs(rel) * (g.length_m / n_c) > 320.0)[0]
            if len(far):
                tr.remove(far)
        tries = 0
        step_m = g.length_m / n_c
        while len(tr) < cfg.n_vehicles and tries < (6 * cfg.n_vehicles if initial else 2):
            tries += 1
            lane = int(rng.integers(len(g.lane_info)))
            if initial:
                rel_m = float(rng.uniform(-220, 220))
                if abs(rel_m) < 20:
                    continue
            else:
                rel_m = float(rng.choice([-1, 1]) * rng.uniform(150, 260))
            ci = int(round(ego_st + rel_m / step_m)) % n_c
            j = ci if lane < g.n_lanes else n_c - 1 - ci
            s = float(g.lanes.cum[g.lanes.point_offset[lane] + j] - g.lanes.start_s[lane])
            if not tr.free_spot(lane, s, 15.0):
                continue
            tr.add(self._new_id(), lane, s)

    def _stations(self) -> np.ndarray:
        g: Highway = self.geometry
        tr = self.traffic
        i, _ = g.lanes.locate(tr.lane, tr.s)
        j = i - g.lanes.point_offset[tr.lane]
        n_c = len(g.centre)
        return np.where(tr.lane < g.n_lanes, j, n_c - 1 - j).astype(np.float64)

    # ------------------------------------------------------------------ stepping
    def agents(self) -> AgentArrays:
        """Every road user but the ego (vehicles first: traffic, then parked cars; then pedestrians),
        then the traffic light heads in their current state (:func:`.signal_heads.head_agents`)."""
        return self._roster.join(self.traffic, self.parked, self.pedestrians, self.signals, self.time_s)

    def ego_corners(self) -> np.ndarray:
        e, p = self.ego, self.ego_params
        return box_corners(np.array([[e.x, e.y]]), np.array([e.heading]), np.array([p.length_m]), np.array([p.width_m]))[0]

    def step(self, throttle: float, steer: float, brake: float) -> FrameEvents:
        """Advance one frame under a constant ego command (throttle, brake in [0, 1]; steer in
        [-1, 1], positive right)."""
        cfg = self.config
        dt = cfg.dt
        x0, y0 = self.ego.x, self.ego.y
        sub = dt / cfg.physics_substeps
        for _ in range(cfg.physics_substeps):
            self.ego.step(throttle, steer, brake, sub)
        ego_xy = self.ego.xy
        peds = self.pedestrians
        tr = self.traffic
        ego_r = self.ego_params.width_m / 2
        if peds is not None and len(peds):
            crossing = peds.crossing_mask()
            obs_xy = np.vstack([ego_xy[None], peds.xy[crossing]])
            # a crossing pedestrian counts wider than its body, so that a car sees it before it steps
            # in front of the bumper: from the kerb it walks the parking strip first (a car slows
            # for someone stepping off the kerb between parked cars, as drivers do)
            obs_r = np.full(len(obs_xy), CROSSING_PEDESTRIAN_R)
            obs_r[0] = ego_r
            busy = peds.crosswalk_busy(len(self.geometry.crosswalks))
        else:
            obs_xy, obs_r = ego_xy[None], np.array([ego_r])
            busy = np.zeros(len(getattr(self.geometry, "crosswalks", [])), bool)
        e = self.ego
        if self.is_urban:
            self._update_claim(dt)
        tr.step(dt, obs_xy, obs_r, busy, ego_xy if self.is_urban else None,
                ego_claim=self._claim,
                ego_pose=None if self.is_urban else (e.x, e.y, e.heading), lane_light=self.lane_light,
                band_busy=tr.bands.busy(*peds.on_crossings()) if peds is not None else None)
        if peds is not None:
            veh_xy = np.vstack([tr.xy, ego_xy[None]])
            veh_h = np.concatenate([tr.heading, [self.ego.heading]])
            veh_v = np.concatenate([tr.v, [self.ego.speed]])
            p = self.ego_params
            peds.step(dt, veh_xy, veh_h, veh_v, walk=self.signals.walk(self.time_s),
                      veh_held=np.append(tr.held, self._ego_light_held),
                      veh_size=(np.append(tr.length, p.length_m), np.append(tr.width, p.width_m)))
        self.time_s += dt
        self.frame += 1
        self.lane_light = self._lane_lights()
        self.route_plan.update(self.ego.xy, self.ego.heading)
        self._populate()
        red = self._red_watch.crossed(self)
        self._red_watch.arm(self)
        return self._events(x0, y0, red)

    def ego_held(self) -> str:
        """Why the ego may legitimately stand still now (``"red-light"``, ``"queue"``, ...), or
        ``""`` (:func:`~ocdrive_env.world.infractions.ego_held`)."""
        return ego_held(self)

    def ego_claim(self) -> frozenset[int]:
        """Intersection paths the ego holds, as traffic sees it (computed once per frame):

        * the connectors it is driving along;
        * when it approaches a stop line too fast to stop comfortably before it, every connector
          leaving its lane (traffic does not pull out in front of a car that cannot stop);
        * when it has waited at a stop line for ``EGO_TURN_AFTER_S`` seconds, every connector
          leaving its lane for the next ``EGO_TURN_FOR_S`` seconds: it gets its turn, as a car that
          has waited long does (then the claim lapses, so a car that never moves cannot block the
          intersection for good). Time before a red or yellow light does not count, and on a
          green light the turn comes after ``EGO_TURN_AFTER_GREEN_S`` (only oncoming traffic of
          the same green is then held, as a left-turner goes first when the light turns green).

        Traffic treats them as reserved, whoever drives the ego.
        """
        return self._claim

    EGO_TURN_AFTER_S = 5.0
    EGO_TURN_AFTER_GREEN_S = 2.0
    EGO_TURN_FOR_S = 10.0

    def _update_claim(self, dt: float) -> None:
        e, g = self.ego, self.geometry
        d = np.hypot(g.nodes[:, 0] - e.x, g.nodes[:, 1] - e.y)
        node = int(np.argmin(d))
        ext = g.extent[node]
        claim: set[int] = set()
        off = np.abs(e.xy - g.nodes[node])
        if off[0] < ext[0] + 2.5 and off[1] < ext[1] + 2.5 and self._node_connectors[node]:
            # the node's connectors passing within 2.5 m of the ego, running its way there
            cons, pts, starts, counts = self._node_paths[node]
            claim.update(paths_passing(cons, pts, starts, counts, self.lanes.seg_heading, self.lanes.point_offset,
                                       float(e.x), float(e.y), float(e.heading), _SIXTY_DEG).tolist())
        waiting = False
        self._ego_light_held = False
        near = self.lanes.nearest(e.xy, e.heading, max_heading_diff=np.radians(45))
        if near is not None and self.lane_info[near[0]].kind == "road" and abs(near[2]) < 2.5:
            lane, s = near[0], near[1]
            info = self.lane_info[lane]
            to_line = self.lanes.length[lane] - info.stop_back_m - s - self.ego_params.length_m / 2
            leaving = [c for c in info.successors if self.lane_info[c].kind == "connector"]
            if e.speed > 0.5 and to_line < e.speed ** 2 / (2 * 3.0) + 3.0:
                claim.update(leaving)
            # waiting at a red or yellow light is not waiting for a turn
            light_held = self.lane_light[lane] not in (NO_LIGHT, GREEN)
            self._ego_light_held = bool(light_held and e.speed < 0.5 and to_line > 0.0)
            if leaving and e.speed < 0.5 and to_line < 4.0 and not light_held:
                waiting = True
                self._ego_wait_s += dt
                after = self.EGO_TURN_AFTER_GREEN_S if self.lane_light[lane] == GREEN else self.EGO_TURN_AFTER_S
                if self._ego_wait_s > after + self.EGO_TURN_FOR_S:
                    self._ego_wait_s = 0.0
                elif self._ego_wait_s > after:
                    claim.update(leaving)
        if not waiting:
            self._ego_wait_s = 0.0
        self._claim = frozenset(claim)

    def _events(self, x0: float, y0: float, red_light: int = -1) -> FrameEvents:
        e = self.ego
        corners = self.ego_corners()
        kind, ids = self._contacts(corners)
        new = kind != NO_COLLISION and (self._contact_kind == NO_COLLISION or
                                        (kind != STATIC_COLLISION and not set(ids) <= set(self._in_contact)))
        self._contact_kind, self._in_contact = kind, ids
        offroad = not bool(points_in_convex(e.xy[None], self._drivable, self._drivable_edges).any())
        near = self.lanes.nearest(e.xy, e.heading, max_heading_diff=np.radians(60))
        if near is not None:
            h = near[3]
            progress = (e.x - x0) * np.cos(h) + (e.y - y0) * np.sin(h)
        else:
            progress = 0.0
        return FrameEvents(collision=kind, new_collision=bool(new), collided_ids=ids, offroad=offroad,
                           progress_m=float(progress), x=e.x, y=e.y, heading=e.heading, speed=e.speed,
                           red_light=int(red_light))

    def _contacts(self, corners: np.ndarray) -> tuple[str, tuple[int, ...]]:
        e = self.ego
        reach = np.hypot(self.ego_params.length_m, self.ego_params.width_m) / 2
        hits: dict[str, list[int]] = {PEDESTRIAN_COLLISION: [], VEHICLE_COLLISION: []}
        for kind, group in ((VEHICLE_COLLISION, self.traffic), (VEHICLE_COLLISION, self.parked),
                            (PEDESTRIAN_COLLISION, self.pedestrians)):
            if group is None or len(group) == 0:
                continue
            if group is self.parked:
                rows = overlapping_near(corners, e.xy, reach, group.xy, group.radius, group.footprints)
                hits[kind] += group.ids[rows].tolist()
                continue
            d = np.hypot(group.xy[:, 0] - e.x, group.xy[:, 1] - e.y)
            if kind == VEHICLE_COLLISION:
                near = np.nonzero(d < reach + np.hypot(group.length, group.width) / 2)[0]
                if len(near):
                    bc = box_corners(group.xy[near], group.heading[near], group.length[near], group.width[near])
                    hits[kind] += [int(group.ids[i]) for i in near[boxes_overlap(corners, bc)]]
            else:
                near = np.nonzero(d < reach + 0.5)[0]
                if len(near):
                    bc = box_corners(group.xy[near], group.heading[near], np.full(len(near), 0.45), np.full(len(near), 0.55))
                    hits[kind] = [int(group.ids[i]) for i in near[boxes_overlap(corners, bc)]]
        if hits[PEDESTRIAN_COLLISION]:
            return PEDESTRIAN_COLLISION, tuple(hits[PEDESTRIAN_COLLISION] + hits[VEHICLE_COLLISION])
        if hits[VEHICLE_COLLISION]:
            return VEHICLE_COLLISION, tuple(hits[VEHICLE_COLLISION])
        if len(self._static):
            if len(overlapping_near(corners, e.xy, reach, self._static_centre, self._static_radius, self._static)):
                return STATIC_COLLISION, ()
        return NO_COLLISION, ()

    # ------------------------------------------------------------------ recovery
    def nearest_lane(self, xy: np.ndarray | None = None, heading: float | None = None):
        """``(lane, s, lateral, lane_heading)`` of the lane under a point (default: the ego), preferring
        lanes running the ego's way; None far from every lane."""
        xy = self.ego.xy if xy is None else xy
        heading = self.ego.heading if heading is None else heading
        near = self.lanes.nearest(xy, heading, max_heading_diff=np.radians(100))
        if near is None:
            near = self.lanes.nearest(xy)
        if near is None:   # far off the road: search the whole table
            d = np.hypot(self.lanes.points[:, 0] - xy[0], self.lanes.points[:, 1] - xy[1])
            i = int(np.argmin(d))
            lane = int(np.searchsorted(self.lanes.point_offset, i, side="right") - 1)
            s = float(self.lanes.cum[min(i, self.lanes.point_offset[lane + 1] - 2)] - self.lanes.start_s[lane])
            return lane, s, 0.0, float(self.lanes.seg_heading[i])
        return near

    def contact(self) -> str:
        """What the ego touches now: ``"none"``, ``"vehicle"``, ``"pedestrian"`` or ``"static"``."""
        return self._contacts(self.ego_corners())[0]

    def clear_collision(self) -> None:
        """Separate the ego from whatever it touches so that driving can continue.

        Road users in contact are removed (respawned elsewhere later, keeping the density); if the
        ego touches a static object or a parked car (parked cars stay) or is off the road, it is put
        back on the centre of the nearest lane running its way, a few metres back, at rest (no
        parked car reaches into a lane).
        """
        kind, ids = self._contacts(self.ego_corners())
        if ids:
            rows = np.nonzero(np.isin(self.traffic.ids, ids))[0]
            if len(rows):
                self.traffic.remove(rows)
            if self.pedestrians is not None:
                prow = np.nonzero(np.isin(self.pedestrians.ids, ids))[0]
                for r in sorted(prow, reverse=True):
                    self._remove_pedestrian(int(r))
        offroad = not bool(points_in_convex(self.ego.xy[None], self._drivable, self._drivable_edges).any())
        if self._contacts(self.ego_corners())[0] != NO_COLLISION or offroad:   # static or parked
            lane, s, _, _ = self.nearest_lane()
            s = max(0.0, s - 3.0)
            xy, h = self.lanes.pose(np.array([lane]), np.array([s]))
            self.ego.x, self.ego.y, self.ego.heading = float(xy[0, 0]), float(xy[0, 1]), float(h[0])
            self.ego.speed, self.ego.steer_angle = 0.0, 0.0
            self.route_plan.update(self.ego.xy, self.ego.heading)
        self._contact_kind, self._in_contact = NO_COLLISION, ()

    def _remove_pedestrian(self, row: int) -> None:
        p = self.pedestrians
        keep = np.ones(len(p), bool)
        keep[row] = False
        for name in ("ids", "xy", "heading", "speed", "v", "height", "color", "state", "crosswalk", "waited"):
            setattr(p, name, getattr(p, name)[keep])
        for name in ("node", "prev_node", "plan"):
            lst = getattr(p, name)
            del lst[row]

    def traffic_collisions(self) -> int:
        """Pairs of traffic vehicles whose bodies overlap now (should stay 0)."""
        tr = self.traffic
        n = len(tr)
        if n < 2:
            return 0
        bc = box_corners(tr.xy, tr.heading, tr.length * 0.95, tr.width * 0.95)
        count = 0
        for i in range(n - 1):
            d = np.hypot(*(tr.xy[i + 1:] - tr.xy[i]).T)
            near = np.nonzero(d < 6.0)[0] + i + 1
            if len(near):
                count += int(boxes_overlap(bc[i], bc[near]).sum())
        return count
