"""Checkpoints that cannot load silently wrong, saves that survive kills, clean stops on signals.

Covers the learner half of issue 23: a SHA-256 digest verified on load (every single-byte
corruption raises), one :class:`CheckpointError` for every bad file (naming it, never advising
``weights_only=False``), fsync before the rename, removal of temporaries left by killed saves,
SIGINT / SIGTERM turned into a stop at an iteration boundary (training examples and the learning
benchmark still write their checkpoint and JSON), no checkpoint of a half-done update, and
:class:`NonFiniteGradientError` after ``nonfinite_patience`` non-finite updates in a row.
"""

from __future__ import annotations

import importlib.util
import json
import os
import queue
import random
import signal
import stat
import subprocess
import sys
import threading
import time
import warnings
from argparse import Namespace
from pathlib import Path

import pytest
import torch

from diffaero_envs.learners import (
    BPTT,
    SHAC,
    CheckpointError,
    Learner,
    NonFiniteGradientError,
    StopRequest,
)
from diffaero_envs.learners import checkpoint as ckpt
from diffaero_envs.testing.point_reach import PointReachEnv

ROOT = Path(__file__).resolve().parents[2]
SUBPROCESS_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


pytestmark = pytest.mark.usefixtures("one_thread")


def _env(**kw) -> PointReachEnv:
    return PointReachEnv(num_envs=8, **kw)


def _shac(**kw) -> SHAC:
    kw = {"rollout_steps": 4, "hidden_sizes": (16, 16), "progress": False, **kw}
    return SHAC(_env(), critic_minibatches=2, **kw)


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> tuple[Path, bytes]:
    """A SHAC checkpoint after two iterations, and its bytes."""
    learner = _shac()
    learner.learn(8 * 4 * 2)
    path = learner.save(tmp_path_factory.mktemp("ckpt") / "shac.pt")
    return path, path.read_bytes()


def _assert_clear(exc: pytest.ExceptionInfo, path: Path) -> None:
    text = str(exc.value)
    assert str(path) in text, text
    assert "weights_only=False" not in text and "weights_only = False" not in text, text


# ----------------------------------------------------------------------------------------------
# digest
# ----------------------------------------------------------------------------------------------
def test_the_file_holds_a_digest_and_round_trips(saved, tmp_path: Path) -> None:
    path, data = saved
    header = data.split(b"\n", 1)[0].decode()
    assert header.startswith("DIFFAERO-CHECKPOINT 2 sha256=") and "bytes=" in header
    learner = Learner.load(path, _env())
    assert type(learner) is SHAC and learner.iteration == 2


def test_every_single_byte_corruption_raises(saved, tmp_path: Path) -> None:
    """All header bytes and 300 random payload bytes, each replaced by another value."""
    path, data = saved
    rng = random.Random(0)
    header = data.index(b"\n") + 1
    positions = list(range(header)) + rng.sample(range(header, len(data)), 300)
    bad = tmp_path / "bad.pt"
    for pos in positions:
        corrupted = bytearray(data)
        corrupted[pos] ^= rng.randrange(1, 256)
        bad.write_bytes(bytes(corrupted))
        with pytest.raises(CheckpointError) as exc:
            ckpt.load_checkpoint(bad)
        _assert_clear(exc, bad)
    with pytest.raises(CheckpointError, match="digest"):
        SHAC.load(bad, _env())  # the last one, through the learner API


# ----------------------------------------------------------------------------------------------
# one error type for every bad file
# ----------------------------------------------------------------------------------------------
class _NotATensor:
    pass


