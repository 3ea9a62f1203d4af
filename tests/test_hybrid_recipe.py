"""examples/hybrid: the recipe Makefile (fresh seeds, resume) and the ship script's index."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

HYBRID = Path(__file__).resolve().parent.parent / "examples" / "hybrid"
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def _dry_run(tmp_path: Path, *targets: str) -> str:
    done = subprocess.run(
        ["make", "-n", "-C", str(HYBRID), f"OUT={tmp_path}", *targets],
        capture_output=True,
        text=True,
        check=True,
    )
    return done.stdout


def test_training_sets_never_share_a_seed_with_the_test_sets(tmp_path):
    text = _dry_run(tmp_path, "data", "eval")
    train_seeds = {
        int(line.split("--seed ")[1].split()[0])
        for line in text.splitlines()
        if " synth " in line and "--test 0 " in line
    }
    test_seeds = {
        int(line.split("--seed ")[1].split()[0])
        for line in text.splitlines()
        if " synth " in line and "--train 0 " in line
    }
    assert len(train_seeds) == 9 and len(test_seeds) == 5
    assert not train_seeds & test_seeds


def test_a_stopped_run_is_resumed(tmp_path):
    text = _dry_run(tmp_path, "train")
    assert "--arch hybrid" in text and "--resume" not in text and "--scale-aug 0.5:1" in text
    run = tmp_path / "runs" / "hybrid-stage1"
    run.mkdir(parents=True)
    (run / "last.pt").write_bytes(b"")
    for name in ("data",):
        for line in _dry_run(tmp_path, name).splitlines():
            if "--out " in line:
                manifest = Path(line.split("--out ")[1].split()[0]) / "manifest.json"
                manifest.parent.mkdir(parents=True, exist_ok=True)
                manifest.write_text(json.dumps({}))
    assert "--resume" in _dry_run(tmp_path, "train", "MINUTES=30")
    assert "--max-minutes 30" in _dry_run(tmp_path, "train", "MINUTES=30")


def test_stage_two_starts_the_hint_layout_from_stage_one(tmp_path):
    lines = [line for line in _dry_run(tmp_path, "train").splitlines() if " train " in line]
    stage1, stage2 = lines
    assert "--model-option stereo_hint=false" in stage1 and "--init-from" not in stage1
    assert f"--init-from {tmp_path}/runs/hybrid-stage1/last.pt" in stage2
    assert "stereo_hint" not in stage2 and f"--out {tmp_path}/runs/hybrid " in stage2


def test_saving_a_finished_run_again_adds_no_slice(tmp_path, monkeypatch):
    """The training loop saves after every slice; once the run has reached its last step,
    the saves that follow must not append empty slices to progress.json."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location("save_state", HYBRID / "save_state.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    run, state = tmp_path / "run", tmp_path / "state"
    run.mkdir()
    (run / "last.pt").write_bytes(b"weights")
    (run / "config.json").write_text(json.dumps({"train": {"log_every": 10, "batch_size": 4}}))
    record = {"kind": "step", "step": 10, "patches_per_s": 4.0}
    (run / "metrics.jsonl").write_text(json.dumps(record) + "\n")
    monkeypatch.setattr(module, "checkpoint_step", lambda path: 10)
    monkeypatch.setattr(sys, "argv", ["save_state.py", "--run", str(run), "--state", str(state)])
    for _ in range(3):
        module.main()
    progress = json.loads((state / "progress.json").read_text())
    assert progress["steps"] == 10
    assert [(s["from_step"], s["to_step"]) for s in progress["slices"]] == [(0, 10)]
    assert progress["hours"] == round(10 * 4 / 4.0 / 3600, 3)
