"""DAgger (Ross et al. 2011): rounds of mixture rollouts labelled by the expert, aggregation and
retraining. ``python -m ocdrive_agents.dagger`` runs it.

The rooms: :mod:`~ocdrive_agents.dagger.schedule` (beta), :mod:`~ocdrive_agents.dagger.config`
(the settings), :mod:`~ocdrive_agents.dagger.mixture` (one episode),
:mod:`~ocdrive_agents.dagger.collection` (one round's episodes in worker processes),
:mod:`~ocdrive_agents.dagger.aggregate` (the aggregate dataset), :mod:`~ocdrive_agents.dagger.report`
(rows, table, figure), :mod:`~ocdrive_agents.dagger.rounds` (the round loop, the run directory)
and :mod:`~ocdrive_agents.dagger.cli` (the command).
"""

from ocdrive_agents.dagger.cli import build_parser, main
from ocdrive_agents.dagger.collection import episode_seed, plan_round
from ocdrive_agents.dagger.config import DaggerConfig
from ocdrive_agents.dagger.mixture import (DAGGER_FIELDS, DaggerError, MixtureSpec, after_collision,
                                           drive_mixture_episode, make_mixture_env)
from ocdrive_agents.dagger.report import plot, write_table
from ocdrive_agents.dagger.rounds import run_dagger
from ocdrive_agents.dagger.schedule import BETA_KINDS, ExponentialBeta, LinearBeta, beta_schedule, make_schedule

__all__ = ["DaggerConfig", "DaggerError", "MixtureSpec", "DAGGER_FIELDS", "BETA_KINDS", "LinearBeta", "ExponentialBeta",
           "beta_schedule", "make_schedule", "drive_mixture_episode", "make_mixture_env", "after_collision",
           "episode_seed", "plan_round", "run_dagger", "write_table", "plot", "build_parser", "main"]
