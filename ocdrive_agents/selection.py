"""``python -m ocdrive_agents.selection``: what an object model's selector selects (the expert's
relevant object among its top boxes) and what removing its choice changes.

The code lives in :mod:`ocdrive_agents.evaluation.selection`; this module is the command.
"""

from ocdrive_agents.evaluation.selection import *  # noqa: F401,F403
from ocdrive_agents.evaluation.selection import main

if __name__ == "__main__":
    raise SystemExit(main())
