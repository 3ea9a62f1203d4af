"""Real SIGKILLs: `hdfd synth`, `train` and `infer` killed at seeded random points, resumed.

Each command runs once uninterrupted (the reference), then again in a fresh folder killed
with SIGKILL (no Python cleanup runs: no `finally`, no atexit) at seeded random points of its
work (synth twice, train and infer once each), then resumed to the end. The result must
equal the reference: the same bytes for synth and infer (infer's sidecar holds the wall
time, so its other fields), the same tensors and metrics records for train; and no
temporary file or lock may be left.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from hdfd_cli.io import Triplet, write_triplet
from hdfd_cli.lock import LOCK_NAME, ORPHAN_PATTERNS

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(15)


def _env() -> dict[str, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    env.pop("HDFD_DEBUG", None)
    return env


def _hdfd(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "hdfd_cli", "-q", *args],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _started(out: Path, proc: subprocess.Popen) -> None:
    """Wait until the command holds its output lock (imports done, work begun)."""
    while not (out / LOCK_NAME).exists() and proc.poll() is None:
        time.sleep(0.01)


def _reference(args: list[str]) -> None:
    proc = _hdfd(args)
    _, err = proc.communicate()
    assert proc.returncode == 0, err


def _killed_then_resumed(
    args: list[str], out: Path, progress, total: int, kills: int, resume: tuple[str, ...] = ()
) -> int:
    """SIGKILL the command at ``kills`` random points, then resume it to the end.

    A point is a seeded random unit of work (``progress()`` counts the units done, of
    ``total``) plus a random 0–50 ms, so the kills land inside the work whatever the load.

    Returns:
        How many kills hit a running process.
    """
    points = sorted(RNG.choice(np.arange(1, total), size=kills, replace=False).tolist())
    hits = 0
    for attempt, point in enumerate(points):
        proc = _hdfd(args if attempt == 0 else [*args, *resume])
        _started(out, proc)
        while progress() < point and proc.poll() is None:
            time.sleep(0.005)
        time.sleep(float(RNG.uniform(0.0, 0.05)))
        if proc.poll() is None:
            proc.kill()  # SIGKILL: no finally, no atexit, no flush
            hits += 1
        proc.wait()
    proc = _hdfd([*args, *resume])
    _, err = proc.communicate()
    assert proc.returncode == 0, err
    return hits


def _files(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def _no_leftovers(root: Path) -> None:
    left = [p for pattern in (*ORPHAN_PATTERNS, "*.lock") for p in root.rglob(pattern)]
    assert not left, left


def _dataset(root: Path) -> Path:
    rng = np.random.default_rng(0)
    for split, count in (("train", 3), ("test", 1)):
        for i in range(count):
            write_triplet(
                root / split / f"s{i}",
                Triplet(
                    left=rng.random((64, 128, 3), dtype=np.float32),
                    right=rng.random((64, 128, 3), dtype=np.float32),
                    defocus=rng.random((64, 128, 3), dtype=np.float32),
                    disparity=rng.uniform(2, 10, (64, 128)).astype(np.float32),
                    meta={},
                ),
            )
    return root


def test_synth_killed_and_resumed_gives_the_same_bytes(tmp_path):
    def args(out):
        return [
            "synth",
            "--procedural",
            "--size",
            "96x64",
            "--train",
            "6",
            "--test",
            "2",
            "--seed",
            "5",
            "--out",
            str(out),
        ]

    _reference(args(tmp_path / "ref"))
    run = tmp_path / "run"
    hits = _killed_then_resumed(
        args(run), run, lambda: len(list(run.glob("*/*/meta.json"))), total=8, kills=2
    )
    assert hits >= 1
    assert _files(run) == _files(tmp_path / "ref")
    _no_leftovers(run)


TRAIN = [
    "--arch",
    "fusion",
    "--preset",
    "tiny",
    "--patch",
    "64x64",
    "--stride",
    "64",
    "--batch-size",
    "2",
    "--steps",
    "6",
    "--workers",
    "0",
    "--save-every",
    "1",
    "--log-every",
    "1",
    "--precision",
    "fp32",
    "--device",
    "cpu",
    "--val-every",
    "1",
]


def _records(run: Path) -> list[dict]:
    timing = {"patches_per_s"}
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in timing} for r in records]


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["state_dict"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Reference run and killed/resumed run of the same training (shared by infer)."""
    root = tmp_path_factory.mktemp("crash-train")
    data = _dataset(root / "data")
    _reference(["train", str(data), "--out", str(root / "ref"), *TRAIN])
    run = root / "run"

    def steps_done() -> int:
        with contextlib.suppress(FileNotFoundError):
            return (run / "metrics.jsonl").read_text().count('"kind": "step"')
        return 0

    hits = _killed_then_resumed(
        ["train", str(data), "--out", str(run), *TRAIN],
        run,
        steps_done,
        total=6,
        kills=1,
        resume=("--resume",),
    )
    return data, root / "ref", run, hits


def test_train_killed_and_resumed_gives_the_same_tensors(trained):
    _, ref, run, kills = trained
    assert kills >= 1
    for name in ("last.pt", "best.pt"):
        want, got = _tensors(ref / name), _tensors(run / name)
        assert want.keys() == got.keys()
        for key in want:
            assert torch.equal(want[key], got[key]), (name, key)
    assert _records(run) == _records(ref)
    _no_leftovers(run)


def test_infer_killed_and_resumed_gives_the_same_bytes(trained, tmp_path):
    data, ref_run, _, _ = trained
    for i in range(1, 6):  # more triplets: something to interrupt
        write_triplet(
            tmp_path / "in" / f"t{i}",
            Triplet(
                left=np.full((64, 128, 3), i / 8, np.float32),
                right=np.full((64, 128, 3), i / 9, np.float32),
                defocus=np.full((64, 128, 3), i / 10, np.float32),
                meta={},
            ),
        )

    def args(out):
        return [
            "infer",
            str(data / "test"),
            str(tmp_path / "in"),
            "--model",
            str(ref_run / "best.pt"),
            "--device",
            "cpu",
            "--precision",
            "fp32",
            "--batch-size",
            "1",
            "--workers",
            "1",
            "--out",
            str(out),
        ]

    _reference(args(tmp_path / "ref"))
    run = tmp_path / "run"
    hits = _killed_then_resumed(
        args(run), run, lambda: len(list(run.glob("*/disparity.json"))), total=6, kills=1
    )
    assert hits >= 1
    want, got = _files(tmp_path / "ref"), _files(run)
    assert want.keys() == got.keys()
    for name in want:
        if name.endswith("disparity.json"):
            a, b = json.loads(want[name]), json.loads(got[name])
            a.pop("time"), b.pop("time")  # wall time and date
            assert a == b, name
        else:
            assert want[name] == got[name], name
    _no_leftovers(tmp_path / "run")
