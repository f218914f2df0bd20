"""No host synchronisation in the step and reset paths (DESIGN.md section 5, SPEC.md 2.2).

An AST scan of ``diffaero_envs/{core,dynamics,tasks,math,sensors,scene}`` flags calls that
synchronise the host with the device (``.item()``, ``.cpu()``, ``.tolist()``, ``.numpy()``,
``nonzero``, ``bool/float/int`` of a non-literal, ``print``) and ``if``/``while``/``assert``/
ternary tests that look like tensor expressions (they call ``torch.*`` or a tensor reduction, or
compare a tensor field of a state dataclass), inside functions reachable from the env's
step/reset.

Reachability is approximated by name: the roots are the functions named in ``ROOTS``, every
closure (nested function; the step cores are closures) and every function referenced at module
or class level (e.g. integrator tables); a reachable function makes reachable every function
whose name it mentions (as a call, attribute or reference). This over-approximates, so a few
construction-time helpers that share a name with step-path code are listed in ``ALLOWED``.

A CUDA test steps the env on the GPU when one is available.
"""

from __future__ import annotations

import ast
import textwrap
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch
from conftest import DYNAMICS, make_vec, random_actions

import diffaero_envs
from diffaero_envs.testing import check_vector_env

PACKAGE = Path(diffaero_envs.__file__).parent
# The sensors and scene modules are on the step/reset path of the obstacle and racing tasks
# (rendering, nearest points, scene sampling for the reset rows).
SCANNED = ("core", "dynamics", "tasks", "math", "sensors", "scene")
ROOTS = {"step", "step_physical", "reset", "detach", "get_obs", "get_state", "rescale_action"}

SYNC_METHODS = {"item", "cpu", "tolist", "numpy"}
CONVERSIONS = {"bool", "float", "int"}
TENSOR_REDUCTIONS = {
    "any", "all", "sum", "max", "min", "amax", "amin", "mean", "prod", "norm", "abs",
    "count_nonzero", "isfinite", "isnan", "isinf", "equal", "allclose", "item",
}  # fmt: skip
SAFE_TORCH = {  # torch.* calls in a condition that read flags, not tensor values
    "torch.is_grad_enabled",
    "torch.is_inference_mode_enabled",
    "torch.is_tensor",
    "torch.is_floating_point",
    "torch.is_complex",
    "torch.cuda.is_available",
    "torch.jit.is_scripting",
    "torch.jit.is_tracing",
    "torch.compiler.is_compiling",
}
METADATA_ATTRS = {"shape", "ndim", "dtype", "device", "requires_grad", "is_cuda", "is_leaf"}

