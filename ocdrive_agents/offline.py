"""``python -m ocdrive_agents.offline``: the offline perplexity study (paper Table I).

The code lives in :mod:`ocdrive_agents.training.offline`; this module keeps the command (and the old
import path, for one release).
"""

from ocdrive_agents.training.offline import *  # noqa: F401,F403
from ocdrive_agents.training.offline import main

if __name__ == "__main__":
    raise SystemExit(main())
