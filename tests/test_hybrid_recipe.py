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
