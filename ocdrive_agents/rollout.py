"""``ocdrive-rollout``, or ``python -m ocdrive_agents.rollout``: closed-loop evaluation on held-out
locations.

The command only: the code lives in :mod:`ocdrive_agents.evaluation.rollout` (importing its names
from here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.evaluation.rollout import main

__getattr__ = moved(__name__, "ocdrive_agents.evaluation.rollout")

if __name__ == "__main__":
    raise SystemExit(main())
