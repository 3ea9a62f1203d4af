"""Training runs that fail or were damaged: a refused or failed first start leaves no run
files, and a resume copes with a torn config.json, a damaged checkpoint, a torn metrics line
and temporaries a killed run left."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import pytest
from fakes import tiny_train_config, write_random_dataset

from hdfd_cli.errors import InputError
from hdfd_cli.steps.train import TrainConfig, train

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _train_config(**changes) -> TrainConfig:
    return tiny_train_config(**{"device": "cpu", **changes})


def test_batch_size_one_is_refused_in_one_line_and_leaves_no_run_files(tmp_path):
    data, run = write_random_dataset(tmp_path / "data", n_test=0), tmp_path / "run"
    with pytest.raises(InputError, match="BatchNorm one value per channel"):
        train([data], run, _train_config(batch_size=1, steps=1))
    assert not [p.name for p in run.glob("*")]  # nothing that would demand --overwrite
    result = train([data], run, _train_config(batch_size=2, steps=1))  # no --overwrite needed
    assert result.steps == 1
    frozen = train(
        [data], tmp_path / "frozen", _train_config(batch_size=1, steps=1, batch_norm="frozen")
    )
    assert frozen.steps == 1


def test_a_failed_first_start_leaves_no_run_files(tmp_path, monkeypatch):
    data, run = write_random_dataset(tmp_path / "data", n_test=0), tmp_path / "run"

    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr("hdfd_cli.steps.train.train_step", boom)
    with pytest.raises(RuntimeError):
        train([data], run, _train_config())
    assert not list(run.glob("*"))


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A 2-step run (last.pt at step 2) to be damaged and resumed to step 3."""
    root = tmp_path_factory.mktemp("stopped")
    data = write_random_dataset(root / "data", n_test=0)
    train([data], root / "run", _train_config(steps=2))
    return data, root / "run"


def _copy_run(run: Path, to: Path) -> Path:
    to.mkdir()
    for path in run.iterdir():
        (to / path.name).write_bytes(path.read_bytes())
    return to


def test_resume_with_a_truncated_config_json_uses_last_pt(stopped_run, tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    result = train([data], run, _train_config(steps=3), resume=True)
    assert result.steps == 3
    assert "using the settings saved in last.pt" in caplog.text
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 3


def test_resume_with_damaged_config_and_checkpoint_is_one_clear_error(stopped_run, tmp_path):
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    (run / "config.json").write_text('{"train": {"arch"')
    (run / "last.pt").write_bytes((run / "last.pt").read_bytes()[:100])
    with pytest.raises(InputError, match="config.json: not valid JSON.*cannot resume"):
        train([data], run, _train_config(steps=3), resume=True)


def test_resume_with_a_torn_metrics_line_drops_it(stopped_run, tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    with open(run / "metrics.jsonl", "a") as fh:
        fh.write('{"kind": "step", "st')
    train([data], run, _train_config(steps=3), resume=True)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "step"] == [1, 2, 3]
    assert "dropped 1 damaged line" in caplog.text


def test_train_resume_removes_orphaned_temp_files(stopped_run, tmp_path):
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    (run / ".last.hdfd-tmp-0badc0de0badc0de.pt").write_bytes(b"PK\x03\x04")
    train([data], run, _train_config(steps=3), resume=True)
    assert not list(run.glob(".*hdfd-tmp-*"))


def _edit_train_state(run: Path, edit) -> None:
    """Rewrite last.pt with its train_state changed by ``edit`` (a hostile or damaged one)."""
    import torch

    payload = torch.load(run / "last.pt", weights_only=True)
    edit(payload["train_state"])
    torch.save(payload, run / "last.pt")


def _set(*keys_and_value):
    *keys, value = keys_and_value

    def edit(state):
        for key in keys[:-1]:
            state = state[key]
        state[keys[-1]] = value(state[keys[-1]]) if callable(value) else value

    return edit


def _drop(key):
    return lambda state: state.pop(key)


HOSTILE_TRAIN_STATES = {
    "no optimizer": _drop("optimizer"),
    "no rng": _drop("rng"),
    "step is text": _set("step", "ten"),
    "step is negative": _set("step", -4),
    "step is fractional": _set("step", 1.5),
    "step is nan": _set("step", float("nan")),
    "loss sum is inf": _set("epoch_loss_sum", float("inf")),
    "history is not JSON": _set("history", "{"),
    "torch rng too short": _set("rng", "torch", lambda t: t[:10]),
    "torch rng floats": _set("rng", "torch", lambda t: t.float()),
    "numpy rng short": _set("rng", "numpy", ["MT19937", [1, 2, 3], 0, 0, 0.0]),
    "python rng junk": _set("rng", "python", "junk"),
    "optimizer lr is text": _set("optimizer", "param_groups", 0, "lr", "x"),
    "optimizer no groups": _set("optimizer", "param_groups", []),
    "optimizer buffer shape": _set("optimizer", "state", 0, "exp_avg", lambda t: t.flatten()[:1]),
    "optimizer buffer nan": _set("optimizer", "state", 0, "exp_avg_sq", lambda t: t * float("nan")),
    "optimizer unknown param": _set("optimizer", "state", lambda s: {**s, 999: {}}),
    "scheduler junk field": _set("scheduler", lambda s: {**s, "lr_lambdas": "x", "evil": 1}),
    "scheduler epoch text": _set("scheduler", "last_epoch", "x"),
    "scaler fields": _set("scaler", {"scale": "x"}),
}


FAST_CASES = ("no optimizer", "step is text", "torch rng too short")
"""The issue's three; the others run with the slow tests (each case is a 3-4 s start)."""


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(c, marks=() if c in FAST_CASES else pytest.mark.slow)
        for c in sorted(HOSTILE_TRAIN_STATES)
    ],
)
def test_resume_from_a_hostile_train_state_is_one_clean_error(stopped_run, tmp_path, case):
    from hdfd_cli.errors import CheckpointError

    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    _edit_train_state(run, HOSTILE_TRAIN_STATES[case])
    with pytest.raises(CheckpointError, match="training state is damaged") as info:
        train([data], run, _train_config(steps=3), resume=True)
    message = str(info.value)
    assert "\n" not in message and "last.pt" in message and "--overwrite" in message


