"""DAgger (Ross et al. 2011): rounds of mixture rollouts labelled by the expert, aggregation and
retraining. ``python -m ocdrive_agents.dagger`` runs it."""

from ocdrive_agents.dagger.rounds import *  # noqa: F401,F403
