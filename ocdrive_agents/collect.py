"""``ocdrive-collect``, or ``python -m ocdrive_agents.collect``: collect expert demonstrations into a
dataset.

The command only: the code lives in :mod:`ocdrive_agents.data.collect` (importing its names from
here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.data.collect import main

__getattr__ = moved(__name__, "ocdrive_agents.data.collect")

if __name__ == "__main__":
    raise SystemExit(main())
