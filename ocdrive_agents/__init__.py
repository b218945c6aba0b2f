"""OCDrive's agents: demonstrations, the paper's policies, training, closed-loop evaluation, DAgger.

Rooms (``docs/architecture.md`` has a line for every file): :mod:`~ocdrive_agents.data`
(episodes, noise, datasets, ``collect``), :mod:`~ocdrive_agents.policies` (the six models,
checkpoints, the SB3 extractor), :mod:`~ocdrive_agents.training` (``train``, ``offline``),
:mod:`~ocdrive_agents.evaluation` (the protocol, ``rollout``, ``report``),
:mod:`~ocdrive_agents.dagger`; shared by all: :mod:`~ocdrive_agents.drivers` (every driver and
``load_agent``), :mod:`~ocdrive_agents.driving` (the one driving loop),
:mod:`~ocdrive_agents.names`, :mod:`~ocdrive_agents.cli`, :mod:`~ocdrive_agents.files` and
:mod:`~ocdrive_agents.workers`. ``python -m ocdrive_agents.<command>`` runs each command.
"""