# (file relative to diffaero_envs/, function qualname or "*", kind or "*") -> (how many, or
# None for any number; why it is allowed). Keep every entry commented and minimal; a stale
# entry fails test_allow_list_is_not_stale.
ALLOWED: dict[tuple[str, str, str], tuple[int | None, str]] = {
    # The action finiteness check (DESIGN.md 5; off with check_actions=False): one bool() of a
    # reduced tensor, in an `if`; its error path lists the offending rows with nonzero/tolist.
    ("core/validation.py", "validate_action", "bool()"): (1, "finiteness check"),
    ("core/validation.py", "validate_action", "if-tensor"): (1, "finiteness check"),
    ("core/validation.py", "non_finite_rows", "nonzero"): (1, "error path: names env rows"),
    ("core/validation.py", "non_finite_rows", ".tolist()"): (1, "error path: names env rows"),
    ("core/batched_env.py", "BatchedEnv._advance_fused", "bool()"): (
        1,
        "finiteness check: the compiled graph's flag (before any state is replaced)",
    ),
    # Eager mode gathers the finished rows with one nonzero per step (SPEC.md 2.2): the reset
    # work then covers those k rows only, and none runs when k = 0. reset(options=reset_mask)
    # gathers its rows the same way.
    ("core/batched_env.py", "BatchedEnv._advance_eager", "nonzero"): (1, "finished rows"),
    ("core/batched_env.py", "BatchedEnv._reset_rows", "nonzero"): (1, "reset_mask rows"),
    # Compiled steps that reset finished rows only (core/compiled.py, CPU; SPEC.md 2.2) gather
    # their finished rows the same way inside the graph.
    ("core/batched_env.py", "BatchedEnv._make_cores.fused_step", "nonzero"): (
        1,
        "finished rows of a compiled CPU step (core/compiled.py resets_finished_rows)",
    ),
    # reset(seed=...): the seed is a Python int handed to torch.Generator.manual_seed.
    ("core/batched_env.py", "BatchedEnv.reset", "int()"): (2, "Python seed, not a tensor"),
    ("core/vector_env.py", "DiffAeroVectorEnv.reset", "int()"): (1, "numpy seed -> Python int"),
    # The step_count setter (rsl_rl's episode_length_buf) validates its input; not the step path.
    ("core/batched_env.py", "BatchedEnv.step_count", "bool()"): (1, "setter input check"),
    ("core/batched_env.py", "BatchedEnv.step_count", "if-tensor"): (1, "setter input check"),
    # The one-world numpy view (gym.make) converts to numpy and Python scalars by design: its
    # step/reset are the numpy boundary, one world on the CPU.
    ("core/single_env.py", "*", "*"): (None, "numpy boundary of the one-world view"),
    # make_vec(..., to_numpy=True) converts at the boundary by request (SPEC.md 8).
    ("core/vector_env.py", "to_numpy_tree", "*"): (None, "opt-in numpy boundary (to_numpy)"),
    # The one-world PettingZoo view (num_envs=None) converts each step to numpy and Python
    # scalars by design; its batched extension stays scanned.
    ("core/parallel_env.py", "DiffAeroParallelEnv._world_out", "*"): (None, "numpy boundary"),
    ("core/parallel_env.py", "_numpy", "*"): (None, "numpy boundary of the one-world view"),
    ("core/parallel_env.py", "DiffAeroParallelEnv.reset", "int()"): (1, "numpy seed -> int"),
    # Config-time integer: max_steps reads the frozen config (Python numbers, no tensor).
    ("tasks/base.py", "Task.max_steps", "int()"): (2, "config arithmetic"),
    # Obstacle avoidance (single- and multi-agent): after an autoreset only the reset rows get
    # a new scene and a first image; they are gathered with one nonzero (the ragged rendering
    # path of DESIGN.md 5, measured faster than rebuilding and rendering every row;
    # tests/api/test_obstacle_avoidance.py checks the result against a full rebuild).
    ("tasks/obstacle_avoidance.py", "_refresh_rows", "nonzero"): (1, "reset rows only"),
    # The ray caster's ragged culling path gathers the surviving (view, tile) and (obstacle,
    # env, agent, tile) pairs with nonzero (SPEC.md 2.2 and 5.2: allowed because it measures
    # faster than the dense path; tests/unit/test_raycast.py checks both equal).
    ("sensors/raycast.py", "RayCaster._ragged", "nonzero"): (3, "ragged culling (SPEC 5.2)"),
    # Config-time integers of frozen dataclasses (Python bools and ints, no tensor).
    ("scene/obstacles.py", "SceneSpec.n_obstacles", "int()"): (1, "config arithmetic"),
    ("sensors/imu.py", "ImuConfig.draws_per_step", "int()"): (2, "config arithmetic"),
    ("tasks/obstacle_avoidance.py", "SceneConfig.spec", "float()"): (2, "config arithmetic"),
    # NEXT_STEP autoreset (opt-in): whether any row waits for its reset, read once per step.
    ("core/vector_env.py", "DiffAeroVectorEnv._finish_step", "bool()"): (1, "NEXT_STEP only"),
    ("core/vector_env.py", "DiffAeroVectorEnv._finish_step", "if-tensor"): (1, "NEXT_STEP only"),
}


@dataclass
class Function:
    """One function of the scanned source."""

    file: str
    qualname: str
    name: str
    node: ast.AST
    nested: bool
    mentions: set[str] = field(default_factory=set)


@dataclass(frozen=True)
class Finding:
    """A host-synchronising construct inside a function."""

    file: str
    function: str
    kind: str
    line: int

    def __str__(self) -> str:
        return f"{self.file}:{self.line} in {self.function}: {self.kind}"


def _dotted(node: ast.AST) -> str:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


