"""``ocdrive-train-detector``, or ``python -m ocdrive_agents.train_detector``: train the learned
detector of ``boxes="detector"`` on collected datasets.

The command only: the code lives in :mod:`ocdrive_agents.perception.train`.
"""

from ocdrive_agents.perception.train import main

if __name__ == "__main__":
    raise SystemExit(main())
