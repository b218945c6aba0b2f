"""Training and scoring the learned detector of ``boxes="detector"``.

The network and its inference live in the env (:mod:`ocdrive_env.sensors.learned_detector`, so
that the env never imports this package); here: the frames it learns from
(:mod:`.frames`), its targets and loss (:mod:`.targets`), the training command
(:mod:`.train`, ``python -m ocdrive_agents.train_detector``) and its evaluation against the
``noisy`` stream on held-out data (:mod:`.evaluate`, ``python -m ocdrive_agents.perception.evaluate``).
"""
