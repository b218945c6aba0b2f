"""How legible traffic lights are in the camera: the lit lamp's pixels over a whole approach.

The measurement (issue 15): for every signalised approach of a town and every lane of it, the
ego stands on the lane centre, facing along the lane, with its front bumper ``d`` metres before
the stop line, for ``d = 0, 1, ..., 30``; the camera renders the traffic light heads alone (no
traffic: the measurement is of the geometry, not of what happens to stand in front), each
light state in turn. At each position the *lamp block* is the side, in pixels, of the largest
square of pixels that the lit lamp of one head of the signal governing the ego covers in the
camera's :attr:`~ocdrive_env.sensors.frame.CameraFrame.lit_lamp` buffer (the best of the
signal's heads). Legible means a block of at least 2 (2 x 2 pixels) at every position.

``python -m ocdrive_env.sensors.legibility`` prints, per distance band, the smallest block over
every approach of a few towns (:data:`TOWNS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.world.scene import AgentArrays
from ocdrive_env.world.signal_heads import head_table
from ocdrive_env.world.signals import LIGHT_NAMES
from ocdrive_env.world.sim import World

from .camera import Camera, CameraConfig

__all__ = ["TOWNS", "APPROACH_M", "lamp_block_px", "Approach", "sweep_town", "legibility_table"]

TOWNS: tuple[tuple[str | int, str], ...] = (
    ("train-0", "major"), ("train-1", "major"), ("train-2", "major"), ("test-0", "major"),
    ("test-1", "major"), ("test-2", "major"), (123456, "all"), (777001, "all"))
"""The towns of the measurement: (location, ``WorldConfig.traffic_lights``)."""
APPROACH_M = 30
"""The approach measured: the front bumper from this many metres before the stop line to it."""
BANDS_M: tuple[tuple[int, int], ...] = ((0, 0), (1, 5), (6, 10), (11, 20), (21, 30))
"""Distance bands of :func:`legibility_table` (inclusive, metres before the stop line)."""


def lamp_block_px(mask: np.ndarray) -> int:
    """Side of the largest all-true square in ``bool[H, W]`` ``mask`` (0 when empty)."""
    rows = np.nonzero(mask.any(1))[0]
    if not len(rows):
        return 0
    cols = np.nonzero(mask.any(0))[0]
    m = mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    best = 0
    run = np.zeros(m.shape[1] + 1, np.int64)
    for row in m:                     # largest square ending at each pixel (dynamic programming)
        cur = np.zeros_like(run)
        for j in np.nonzero(row)[0]:
            cur[j + 1] = 1 + min(run[j], run[j + 1], cur[j])
        best = max(best, int(cur.max()))
        run = cur
    return best


@dataclass
class Approach:
    """The measurement along one lane of one signalised approach.

    Attributes:
        location, signal, lane: where. block: ``int[n_states, APPROACH_M + 1]`` lamp block
            per light state (:data:`~ocdrive_env.world.signals.LIGHT_NAMES` order) and distance
            (metres before the stop line).
    """

    location: str
    signal: int
    lane: int
    block: np.ndarray


def _ego_pose(world: World, lane: int, d: float) -> tuple[float, float, float] | None:
    """Pose on ``lane``'s centre with the front bumper ``d`` m before its stop line (None if the
    lane is shorter)."""
    s = world.lanes.length[lane] - world.lane_info[lane].stop_back_m - d - world.ego_params.length_m / 2
    if s < 0:
        return None
    xy, h = world.lanes.pose(np.array([lane]), np.array([s]))
    return float(xy[0, 0]), float(xy[0, 1]), float(h[0])


def sweep_town(location: str | int, lights: str = "major", config: CameraConfig = CameraConfig(),
               seed: int = 0) -> list[Approach]:
    """The lamp blocks of every lane of every signalised approach of ``location``."""
    world = World(WorldConfig(scene="urban", traffic_lights=lights), parse_location("urban", location))
    world.reset(seed=seed)
    cam = Camera(world.scene, config)
    tab = head_table(world.signals)
    heads = tab.agents
    out = []
    for sig in world.signals.signals:
        mine = heads.ids[tab.signal == sig.index]
        for lane in sig.lanes:
            block = np.zeros((len(LIGHT_NAMES), APPROACH_M + 1), np.int64)
            for state in range(len(LIGHT_NAMES)):
                lit = AgentArrays(**{**heads.__dict__, "light": np.full(len(heads), state, np.int8)})
                for d in range(APPROACH_M + 1):
                    pose = _ego_pose(world, lane, float(d))
                    if pose is None:
                        block[state, d] = -1
                        continue
                    fr = cam.render(*pose, lit, 12.0)
                    block[state, d] = max(lamp_block_px(fr.lit_lamp == i) for i in mine)
            out.append(Approach(location=world.location.name, signal=sig.index, lane=lane, block=block))
    return out


def legibility_table(approaches: list[Approach]) -> list[dict]:
    """Per distance band (:data:`BANDS_M`): the smallest and the median lamp block over every
    approach, light state and distance of the band, and the share of positions under 2 px."""
    rows = []
    blocks = np.stack([a.block for a in approaches])            # [A, states, d]
    for lo, hi in BANDS_M:
        b = blocks[:, :, lo:hi + 1]
        b = b[b >= 0]
        rows.append({"band_m": (lo, hi), "min_px": int(b.min()), "median_px": float(np.median(b)),
                     "under_2px": float(np.mean(b < 2)), "positions": int(b.size)})
    return rows


def main() -> None:
    approaches = []
    for loc, lights in TOWNS:
        approaches += sweep_town(loc, lights)
    print(f"{len(approaches)} approach lanes in {len(TOWNS)} towns, {APPROACH_M + 1} positions, "
          f"{len(LIGHT_NAMES)} states each")
    print(f"{'metres before the stop line':<28} {'min block px':>12} {'median':>7} {'< 2 px':>7}")
    for r in legibility_table(approaches):
        lo, hi = r["band_m"]
        print(f"{f'{lo}-{hi}':<28} {r['min_px']:>12d} {r['median_px']:>7.1f} {r['under_2px']:>7.1%}")
    per_d = np.stack([np.where(a.block >= 0, a.block, 99).min(0) for a in approaches]).min(0)
    print("smallest block per metre before the line (0 .. {}): {}".format(APPROACH_M, per_d.tolist()))
    worst = min(approaches, key=lambda a: a.block[a.block >= 0].min())
    print(f"worst: {worst.location} signal {worst.signal} lane {worst.lane}: "
          f"{worst.block.min(0).tolist()}")


if __name__ == "__main__":
    main()
