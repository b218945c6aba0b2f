"""``python -m ocdrive_agents.report``: figures and tables from evaluation directories.

The code lives in :mod:`ocdrive_agents.evaluation.report`; this module keeps the command (and the old
import path, for one release).
"""

from ocdrive_agents.evaluation.report import *  # noqa: F401,F403
from ocdrive_agents.evaluation.report import main

if __name__ == "__main__":
    raise SystemExit(main())
