"""The offline task's target (the paper's Table I): the expert's future linear and angular speed
over the next 1/3 s, each cut into 30 bins, jointly one of 900 classes.

Bins are uniform: linear speed over ``[0, v_max]`` m/s, angular speed over ``[-w_max, w_max]``
rad/s, with ``v_max`` and ``w_max`` fixed from the *training* data's range (its largest value,
rounded up to 0.5 m/s and 0.05 rad/s; :meth:`SpeedBins.from_data`) and stored with every run, so
the same edges score every model and every data fraction. Values outside the range fall into the
end bins. The class of ``(v, w)`` is ``30 * i_v + i_w``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ocdrive_env.errors import OCDriveError

N_BINS = 30


@dataclass(frozen=True)
class SpeedBins:
    v_max: float
    w_max: float
    n: int = N_BINS

    def __post_init__(self) -> None:
        if not (self.v_max > 0 and self.w_max > 0 and math.isfinite(self.v_max) and math.isfinite(self.w_max)):
            raise OCDriveError(f"speed bins need positive ranges, got v_max={self.v_max!r}, w_max={self.w_max!r}")

    @classmethod
    def from_data(cls, future_speed: np.ndarray, n: int = N_BINS) -> "SpeedBins":
        fs = np.asarray(future_speed, dtype=np.float64).reshape(-1, 2)
        if len(fs) == 0:
            raise OCDriveError("no future-speed targets to fix the bins from")
        v = max(0.5, math.ceil(float(fs[:, 0].max()) / 0.5) * 0.5)
        w = max(0.05, math.ceil(float(np.abs(fs[:, 1]).max()) / 0.05) * 0.05)
        return cls(v, w, n)

    @property
    def n_classes(self) -> int:
        return self.n * self.n

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        return np.linspace(0.0, self.v_max, self.n + 1), np.linspace(-self.w_max, self.w_max, self.n + 1)

    def encode(self, future_speed: np.ndarray) -> np.ndarray:
        """``int64[N]`` classes of ``float[N, 2]`` (linear m/s, angular rad/s)."""
        fs = np.asarray(future_speed, dtype=np.float64).reshape(-1, 2)
        iv = np.clip(np.floor(fs[:, 0] / self.v_max * self.n), 0, self.n - 1).astype(np.int64)
        iw = np.clip(np.floor((fs[:, 1] + self.w_max) / (2 * self.w_max) * self.n), 0, self.n - 1).astype(np.int64)
        return iv * self.n + iw

    def centers(self, classes: np.ndarray) -> np.ndarray:
        """``float[N, 2]``: the bin centres of classes (the inverse of :meth:`encode` up to a bin)."""
        c = np.asarray(classes, dtype=np.int64)
        iv, iw = c // self.n, c % self.n
        return np.stack([(iv + 0.5) * self.v_max / self.n, -self.w_max + (iw + 0.5) * 2 * self.w_max / self.n], -1)

    def to_dict(self) -> dict:
        return {"v_max": self.v_max, "w_max": self.w_max, "n": self.n}
