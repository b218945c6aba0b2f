"""``python -m ocdrive_agents.collect``: collect expert demonstrations into a dataset.

The code lives in :mod:`ocdrive_agents.data.collect`; this module keeps the command (and the old
import path, for one release).
"""

from ocdrive_agents.data.collect import *  # noqa: F401,F403
from ocdrive_agents.data.collect import main

if __name__ == "__main__":
    raise SystemExit(main())
