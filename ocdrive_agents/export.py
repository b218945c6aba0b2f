"""``python -m ocdrive_agents.export --to minari``: export demonstrations to a standard format.

The code lives in :mod:`ocdrive_agents.data.export`.
"""

from ocdrive_agents.data.export import *  # noqa: F401,F403
from ocdrive_agents.data.export import main

if __name__ == "__main__":
    raise SystemExit(main())
