"""``python -m ocdrive_agents.train``: train a policy by behavioural cloning.

The code lives in :mod:`ocdrive_agents.training.train`; this module keeps the command (and the old
import path, for one release).
"""

from ocdrive_agents.training.train import *  # noqa: F401,F403
from ocdrive_agents.training.train import main

if __name__ == "__main__":
    raise SystemExit(main())