@pytest.mark.slow  # a train process: 10-40 s on a shared 2-core machine
def test_resume_from_a_hostile_train_state_via_the_cli_prints_one_line(stopped_run, tmp_path):
    import subprocess

    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    _edit_train_state(run, _set("step", "ten"))
    config = _train_config(steps=3)
    args = [
        *("--arch", config.arch, "--preset", config.preset, "--steps", "3"),
        *("--batch-size", "2", "--patch", "64x64", "--stride", "64", "--workers", "0"),
        *("--save-every", "1", "--log-every", "1", "--precision", "fp32", "--device", "cpu"),
    ]
    result = subprocess.run(
        [sys.executable, "-m", "hdfd_cli", "-q", "train", str(data), "--out", str(run), *args]
        + ["--resume"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 1, result.stderr
    assert result.stderr.count("\n") == 1 and "step is str" in result.stderr


def test_a_full_disk_during_a_checkpoint_save_leaves_the_old_file(tmp_path, monkeypatch):
    import errno

    import torch

    from hdfd_cli.errors import CheckpointError
    from hdfd_cli.models import build_model
    from hdfd_cli.models.checkpoint import save_checkpoint

    model = build_model("fusion", "tiny")
    for name in ("m.pt", "m.safetensors"):
        path = save_checkpoint(tmp_path / name, model, "fusion", model.config)
        before = path.read_bytes()

        def full(payload, fh, *args, **kwargs):
            fh.write(b"PK\x03\x04" + bytes(1000))  # part of it, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(torch, "save", full)
        if name.endswith(".safetensors"):
            monkeypatch.setattr("builtins.open", _full_disk_open(open))
        with pytest.raises(CheckpointError, match="No space left on device") as info:
            save_checkpoint(path, model, "fusion", model.config)
        monkeypatch.undo()
        assert "\n" not in str(info.value) and "nothing was written" in str(info.value)
        assert path.read_bytes() == before
        assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
            n for n in ("m.pt", "m.safetensors") if (tmp_path / n).exists()
        )


def _full_disk_open(real_open):
    """``open`` whose binary write handles fail with ENOSPC after a few bytes."""
    import errno

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            self.fh.write(data[:100])
            raise OSError(errno.ENOSPC, "No space left on device")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

    def fake(file, mode="r", *args, **kwargs):
        fh = real_open(file, mode, *args, **kwargs)
        return Full(fh) if "w" in mode and "b" in mode else fh

    return fake


@pytest.mark.slow  # a train process: 10-40 s on a shared 2-core machine
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE semantics")
def test_train_on_a_full_disk_prints_one_line_and_leaves_no_checkpoint(tmp_path):
    """The real writer under a file-size limit (EFBIG, as a full disk gives ENOSPC): torch's
    own writer would raise a RuntimeError ("unexpected pos") with a traceback."""
    import resource
    import signal
    import subprocess

    data, run = write_random_dataset(tmp_path / "data", n_test=0), tmp_path / "run"

    def limit_file_size():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    args = [
        *("--arch", "fusion", "--preset", "tiny", "--steps", "2", "--batch-size", "2"),
        *("--patch", "64x64", "--stride", "64", "--workers", "0", "--save-every", "1"),
        *("--precision", "fp32", "--device", "cpu"),
    ]
    result = subprocess.run(
        [sys.executable, "-m", "hdfd_cli", "-q", "train", str(data), "--out", str(run), *args],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit_file_size,
    )
    assert result.returncode == 1, result.stderr
    assert result.stderr.count("\n") == 1 and "could not write the checkpoint" in result.stderr
    assert not list(run.glob("*.pt")) and not list(run.glob(".*hdfd-tmp-*"))