def _own_nodes(fn: ast.AST):
    """The nodes of a function body, not descending into nested functions or classes."""
    stack = list(ast.iter_child_nodes(fn))
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
            if isinstance(node, ast.Lambda):
                stack.extend(ast.iter_child_nodes(node))
            continue
        yield node
        stack.extend(ast.iter_child_nodes(node))


def _is_literal(node: ast.AST) -> bool:
    if isinstance(node, ast.Constant):
        return True
    if isinstance(node, ast.UnaryOp):
        return _is_literal(node.operand)
    return False


def _is_cpu_literal(node: ast.AST) -> bool:
    return isinstance(node, ast.Constant) and str(node.value).startswith("cpu")


def _is_metadata(node: ast.AST) -> bool:
    """``len(x)``, ``x.shape[...]``, ``x.numel()``... : host values that need no sync."""
    for sub in ast.walk(node):
        if isinstance(sub, ast.Attribute) and sub.attr in {"shape", "ndim"}:
            return True
        if isinstance(sub, ast.Call):
            name = _dotted(sub.func)
            if name == "len" or name.rsplit(".", 1)[-1] in {"numel", "dim", "size"}:
                return True
    return False


def _tensor_condition(test: ast.AST, tensor_fields: set[str]) -> bool:
    for node in ast.walk(test):
        if isinstance(node, ast.Call):
            name = _dotted(node.func)
            if name.startswith("torch.") and name not in SAFE_TORCH:
                return True
            reduction = isinstance(node.func, ast.Attribute) and node.func.attr in TENSOR_REDUCTIONS
            if reduction and not name.startswith(("math.", "np.", "numpy.")):
                return True
        if isinstance(node, ast.Compare):
            if all(isinstance(op, (ast.Is, ast.IsNot)) for op in node.ops):
                continue
            for operand in [node.left, *node.comparators]:
                base = operand
                while isinstance(base, (ast.Subscript, ast.Call)):
                    base = base.value if isinstance(base, ast.Subscript) else base.func
                    if isinstance(base, ast.Attribute) and base.attr not in tensor_fields:
                        base = base.value  # a method call on something: look at its receiver
                if (
                    isinstance(base, ast.Attribute)
                    and base.attr in tensor_fields
                    and base.attr not in METADATA_ATTRS
                ):
                    return True
    return False


def _findings_in(fn: Function, tensor_fields: set[str]) -> list[Finding]:
    out = []

    def add(kind: str, node: ast.AST) -> None:
        out.append(Finding(fn.file, fn.qualname, kind, node.lineno))

    for node in _own_nodes(fn.node):
        if isinstance(node, ast.Call):
            name = _dotted(node.func)
            attr = node.func.attr if isinstance(node.func, ast.Attribute) else None
            if attr in SYNC_METHODS:
                add(f".{attr}()", node)
            elif attr == "to" and node.args and _is_cpu_literal(node.args[0]):
                add(".cpu()", node)
            if attr == "nonzero" or name in {"torch.nonzero", "torch.argwhere"}:
                add("nonzero", node)
            if name == "torch.where" and len(node.args) == 1:
                add("nonzero", node)
            if isinstance(node.func, ast.Name) and node.func.id in CONVERSIONS and node.args:
                arg = node.args[0]
                if not (_is_literal(arg) or _is_metadata(arg)):
                    add(f"{node.func.id}()", node)
            if isinstance(node.func, ast.Name) and node.func.id == "print":
                add("print()", node)
        elif isinstance(node, (ast.If, ast.While, ast.IfExp, ast.Assert)) and _tensor_condition(
            node.test, tensor_fields
        ):
            add("if-tensor", node)
    return out


