"""One way to call each command: the installed script (``[project.scripts]``) and ``python -m``
call the same ``main``; the command modules are thin (no ``import *``); the policy package does
not import its benchmark."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
#: script -> the module ``python -m`` runs for it
MODULES = {"ocdrive-collect": "ocdrive_agents.collect", "ocdrive-train": "ocdrive_agents.train",
           "ocdrive-rollout": "ocdrive_agents.rollout", "ocdrive-report": "ocdrive_agents.report",
           "ocdrive-offline": "ocdrive_agents.offline", "ocdrive-selection": "ocdrive_agents.selection",
           "ocdrive-dagger": "ocdrive_agents.dagger.cli", "ocdrive-export": "ocdrive_agents.export",
           "ocdrive-export-policy": "ocdrive_agents.export_policy", "ocdrive-paper": "experiments.paper",
           "ocdrive-train-detector": "ocdrive_agents.train_detector", "ocdrive-pretrain": "ocdrive_agents.pretrain.cli"}


def _target(spec: str):
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def test_every_script_is_the_python_m_commands_main():
    assert set(SCRIPTS) == set(MODULES)
    for script, spec in SCRIPTS.items():
        main = _target(spec)
        assert callable(main), script
        assert importlib.import_module(MODULES[script]).main is main, script


@pytest.mark.parametrize("name", ["collect", "train", "rollout", "report", "offline", "selection", "export",
                                  "export_policy"])
def test_command_modules_are_thin_and_keep_the_old_names_with_a_warning(name):
    src = (ROOT / "ocdrive_agents" / f"{name}.py").read_text()
    assert "import *" not in src
    module = importlib.import_module(f"ocdrive_agents.{name}")
    home = importlib.import_module(src.split('moved(__name__, "')[1].split('"')[0])
    assert module.main is home.main
    public = next(n for n in dir(home) if not n.startswith("_") and n != "main" and callable(getattr(home, n)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert getattr(module, public) is getattr(home, public)
    assert any(issubclass(w.category, DeprecationWarning) for w in caught)
    with pytest.raises(AttributeError):
        module.no_such_name


def test_the_worlds_facts_have_one_home_and_their_old_names_warn():
    from ocdrive_agents import names
    from ocdrive_env import spec

    assert not {"BOX_STREAMS", "SCENES", "FRAME_HZ"} & set(vars(names))      # not copied in any more
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert names.BOX_STREAMS is spec.BOX_STREAMS and names.SCENE_ENV_IDS is spec.SCENE_ENV_IDS
    assert [w.category for w in caught] == [DeprecationWarning] * 2
    assert "ocdrive_env.spec" in str(caught[0].message)
    with pytest.raises(AttributeError):
        names.NO_SUCH_NAME


@pytest.mark.parametrize("module, name, home", [
    ("ocdrive_agents.data.dataset", "ShardWriter", "ocdrive_agents.data.shards"),
    ("ocdrive_agents.data.dataset", "write_manifest", "ocdrive_agents.data.manifest"),
    ("ocdrive_agents.evaluation.rollout", "SHIPPED", "ocdrive_agents.drivers"),
    ("ocdrive_agents.dagger.rounds", "plan_round", "ocdrive_agents.dagger.collection")])
def test_names_once_re_exported_resolve_from_their_home_with_a_warning(module, name, home):
    old = importlib.import_module(module)
    assert name not in vars(old)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert getattr(old, name) is getattr(importlib.import_module(home), name)
    assert [w.category for w in caught] == [DeprecationWarning] and home in str(caught[0].message)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        old.no_such_name


def test_the_policy_package_does_not_import_its_benchmark():
    code = ("import sys, ocdrive_agents.policies as p; assert 'ocdrive_agents.policies.bench' not in sys.modules; "
            "p.benchmark; assert 'ocdrive_agents.policies.bench' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)


def test_the_scripts_run(tmp_path):
    """The installed script (where this environment has it) answers --help like the module."""
    exe = Path(sys.executable).parent / "ocdrive-export-policy"
    if not exe.exists():
        pytest.skip("the package is not installed with its scripts here (pip install -e .)")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "--model" in out.stdout and "--checkpoint" in out.stdout
