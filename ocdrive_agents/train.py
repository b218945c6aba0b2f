"""``ocdrive-train``, or ``python -m ocdrive_agents.train``: train a policy by behavioural cloning.

The command only: the code lives in :mod:`ocdrive_agents.training.train` (importing its names from
here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.training.train import main

__getattr__ = moved(__name__, "ocdrive_agents.training.train")

if __name__ == "__main__":
    raise SystemExit(main())