def _bad_files(data: bytes, tmp: Path) -> dict[str, bytes]:
    """Name -> content of files that are not intact, complete checkpoints."""

    def torch_bytes(obj) -> bytes:
        f = tmp / "obj.pt"
        torch.save(obj, f)
        return f.read_bytes()

    legacy = torch_bytes({"format": 1, "algorithm": "SHAC"})
    return {
        "empty": b"",
        "header_only_part": data[:12],
        "truncated_header": data[:60],
        "truncated_payload": data[: len(data) // 2],
        "one_byte_short": data[:-1],
        "one_byte_extra": data + b"\x00",
        "text": b"hello, this is a text file\n" * 10,
        "random": random.Random(1).randbytes(5000),
        "json_list": b"[1, 2, 3]",
        "foreign_torch_dict": torch_bytes({"weights": torch.ones(3)}),
        "torch_list": torch_bytes([1, 2, 3]),
        "unsafe_pickle": torch_bytes({"format": 1, "obj": _NotATensor()}),
        "truncated_zip": legacy[: len(legacy) // 2],
        "format_1_missing_keys": legacy,
    }


def test_every_bad_file_raises_one_clear_error(saved, tmp_path: Path) -> None:
    _, data = saved
    for name, content in _bad_files(data, tmp_path).items():
        bad = tmp_path / f"{name}.pt"
        bad.write_bytes(content)
        with pytest.raises(CheckpointError) as exc:
            Learner.load(bad, _env())
        _assert_clear(exc, bad)
        assert isinstance(exc.value, ValueError)
    assert "empty" in str(_error(tmp_path / "empty.pt"))
    assert "truncated" in str(_error(tmp_path / "truncated_payload.pt"))
    assert "not a diffaero_envs learner checkpoint" in str(_error(tmp_path / "text.pt"))


def _error(path: Path) -> CheckpointError:
    with pytest.raises(CheckpointError) as exc:
        ckpt.load_checkpoint(path)
    return exc.value


@pytest.mark.parametrize("key", ["optimizers", "modules", "generator", "counters", "algorithm"])
def test_an_incomplete_payload_names_the_missing_key(key: str, tmp_path: Path) -> None:
    payload = _shac().state_dict()
    del payload[key]
    path = ckpt.save_checkpoint(tmp_path / "partial.pt", payload)
    with pytest.raises(CheckpointError, match=f"missing payload keys \\['{key}'\\]") as exc:
        SHAC.load(path, _env())
    _assert_clear(exc, path)


def test_missing_networks_and_wrong_types_name_the_file(tmp_path: Path) -> None:
    payload = _shac().state_dict()
    del payload["modules"]["critic"]
    path = ckpt.save_checkpoint(tmp_path / "no_critic.pt", payload)
    with pytest.raises(CheckpointError, match="critic") as exc:
        SHAC.load(path, _env())
    _assert_clear(exc, path)
    payload = _shac().state_dict()
    payload["counters"] = {"iteration": 3}
    path = ckpt.save_checkpoint(tmp_path / "counters.pt", payload)
    with pytest.raises(CheckpointError, match="env_steps"):
        SHAC.load(path, _env())
    payload = _shac().state_dict()
    payload["modules"] = [1, 2]
    path = ckpt.save_checkpoint(tmp_path / "list.pt", payload)
    with pytest.raises(CheckpointError, match="'modules' is a list"):
        SHAC.load(path, _env())


def test_weights_that_do_not_fit_raise_a_checkpoint_error(saved) -> None:
    path, _ = saved
    with pytest.raises(CheckpointError, match="does not fit") as exc:
        SHAC.load(path, _env(), hidden_sizes=(8, 8))
    _assert_clear(exc, path)


def test_a_format_1_checkpoint_still_loads_with_a_warning(tmp_path: Path) -> None:
    learner = _shac()
    learner.learn(8 * 4)
    path = tmp_path / "old.pt"
    torch.save({"format": 1, **learner.state_dict()}, path)
    with pytest.warns(UserWarning, match="without digest"):
        resumed = Learner.load(path, _env())
    assert resumed.iteration == 1


# ----------------------------------------------------------------------------------------------
# durable, clean saves
# ----------------------------------------------------------------------------------------------
def test_save_fsyncs_the_file_before_the_rename_and_the_directory_after(
    tmp_path: Path, monkeypatch
) -> None:
    events: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append("fsync_dir" if stat.S_ISDIR(os.fstat(fd).st_mode) else "fsync_file")
        real_fsync(fd)

    def replace(src, dst) -> None:
        events.append("replace")
        real_replace(src, dst)

    monkeypatch.setattr(ckpt.os, "fsync", fsync)
    monkeypatch.setattr(ckpt.os, "replace", replace)
    _shac().save(tmp_path / "a.pt")
    assert events == ["fsync_file", "replace", "fsync_dir"]


_KILLED_SAVE = """
import os, signal, sys
import torch
from diffaero_envs.learners import checkpoint
os.replace = lambda *a: os.kill(os.getpid(), signal.SIGKILL)  # die between write and rename
checkpoint.save_checkpoint(sys.argv[1], {"weights": torch.zeros(10_000)})
"""


def test_temporaries_of_killed_saves_are_removed_by_the_next_save(tmp_path: Path) -> None:
    target = tmp_path / "run.pt"
    out = subprocess.run(
        [sys.executable, "-c", _KILLED_SAVE, str(target)], env=SUBPROCESS_ENV, timeout=120
    )
    assert out.returncode == -signal.SIGKILL
    (left,) = tmp_path.glob(".run.pt.*.tmp")  # the killed save's, with its pid in the name
    assert left.stat().st_size > 10_000 and not target.exists()
    gone = subprocess.Popen(["true"])
    gone.wait()
    dead = tmp_path / f".run.pt.{gone.pid}.abcdefgh.tmp"  # another dead writer's
    old_style = tmp_path / ".run.pt.k2j4h_x1.tmp"  # an unnamed writer's, an hour old
    live = tmp_path / f".run.pt.{os.getppid()}.abcdefgh.tmp"  # a running process's save
    other = tmp_path / ".other.pt.123.abcdefgh.tmp"  # another checkpoint's
    for path in (dead, old_style, live, other):
        path.write_bytes(b"x")
    os.utime(old_style, (time.time() - 3600, time.time() - 3600))
    _shac().save(target)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(["run.pt", live.name, other.name]), names
    Learner.load(target, _env())


# ----------------------------------------------------------------------------------------------
# no checkpoint of a half-done update; signals stop at iteration boundaries
# ----------------------------------------------------------------------------------------------
def _fail_in_critic_update(learner: SHAC, at_iteration: int, action) -> None:
    """Run ``action()`` inside the critic update (after the actor's step) of one iteration."""
    original = learner._critic_update

    def patched(ro, targets):
        if learner.iteration + 1 == at_iteration:
            action()
        return original(ro, targets)

    learner._critic_update = patched


def _actor_steps(learner: Learner) -> int:
    return int(learner.actor_optim.state_dict()["state"][0]["step"])


def test_a_learner_stopped_inside_an_update_refuses_to_save(tmp_path: Path) -> None:
    learner = _shac()

    def fail() -> None:
        raise RuntimeError("boom")

    _fail_in_critic_update(learner, 2, fail)
    with pytest.raises(RuntimeError, match="boom"):
        learner.learn(8 * 4 * 5)
    assert learner.iteration == 1 and _actor_steps(learner) == 2  # one step ahead
    with pytest.raises(CheckpointError, match="update 2 did not finish"):
        learner.save(tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()


@pytest.fixture
def python_sigint():
    """Python's own SIGINT handler for the test (pytest-xdist workers ignore SIGINT)."""
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


@pytest.mark.usefixtures("python_sigint")
def test_ctrl_c_inside_an_update_is_raised_at_the_iteration_boundary(tmp_path: Path) -> None:
    learner = _shac()
    _fail_in_critic_update(learner, 2, lambda: os.kill(os.getpid(), signal.SIGINT))
    with pytest.raises(KeyboardInterrupt):
        learner.learn(8 * 4 * 5)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert learner.iteration == 2 and _actor_steps(learner) == 2  # counters match the actor
    resumed = Learner.load(learner.save(tmp_path / "ok.pt"), _env())
    assert resumed.iteration == 2


@pytest.mark.usefixtures("python_sigint")
def test_a_stop_request_ends_learn_at_a_boundary() -> None:
    learner = _shac()
    _fail_in_critic_update(learner, 3, lambda: os.kill(os.getpid(), signal.SIGINT))
    with StopRequest(message=None) as stop:
        learner.learn(8 * 4 * 50)  # returns normally
    assert stop.signal_name == "SIGINT" and stop.exit_code == 130
    assert learner.iteration == 3 and _actor_steps(learner) == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _load_example_common():
    path = ROOT / "examples" / "_common.py"
    spec = importlib.util.spec_from_file_location("_common_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.usefixtures("python_sigint")
def test_rl_examples_stop_on_a_signal_and_report_it() -> None:
    common = _load_example_common()
    args = Namespace(time_budget=None, target_success=None, target_streak=2, no_progress=True)
    evals = {"success_rate": 0.0, "return": 0.0, "length": 1.0}
    clock = common.TrainClock(args, lambda: dict(evals))
    clock.start()
    assert not clock.should_stop()
    os.kill(os.getpid(), signal.SIGINT)
    assert clock.should_stop()
    result = clock.finish("test", 0, "none")
    assert result["interrupted"] == "SIGINT" and common.exit_code(result) == 130
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _signal_when(cmd: list[str], ready: str, sig: int, cwd: Path) -> tuple[int, str]:
    """Start ``cmd``, send ``sig`` a moment after it prints a line containing ``ready``."""
    proc = subprocess.Popen(
        cmd,
        cwd=cwd,
        env=SUBPROCESS_ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: queue.Queue[str | None] = queue.Queue()
    reader = threading.Thread(target=lambda: [*map(lines.put, proc.stdout), lines.put(None)])
    reader.start()
    out, deadline = [], time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                break
            out.append(line)
            if ready in line:
                time.sleep(1.0)
                proc.send_signal(sig)
                proc.wait(timeout=120)
                break
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=10)
    while not lines.empty():
        out.append(lines.get() or "")
    return proc.returncode, "".join(out)


def test_train_shac_saves_its_checkpoint_on_sigint(tmp_path: Path) -> None:
    save = tmp_path / "shac.pt"
    cmd = [sys.executable, str(ROOT / "examples" / "train_shac.py"), "--num-envs", "16"]
    cmd += ["--steps", "1e9", "--rollout-steps", "8", "--eval-episodes", "0", "--threads", "1"]
    cmd += ["--no-progress", "--save", str(save)]
    code, out = _signal_when(cmd, "training", signal.SIGINT, tmp_path)
    assert code == 130, out
    assert "stopped by SIGINT" in out and "checkpoint:" in out, out
    payload = ckpt.load_checkpoint(save)
    iteration = payload["counters"]["iteration"]
    assert iteration >= 1
    assert int(payload["optimizers"]["actor"]["state"][0]["step"]) == iteration


def test_learning_benchmark_writes_json_png_and_checkpoint_on_sigterm(tmp_path: Path) -> None:
    stem = tmp_path / "learning"
    cmd = [sys.executable, str(ROOT / "benchmarks" / "learning.py"), "--algos", "bptt", "shac"]
    cmd += ["--num-envs", "8", "--budget-s", "600", "--eval-every", "1", "--eval-episodes", "8"]
    cmd += [
        "--no-early-stop",
        "--save-dir",
        str(tmp_path),
        "--out",
        str(stem),
        "--set",
        "hidden_sizes=[16,16]",
    ]
    code, out = _signal_when(cmd, "success", signal.SIGTERM, tmp_path)
    assert code == 128 + signal.SIGTERM, out
    payload = json.loads(stem.with_suffix(".json").read_text())
    assert payload["interrupted"] == "SIGTERM"
    (run,) = payload["runs"]  # the SHAC run never started
    assert run["algorithm"] == "bptt" and run["interrupted"] and len(run["curve"]) >= 2
    assert stem.with_suffix(".png").stat().st_size > 1000
    saved = ckpt.load_checkpoint(tmp_path / "bptt_pmc.pt")
    assert saved["counters"]["env_steps"] == run["env_steps_trained"]


# ----------------------------------------------------------------------------------------------
# non-finite gradients
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [BPTT, SHAC], ids=["bptt", "shac"])
def test_consecutive_nonfinite_gradients_raise_a_clear_error(cls, tmp_path: Path) -> None:
    env = PointReachEnv(num_envs=8, gain=float("nan"))  # every position, loss and gradient NaN
    learner = cls(env, rollout_steps=4, progress=False, nonfinite_patience=3, log_interval=100)
    with pytest.raises(NonFiniteGradientError) as exc:
        learner.learn(8 * 4 * 50)
    text = str(exc.value)
    assert text.startswith(f"{cls.__name__}:") and "3 updates in a row" in text, text
    assert "iterations 1 to 3" in text and "dynamics" in text, text
    assert learner.iteration == 3  # raised at the first check, not after 50 iterations
    assert learner.save(tmp_path / "nan.pt").is_file()  # raised between updates: consistent


def test_a_single_nonfinite_update_is_skipped_and_logged() -> None:
    learner = BPTT(_env(), rollout_steps=4, progress=False, log_interval=5, nonfinite_patience=2)
    original = learner.actor_loss

    def nan_once(ro):
        loss, metrics = original(ro)
        return (loss * float("nan") if learner.iteration == 2 else loss), metrics

    learner.actor_loss = nan_once
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        learner.learn(8 * 4 * 10)
    assert learner.iteration == 10
    assert learner.history[0]["nonfinite_updates"] == 1.0
    assert "nonfinite_updates" not in learner.history[1]
    assert any("non-finite" in str(w.message) for w in caught)
    params = torch.cat([p.detach().reshape(-1) for p in learner.actor.parameters()])
    assert torch.isfinite(params).all()


def test_nonfinite_patience_is_validated() -> None:
    with pytest.raises(ValueError, match="nonfinite_patience"):
        BPTT(_env(), nonfinite_patience=0)
