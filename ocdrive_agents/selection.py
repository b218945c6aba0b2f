"""``ocdrive-selection``, or ``python -m ocdrive_agents.selection``: what an object model's selector
selects (the expert's relevant object among its top boxes) and what removing its choice changes.

The command only: the code lives in :mod:`ocdrive_agents.evaluation.selection` (importing its names
from here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.evaluation.selection import main

__getattr__ = moved(__name__, "ocdrive_agents.evaluation.selection")

if __name__ == "__main__":
    raise SystemExit(main())
