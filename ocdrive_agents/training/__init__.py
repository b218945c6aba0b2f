"""Training the policies: behavioural cloning (:mod:`~ocdrive_agents.training.train`, the loop and
``python -m ocdrive_agents.train``) with its parts :mod:`~ocdrive_agents.training.config`,
:mod:`~ocdrive_agents.training.frames`, :mod:`~ocdrive_agents.training.validation`,
:mod:`~ocdrive_agents.training.distributed` (torchrun; its benchmark is ``experiments/bench_ddp.py``),
:mod:`~ocdrive_agents.training.resume`,
:mod:`~ocdrive_agents.training.log` and :mod:`~ocdrive_agents.training.rundir`; the offline future-speed study of the paper's Table I
(:mod:`~ocdrive_agents.training.offline`, its target :mod:`~ocdrive_agents.training.speedbins`)."""
