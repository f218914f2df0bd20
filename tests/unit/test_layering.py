"""The package's layers import one way only, and no module imports another's private names.

DESIGN.md section 2 draws the arrows: ``math``, ``config`` <- ``dynamics`` <- ``scene`` <-
``sensors`` <- ``render`` <- ``tasks`` <- ``core`` <- faces (the Gymnasium vector / single and
PettingZoo views, the id table) <- ``wrappers``, ``learners``, ``testing`` <- ``export``. This
test reads every module's imports with :mod:`ast` (module level and inside functions alike: a
deferred import is still a dependency) and fails on

- an import of a module in a higher layer, or in another group of the same layer (siblings do
  not know each other), and
- ``from a import _name`` where ``a`` is another module (a private name is the module's own;
  make it public or move it). Private *modules* (``wrappers/_deps.py``) may be imported inside
  their own package.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG = "diffaero_envs"

# Module-name prefix -> (rank, group). The longest matching prefix wins. An import may go to a
# lower rank, or to the same group; the same rank in another group is a sibling, not allowed.
LAYERS: dict[str, tuple[int, str]] = {
    f"{PKG}.math": (0, "math"),
    f"{PKG}.config": (0, "config"),
    f"{PKG}.dynamics": (1, "dynamics"),
    f"{PKG}.scene": (2, "scene"),
    f"{PKG}.sensors": (3, "sensors"),
    f"{PKG}.render": (4, "render"),
    f"{PKG}.tasks": (5, "tasks"),
    f"{PKG}.core": (6, "core"),
    # the faces: thin views over the core, and the id table (and package root) that builds them
    f"{PKG}.core.vector_env": (7, "faces"),
    f"{PKG}.core.single_env": (7, "faces"),
    f"{PKG}.core.parallel_env": (7, "faces"),
    f"{PKG}.registration": (7, "faces"),
    f"{PKG}.pettingzoo": (7, "faces"),
    PKG: (7, "faces"),  # the package root registers the ids and re-exports the faces
    f"{PKG}.wrappers": (8, "wrappers"),
    f"{PKG}.learners": (8, "learners"),
    f"{PKG}.testing": (8, "testing"),
    # export traces a learner's policy network (learners.networks), so it sits above learners
    f"{PKG}.export": (9, "export"),
}


def module_files() -> dict[str, Path]:
    """Module name -> file, for the package and ``wrappers/`` (installed as ``PKG.wrappers``)."""
    files = {}
    for path in sorted((ROOT / PKG).rglob("*.py")) + sorted((ROOT / "wrappers").glob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("").parts
        parts = [PKG, *rel] if rel[0] == "wrappers" else list(rel)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        files[".".join(parts)] = path
    return files


MODULES = module_files()


def rel(path: Path) -> Path:
    return path.relative_to(ROOT) if path.is_relative_to(ROOT) else path


def layer(module: str) -> tuple[int, str]:
    best = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[best]


def imports(module: str, path: Path) -> list[tuple[int, str, list[str]]]:
    """``(line, target module, imported names)`` of each import of the package in ``path``.

    ``from pkg import sub`` with ``sub`` a module counts as an import of ``pkg.sub``.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package[: len(package) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            names = [a.name for a in node.names]
            subs = [n for n in names if f"{base}.{n}" in MODULES]
            rest = [n for n in names if f"{base}.{n}" not in MODULES]
            found += [(node.lineno, f"{base}.{n}", []) for n in subs]
            if rest:
                found.append((node.lineno, base, rest))
    return [f for f in found if f[1] == PKG or f[1].startswith(PKG + ".")]


def test_every_module_has_a_layer() -> None:
    assert f"{PKG}.tasks.base" in MODULES and f"{PKG}.wrappers.sb3" in MODULES
    for module in MODULES:
        layer(module)  # raises ValueError (max of nothing) for a module outside the table


def layering_violations() -> list[str]:
    bad = []
    for module, path in MODULES.items():
        rank, group = layer(module)
        for line, target, _ in imports(module, path):
            t_rank, t_group = layer(target)
            if t_group == group or t_rank < rank:
                continue
            where = "a higher layer" if t_rank > rank else "a sibling layer"
            bad.append(
                f"{rel(path)}:{line}: {module} ({group}) imports {target} ({t_group}, {where})"
            )
    return bad


def private_imports() -> list[str]:
    bad = []
    for module, path in MODULES.items():
        for line, target, names in imports(module, path):
            if target == module:
                continue
            for name in names:
                if name.startswith("_") and not name.startswith("__"):
                    bad.append(f"{rel(path)}:{line}: {module} imports {target}.{name}")
        own = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
        for line, target, _ in imports(module, path):
            parts = target.split(".")
            private = [i for i, p in enumerate(parts) if p.startswith("_") and p != "__init__"]
            if private and not own.startswith(".".join(parts[: private[0]])):
                bad.append(f"{rel(path)}:{line}: {module} imports {target}")
    return bad


def test_imports_follow_the_layers() -> None:
    bad = layering_violations()
    assert not bad, "imports against DESIGN.md section 2's arrows:\n" + "\n".join(bad)


def test_no_private_names_across_modules() -> None:
    bad = private_imports()
    assert not bad, "private names imported from another module:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    ("source", "kind"),
    [
        ("from diffaero_envs.core.batched_env import BatchedEnv\n", "layer"),
        ("from diffaero_envs.learners import BPTT\n", "layer"),  # a sibling
        ("def f():\n    from diffaero_envs.registration import ENV_TABLE\n", "layer"),
        ("from diffaero_envs.scene.obstacles import _private\n", "private"),
        ("from diffaero_envs.math.rotations import quat_mul\n", None),
    ],
)
def test_the_checks_catch_a_bad_import(
    source: str, kind: str | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "fake.py"
    path.write_text(source, encoding="utf-8")
    monkeypatch.setitem(MODULES, f"{PKG}.tasks.fake", path)
    assert any("tasks.fake " in b for b in layering_violations()) is (kind == "layer")
    assert any("tasks.fake imports" in b for b in private_imports()) is (kind == "private")
