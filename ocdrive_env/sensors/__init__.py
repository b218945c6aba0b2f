"""What the ego sees: the front camera, the top-down debug map and the noisy and learned object detectors.

* :mod:`~ocdrive_env.sensors.camera`: :class:`Camera` and :class:`CameraConfig`, a software
  rasteriser (with :mod:`.lighting`, :mod:`.ground`, :mod:`.bodies`, :mod:`.raster` and
  :mod:`.frame` for its pipeline steps; :mod:`.demo` for its demo scene and benchmark).
* :mod:`~ocdrive_env.sensors.topdown`: :class:`TopDownMap`, the map beside the camera in the
  env's debug view.
* :mod:`~ocdrive_env.sensors.detector`: :class:`NoisyDetector` and :class:`DetectorConfig`
  (``boxes="noisy"``); :mod:`.detector_eval` scores detections and benchmarks the detector.
* :mod:`~ocdrive_env.sensors.learned_detector`: the learned detector of ``boxes="detector"`` (a
  small CenterNet that sees only the image; loaded on first use, so torch is imported only then).
"""

from .camera import Camera, CameraConfig
from .detector import DetectorConfig, NoisyDetector
from .topdown import TopDownMap

__all__ = ["Camera", "CameraConfig", "TopDownMap", "NoisyDetector", "DetectorConfig"]
