"""A missing optional library gives an ImportError naming the extra; the package imports lazily."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

ADAPTERS = [  # (adapter module, extra, library, class)
    ("sb3", "sb3", "stable_baselines3", "Sb3VecEnv"),
    ("rsl_rl", "rsl_rl", "rsl_rl", "RslRlVecEnv"),
    ("torchrl", "torchrl", "torchrl", "TorchRLEnv"),
    ("pettingzoo_sb3", "sb3", "stable_baselines3", "PettingZooSb3VecEnv"),
]


def _hide(monkeypatch: pytest.MonkeyPatch, library: str) -> None:
    """Make ``import library`` fail and forget the adapter modules, restored after the test."""
    for name in list(sys.modules):
        if name == library or name.startswith(library + "."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, library, None)  # `import library` now raises ImportError
    for module, *_ in ADAPTERS:
        monkeypatch.delitem(sys.modules, f"diffaero_envs.wrappers.{module}", raising=False)


@pytest.mark.parametrize(("module", "extra", "library", "name"), ADAPTERS)
def test_missing_library_names_the_extra(monkeypatch, module, extra, library, name):
    _hide(monkeypatch, library)
    message = f'pip install "diffaero-envs[{extra}]"'
    with pytest.raises(ImportError, match=f"diffaero-envs\\[{extra}\\]") as err:
        importlib.import_module(f"diffaero_envs.wrappers.{module}")
    assert message in str(err.value) and library in str(err.value)
    wrappers = importlib.import_module("diffaero_envs.wrappers")
    with pytest.raises(ImportError, match=f"diffaero-envs\\[{extra}\\]"):
        getattr(wrappers, name)


def test_importing_the_package_imports_no_rl_library():
    code = (
        "import sys, diffaero_envs, diffaero_envs.wrappers\n"
        "bad = [m for m in ('stable_baselines3', 'rsl_rl', 'torchrl', 'tensordict') "
        "if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr


def test_unknown_attribute_of_wrappers_package():
    wrappers = importlib.import_module("diffaero_envs.wrappers")
    with pytest.raises(AttributeError, match="no attribute"):
        _ = wrappers.NotAnAdapter
