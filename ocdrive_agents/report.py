"""``ocdrive-report``, or ``python -m ocdrive_agents.report``: figures and tables from evaluation
directories.

The command only: the code lives in :mod:`ocdrive_agents.evaluation.report` (importing its names
from here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.evaluation.report import main

__getattr__ = moved(__name__, "ocdrive_agents.evaluation.report")

if __name__ == "__main__":
    raise SystemExit(main())
