"""``python -m ocdrive_agents.export_policy``: a trained policy as a TorchScript (or ``torch.export``)
file that runs with torch and torchvision alone, or (``--format onnx``) as an ONNX file that runs
with onnxruntime alone (docs/onnx.md).

The code lives in :mod:`ocdrive_agents.policies.export`; this module is the command.
"""

from ocdrive_agents.policies.export import *  # noqa: F401,F403
from ocdrive_agents.policies.export import main

if __name__ == "__main__":
    raise SystemExit(main())