def _index(sources: dict[str, str]) -> tuple[list[Function], set[str], set[str]]:
    """All functions, the tensor field names, and names referenced outside any function."""
    functions: list[Function] = []
    tensor_fields: set[str] = set()
    toplevel_mentions: set[str] = set()

    def visit(node: ast.AST, file: str, prefix: str, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                qual = f"{prefix}{child.name}"
                fn = Function(file, qual, child.name, child, nested=in_function)
                for sub in _own_nodes(child):
                    if isinstance(sub, ast.Name):
                        fn.mentions.add(sub.id)
                    elif isinstance(sub, ast.Attribute):
                        fn.mentions.add(sub.attr)
                functions.append(fn)
                is_property = any(_dotted(d) == "property" for d in child.decorator_list)
                returns = ast.unparse(child.returns) if child.returns else ""
                if is_property and "Tensor" in returns:
                    tensor_fields.add(child.name)
                visit(child, file, f"{qual}.", True)
            elif isinstance(child, ast.ClassDef):
                for stmt in child.body:
                    annotated = isinstance(stmt, ast.AnnAssign) and isinstance(
                        stmt.target, ast.Name
                    )
                    if annotated and "Tensor" in ast.unparse(stmt.annotation):
                        tensor_fields.add(stmt.target.id)
                visit(child, file, f"{prefix}{child.name}.", in_function)
            else:
                if not in_function:  # module or class level code, e.g. integrator tables
                    toplevel_mentions.update(
                        sub.id for sub in ast.walk(child) if isinstance(sub, ast.Name)
                    )
                visit(child, file, prefix, in_function)  # defs inside if/for/with blocks

    for file, source in sources.items():
        visit(ast.parse(source), file, "", False)
    return functions, tensor_fields, toplevel_mentions


def scan(sources: dict[str, str], roots: set[str] = ROOTS) -> list[Finding]:
    """Host-sync findings in the functions of ``sources`` reachable from ``roots``."""
    functions, tensor_fields, toplevel = _index(sources)
    by_name: dict[str, list[Function]] = {}
    for fn in functions:
        by_name.setdefault(fn.name, []).append(fn)
    reachable = {id(fn): fn for fn in functions if fn.name in roots or fn.nested}
    reachable.update({id(fn): fn for name in toplevel for fn in by_name.get(name, [])})
    todo = list(reachable.values())
    while todo:
        fn = todo.pop()
        for name in fn.mentions:
            for callee in by_name.get(name, []):
                if id(callee) not in reachable:
                    reachable[id(callee)] = callee
                    todo.append(callee)
    findings = [f for fn in reachable.values() for f in _findings_in(fn, tensor_fields)]
    return sorted(findings, key=lambda f: (f.file, f.line, f.kind))


def package_sources() -> dict[str, str]:
    return {
        str(path.relative_to(PACKAGE)): path.read_text()
        for sub in SCANNED
        for path in sorted((PACKAGE / sub).glob("*.py"))
    }


def _entry(finding: Finding) -> tuple[str, str, str] | None:
    """The ALLOWED key covering a finding (exact first, then wildcards), or None."""
    for key in (
        (finding.file, finding.function, finding.kind),
        (finding.file, finding.function, "*"),
        (finding.file, "*", finding.kind),
        (finding.file, "*", "*"),
    ):
        if key in ALLOWED:
            return key
    return None


def _disallowed(findings: list[Finding]) -> list[str]:
    by_entry: dict[object, list[Finding]] = {}
    for f in findings:
        key = _entry(f)
        by_entry.setdefault(key or (f.file, f.function, f.kind, "not allowed"), []).append(f)
    problems = []
    for key, sites in by_entry.items():
        allowed = ALLOWED[key][0] if key in ALLOWED else 0
        if allowed is not None and len(sites) > allowed:
            problems.append(f"{len(sites)} > {allowed} allowed: " + "; ".join(map(str, sites)))
    return problems


def test_step_and_reset_paths_have_no_host_sync():
    problems = _disallowed(scan(package_sources()))
    assert not problems, (
        "host-synchronising calls in the step/reset path (DESIGN.md 5). Remove them, or, for "
        "construction-time code or a permitted sync, add a commented entry to ALLOWED in "
        "tests/unit/test_no_host_sync.py:\n" + "\n".join(problems)
    )


def test_allow_list_is_not_stale():
    used = {_entry(f) for f in scan(package_sources())}
    stale = [key for key in ALLOWED if key not in used]
    assert not stale, f"ALLOWED entries that match nothing any more (remove them): {stale}"


def test_the_core_step_functions_are_scanned():
    functions, _, _ = _index(package_sources())
    names = {fn.qualname for fn in functions}
    assert {"BatchedEnv._advance", "BatchedEnv.step", "validate_action"} <= names
    # A planted sync in the real step core is caught (reachability reaches it).
    sources = package_sources()
    planted = sources["core/batched_env.py"].replace(
        "        outcome, done = step.outcome, step.done\n",
        "        outcome, done = step.outcome, step.done\n        done.sum().item()\n",
        1,
    )
    assert planted != sources["core/batched_env.py"]
    findings = scan({**sources, "core/batched_env.py": planted})
    assert any(f.function == "BatchedEnv._advance" and f.kind == ".item()" for f in findings)
    # So is one in a sensor's rendering path (reached from the obstacle task's step).
    camera = sources["sensors/camera.py"]
    anchor = "    return origin, rot @ mount_rot\n"
    planted = camera.replace(anchor, "    origin.sum().item()\n" + anchor, 1)
    assert planted != camera
    findings = scan({**sources, "sensors/camera.py": planted})
    assert any(f.function == "sensor_pose" and f.kind == ".item()" for f in findings)


PLANTED = textwrap.dedent(
    """
    import torch
    from dataclasses import dataclass
    from torch import Tensor

    @dataclass
    class S:
        position: Tensor
        mass: float

    class Env:
        def __init__(self, x):
            self.n = int(x.sum())          # construction time: not reachable, not flagged
            self.f = self.make_core()

        def step(self, state, x):
            y = helper(x)
            if torch.any(y > 0):           # if-tensor
                pass
            if state.position[..., 2] > 0: # if-tensor (a tensor field is compared)
                pass
            if state.mass > 0:             # a float field: fine
                pass
            if x.shape[0] > 2 and x.requires_grad:  # metadata: fine
                pass
            z = float("inf") + int(3) + int(x.shape[0]) + len(y)  # literals/metadata: fine
            return bool(y.any()), y.cpu(), y.tolist(), y.nonzero(), torch.where(y > 0)

        def make_core(self):
            def core(x):                   # a closure: always scanned
                return x.numpy()
            return core

    def helper(x):
        w = x.sum().item()                 # reachable through step
        print(w, x.to("cpu"))
        return x * float(x.mean())

    def unreachable(x):
        return x.item()

    def looped(x):
        while x.max() > 0:                 # reachable from the table below
            x = x - 1
        return x

    TABLE = {"looped": looped}
    """
)


def test_scanner_catches_planted_violations():
    found = Counter((f.function, f.kind) for f in scan({"planted.py": PLANTED}))
    assert found == {
        ("Env.step", "if-tensor"): 2,
        ("Env.step", "bool()"): 1,
        ("Env.step", ".cpu()"): 1,
        ("Env.step", ".tolist()"): 1,
        ("Env.step", "nonzero"): 2,
        ("helper", ".item()"): 1,
        ("helper", ".cpu()"): 1,
        ("helper", "print()"): 1,
        ("helper", "float()"): 1,
        ("Env.make_core.core", ".numpy()"): 1,
        ("looped", "if-tensor"): 1,
    }
    problems = _disallowed(scan({"planted.py": PLANTED}))
    assert len(problems) == len(found)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dynamics", DYNAMICS)
def test_cuda_step(dynamics):
    env = make_vec(dynamics, num_envs=64, device="cuda", max_episode_steps=3)
    obs, info = env.reset(seed=0)
    assert obs.is_cuda and info["state"].is_cuda
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        action = random_actions(env, gen).requires_grad_(True)
        obs, reward, terminated, truncated, info = env.step(action)
        for x in (obs, reward, terminated, truncated, info["state"], info["final_obs"]):
            assert x.is_cuda
        assert info["diff_reward"].is_cuda and info["diff_reward"].requires_grad
    (grad,) = torch.autograd.grad(info["diff_reward"].sum(), action)
    assert grad.is_cuda and torch.isfinite(grad).all()
    assert terminated.is_cuda and (terminated | truncated).all()  # the time limit on the GPU
    cpu_action = torch.zeros(env.action_space.shape)
    with pytest.raises(TypeError, match="device"):
        env.step(cpu_action)
    check_vector_env(make_vec(dynamics, num_envs=8, device="cuda"), steps=8)
