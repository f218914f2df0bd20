"""README.md's code blocks work as they stand.

Every ```python block runs in a fresh interpreter (so a block that forgets an import fails, even
an import that only registers the env ids), scaled down where it trains: a block that calls
``.learn(`` must set its budget on a line ``TOTAL_STEPS = ...``, which this test replaces with
:data:`SCALED_DOWN`. Every ```bash block's commands must exist: the program on PATH, the scripts,
modules, test paths and pip extras they name, and the environment variables they set must be read
somewhere in the tests. Fences without a language are not allowed, so no block escapes.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
TEXT = README.read_text(encoding="utf-8")
FENCE = re.compile(r"^```([\w-]*)[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
BLOCKS = [(lang, body) for lang, body in FENCE.findall(TEXT)]
PYTHON = [body for lang, body in BLOCKS if lang == "python"]
BASH = [body for lang, body in BLOCKS if lang == "bash"]

# The README's training budget, replaced here: one SHAC iteration of 256 envs x 32 steps.
BUDGET_LINE = re.compile(r"^TOTAL_STEPS = .*$", re.MULTILINE)
SCALED_DOWN = "TOTAL_STEPS = 8_192  # scaled down by tests/integration/test_readme.py"
MAX_LINES = 250


def _quickstart():
    spec = importlib.util.spec_from_file_location("quickstart", ROOT / "examples" / "quickstart.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_shape() -> None:
    """Short enough to read, every fence tagged, and the blocks this test relies on present."""
    assert len(TEXT.splitlines()) <= MAX_LINES
    assert {lang for lang, _ in BLOCKS} <= {"python", "bash", "text"}, "untagged or unknown fence"
    assert TEXT.count("```") == 2 * len(BLOCKS), "a fence the pattern did not pair"
    assert len(PYTHON) >= 3 and len(BASH) >= 3
    # the README's test command is the one CI runs
    lines = "\n".join(BASH).splitlines()
    (command,) = [line for line in lines if line.startswith("python -m pytest tests")]
    assert command in (ROOT / ".ci" / "run").read_text().splitlines()


def test_links_resolve() -> None:
    """Relative Markdown links (docs, images) point at files of the repository."""
    for target in re.findall(r"\]\(([^)\s]+)\)", TEXT):
        if "://" not in target and not target.startswith("#"):
            assert (ROOT / target.split("#")[0]).exists(), target


def test_quickstart_claim_matches_the_script() -> None:
    """The budget the README states is the quickstart's default, and the training block's."""
    steps = _quickstart().STEPS
    assert f"after {steps} env steps" in TEXT
    assert f"{steps:_}" in TEXT  # TOTAL_STEPS of the training block, written 1_310_720


@pytest.mark.parametrize("index", range(len(PYTHON)), ids=lambda i: f"python-{i}")
def test_python_block_runs(index: int, tmp_path: Path) -> None:
    code = PYTHON[index]
    if ".learn(" in code:
        assert BUDGET_LINE.search(code), "a training block sets its budget with TOTAL_STEPS = ..."
        code = BUDGET_LINE.sub(SCALED_DOWN, code)
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,  # anything a block writes lands here
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, f"README python block {index} failed:\n{code}\n{out.stderr}"


def _commands(block: str) -> list[list[str]]:
    """The commands of a shell block: comments dropped, continuations joined, split at && ; |."""
    text = block.replace("\\\n", " ")
    commands = []
    for line in text.splitlines():
        words = shlex.split(line, comments=True)
        current: list[str] = []
        for word in [*words, "&&"]:
            if word in ("&&", ";", "||", "|"):
                if current:
                    commands.append(current)
                current = []
            else:
                current.append(word)
    return commands


def _extras() -> set[str]:
    import tomllib  # Python >= 3.11; _check_pip skips the extras check before that

    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    return set(pyproject["project"]["optional-dependencies"])


def _check_pip(args: list[str]) -> None:
    assert shutil.which("pip") or importlib.util.find_spec("pip"), "pip is not installed"
    assert args and args[0] == "install", args
    for i, arg in enumerate(args[1:], 1):
        previous = args[i - 1]
        if previous in ("--index-url", "--extra-index-url"):
            assert arg.startswith("https://download.pytorch.org/whl/"), arg
        elif arg.startswith(".") or arg == "-e":
            if arg.startswith(".["):
                if sys.version_info < (3, 11):
                    continue
                extras = set(arg[2:].rstrip("]").split(","))
                assert extras <= _extras(), f"unknown extra in {arg}"
            else:
                assert arg in ("-e", "."), arg


def _check_python(args: list[str]) -> None:
    if args[0] == "-m":
        module, rest = args[1], args[2:]
        assert importlib.util.find_spec(module) is not None, f"no module {module}"
        paths = [a for a in rest if a == "tests" or ("/" in a and not a.startswith("-"))]
    else:
        paths = [args[0]]
    for path in paths:
        assert (ROOT / path).exists(), f"{path} does not exist"


@pytest.mark.parametrize("index", range(len(BASH)), ids=lambda i: f"bash-{i}")
def test_bash_block_commands_exist(index: int) -> None:
    here = Path(__file__).resolve()
    tests_text = "\n".join(
        p.read_text(encoding="utf-8") for p in (ROOT / "tests").rglob("*.py") if p != here
    )
    commands = _commands(BASH[index])
    assert commands
    for words in commands:
        while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", words[0]):
            name = words.pop(0).split("=", 1)[0]
            assert f'"{name}"' in tests_text, f"{name} is read by no test"
        program, args = words[0], words[1:]
        if program in ("python", "python3"):
            _check_python(args)
        elif program == "pip":
            _check_pip(args)
        else:
            assert shutil.which(program), f"{program} is not on PATH"
