"""Pretraining the policies' image backbone in the world, on the renderer's per-pixel labels.

* :mod:`~ocdrive_agents.pretrain.data`: ``collect``, labelled frames driven by the expert;
* :mod:`~ocdrive_agents.pretrain.train`: ``train``, the backbone with a segmentation head,
  resumable, and ``export`` of the backbone's weights into the package
  (:mod:`ocdrive_agents.policies.pretrained`, which every model starts from with
  ``--backbone-init pretrained``).

The command: ``python -m ocdrive_agents.pretrain {collect,train}`` (:mod:`.__main__`); the doc page
``docs/pretraining.md``.
"""
