"""The project builds as a wheel that installs and imports outside the source tree."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
# Build outputs and caches stay out of the copy that is built.
IGNORE = shutil.ignore_patterns(
    ".git", "build", "dist", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache",
    ".venv", "runs",
)  # fmt: skip

CHECK = """
import json, diffaero_envs, diffaero_envs.wrappers
print(json.dumps({"pkg": diffaero_envs.__file__, "wrappers": diffaero_envs.wrappers.__file__}))
"""


def _run(cmd: list[str], cwd: Path, env: dict[str, str]) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"{cmd} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc.stdout


def _clean_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(PYTHONNOUSERSITE="1", PIP_DISABLE_PIP_VERSION_CHECK="1", PIP_NO_INPUT="1")
    return env


@pytest.mark.slow
def test_wheel_installs_and_imports_outside_repo(tmp_path: Path) -> None:
    if importlib.util.find_spec("build") is None:
        pytest.skip("the 'build' package is not installed (pip install build)")
    env = _clean_env()

    # Build from a copy so the build leaves no build/ or *.egg-info in the working tree.
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=IGNORE)
    dist = tmp_path / "dist"
    cmd = [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist)]
    if (
        importlib.util.find_spec("wheel") is None
        and importlib.util.find_spec("setuptools.command.bdist_wheel") is not None
    ):
        # setuptools >= 70.1 ships bdist_wheel itself; only the declared `wheel` requirement
        # would be unmet, so skip that check rather than fail on it.
        cmd.append("--skip-dependency-check")
    _run(cmd, cwd=src, env=env)
    wheels = sorted(dist.glob("diffaero_envs-*.whl"))
    assert len(wheels) == 1, wheels

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], tmp_path, env)
    py = venv / "bin" / "python"
    if not py.exists():  # Windows layout
        py = venv / "Scripts" / "python.exe"
    if sys.prefix != sys.base_prefix:
        # Running from a venv: --system-site-packages exposes only the base interpreter, not this
        # venv's dependencies (torch, gymnasium). Append this venv's site dirs after the new
        # venv's own with a plain path .pth; the .pth hooks in them (such as an editable
        # install's finder) are not processed, so the wheel is what gets imported.
        site_dirs = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
        probe = 'import sysconfig; print(sysconfig.get_paths()["purelib"])'
        new_site = Path(_run([str(py), "-c", probe], cwd=tmp_path, env=env).strip())
        (new_site / "_parent_env_site.pth").write_text("\n".join(sorted(site_dirs)) + "\n")
    pip_install = [str(py), "-m", "pip", "install", "--no-deps", "--no-index", str(wheels[0])]
    _run(pip_install, cwd=tmp_path, env=env)

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    out = _run([str(py), "-c", CHECK], cwd=elsewhere, env=env)
    files = json.loads(out.strip().splitlines()[-1])
    venv_root = venv.resolve()
    for name, file in files.items():
        path = Path(file).resolve()
        assert path.is_relative_to(venv_root), f"{name} imported from {path}, not from {venv_root}"
        assert not path.is_relative_to(REPO), f"{name} imported from the repository: {path}"
    assert Path(files["pkg"]).parent.name == "diffaero_envs"
    assert Path(files["wrappers"]).parent.parent.name == "diffaero_envs"
