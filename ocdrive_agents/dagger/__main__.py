"""``python -m ocdrive_agents.dagger``."""

from ocdrive_agents.dagger.rounds import main

raise SystemExit(main())
