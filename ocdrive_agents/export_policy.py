"""``ocdrive-export-policy``, or ``python -m ocdrive_agents.export_policy``: a trained policy as one
file: TorchScript or ``torch.export`` (torch and torchvision alone) or ONNX (onnxruntime alone;
docs/onnx.md).

The command only: the code lives in :mod:`ocdrive_agents.policies.export` (importing its names from
here still works, with a DeprecationWarning).
"""

from ocdrive_agents.cli import moved
from ocdrive_agents.policies.export import main

__getattr__ = moved(__name__, "ocdrive_agents.policies.export")

if __name__ == "__main__":
    raise SystemExit(main())
