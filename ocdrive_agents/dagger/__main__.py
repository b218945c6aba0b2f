"""``python -m ocdrive_agents.dagger``."""

from ocdrive_agents.dagger.cli import main

raise SystemExit(main())
