"""Locations: a scene family plus a generation seed (and, for towns, the start intersection).

* Training locations: seeds ``0 .. 9999`` (``TRAIN_SEEDS``), named ``"train-N"``; ``"train"``
  (the default) draws one per episode from the episode's seed.
* Held-out locations, never used for training: ``urban/test-0`` ... ``urban/test-5`` (six
  intersections in six towns of their own) and ``highway/test-0``, ``highway/test-1``.
* Any other integer seed outside the training range (``location=123456``) is a fresh location.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .errors import OCDriveError
from .spec import SCENES

TRAIN_SEEDS = range(0, 10_000)
TEST_SEED_BASE = {"urban": 1_000_000, "highway": 2_000_000}
N_TEST = {"urban": 6, "highway": 2}


@dataclass(frozen=True)
class Location:
    """A resolved location. ``seed`` is None for "train": drawn per episode."""

    scene: str
    kind: str          # "train", "test" or "fresh"
    seed: int | None
    name: str

    def resolve(self, rng: np.random.Generator) -> "Location":
        if self.seed is not None:
            return self
        seed = int(rng.integers(TRAIN_SEEDS.start, TRAIN_SEEDS.stop))
        return Location(self.scene, "train", seed, f"{self.scene}/train-{seed}")


def held_out_locations(scene: str | None = None) -> list[str]:
    """The held-out location names, e.g. ``["urban/test-0", ..., "highway/test-1"]``."""
    scenes = [scene] if scene else list(SCENES)
    return [f"{s}/test-{k}" for s in scenes for k in range(N_TEST[s])]


def parse_location(scene: str, location: str | int | None) -> Location:
    """Turn a user's ``location=`` into a :class:`Location`; raises :class:`OCDriveError`."""
    accepted = (f"'train', 'train-N' (0 <= N < {TRAIN_SEEDS.stop}), "
                f"'test-K' or '{scene}/test-K' (0 <= K < {N_TEST[scene]}), or an integer seed")
    if location is None or location == "train":
        return Location(scene, "train", None, f"{scene}/train")
    if isinstance(location, (int, np.integer)) and not isinstance(location, bool):
        seed = int(location)
        if seed < 0:
            raise OCDriveError(f"location={location!r} is not valid; a seed must be >= 0. Accepted: {accepted}")
        kind = "train" if seed in TRAIN_SEEDS else "fresh"
        return Location(scene, kind, seed, f"{scene}/train-{seed}" if kind == "train" else f"{scene}/seed-{seed}")
    if isinstance(location, str):
        m = re.fullmatch(r"(?:(urban|highway)/)?test-(\d+)", location)
        if m:
            if m.group(1) and m.group(1) != scene:
                raise OCDriveError(f"location={location!r} belongs to the {m.group(1)} scene, not {scene}. "
                                   f"Accepted: {accepted}")
            k = int(m.group(2))
            if k >= N_TEST[scene]:
                raise OCDriveError(f"location={location!r} does not exist; {scene} has test-0 .. test-{N_TEST[scene] - 1}")
            return Location(scene, "test", TEST_SEED_BASE[scene] + k, f"{scene}/test-{k}")
        m = re.fullmatch(r"(?:(urban|highway)/)?train-(\d+)", location)
        if m and (not m.group(1) or m.group(1) == scene) and int(m.group(2)) in TRAIN_SEEDS:
            return Location(scene, "train", int(m.group(2)), f"{scene}/train-{int(m.group(2))}")
        if re.fullmatch(r"\d+", location):
            return parse_location(scene, int(location))
    raise OCDriveError(f"location={location!r} is not valid; accepted: {accepted}")


def location_arg(name: str) -> str | int:
    """The env's ``location=`` for a location's :attr:`Location.name` (what evaluation records
    and tables hold): ``"urban/test-0"`` -> ``"test-0"``, ``"urban/seed-10011"`` -> ``10011``,
    ``"urban/train-3"`` -> ``"train-3"``; so ``parse_location(scene, location_arg(loc.name))``
    is ``loc`` again."""
    tail = name.split("/", 1)[1]
    if tail.startswith("seed-"):
        return int(tail[5:])
    return tail
