"""``python -m ocdrive_agents.pretrain {collect,train}``: see :mod:`ocdrive_agents.pretrain`."""

from ocdrive_agents.pretrain.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
