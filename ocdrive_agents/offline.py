"""``ocdrive-offline``, or ``python -m ocdrive_agents.offline``: the offline perplexity study (paper
Table I).

The command only: the code lives in :mod:`ocdrive_agents.training.offline` (importing its names from
here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.training.offline import main

__getattr__ = moved(__name__, "ocdrive_agents.training.offline")

if __name__ == "__main__":
    raise SystemExit(main())
