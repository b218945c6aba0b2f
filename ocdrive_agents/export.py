"""``ocdrive-export``, or ``python -m ocdrive_agents.export``: export demonstrations to a standard
format (``--to minari``).

The command only: the code lives in :mod:`ocdrive_agents.data.export` (importing its names from here
still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.data.export import main

__getattr__ = moved(__name__, "ocdrive_agents.data.export")

if __name__ == "__main__":
    raise SystemExit(main())
