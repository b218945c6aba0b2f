"""``python -m ocdrive_agents.rollout``: closed-loop evaluation on held-out locations.

The code lives in :mod:`ocdrive_agents.evaluation.rollout`; this module keeps the command (and the old
import path, for one release).
"""

from ocdrive_agents.evaluation.rollout import *  # noqa: F401,F403
from ocdrive_agents.evaluation.rollout import main

if __name__ == "__main__":
    raise SystemExit(main())
