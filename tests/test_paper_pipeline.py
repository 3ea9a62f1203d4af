"""examples/paper: the seed-repeat rules of the Makefile and the seed table script."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PAPER = Path(__file__).resolve().parent.parent / "examples" / "paper"


def _row(method: str, mae_px: float, bad1: float = 50.0) -> dict:
    return {
        "method": method,
        "mae_px": mae_px,
        "bad_1px_pct": bad1,
        "bad_3px_pct": 10.0,
        "bad_5px_pct": 5.0,
        "seconds_per_image": 0.1,
    }


def _seed_table(tmp_path: Path, rows: list[dict]) -> subprocess.CompletedProcess:
    report = {
        "rows": rows,
        "triplets": 3,
        "policy": {"averaging": "per image, then mean over images (equal weight)"},
    }
    path = tmp_path / "seeds.json"
    path.write_text(json.dumps(report), encoding="utf-8")
    return subprocess.run(
        [sys.executable, str(PAPER / "seed_table.py"), str(path)], capture_output=True, text=True
    )


def test_seed_table_means_spreads_and_order(tmp_path):
    done = _seed_table(
        tmp_path,
        [
            _row("fusion", 2.0, bad1=40.0),
            _row("fusion-nointer", 2.1),
            _row("fusion.s1", 2.4, bad1=60.0),
            _row("fusion-nointer.s1", 2.2),
            _row("fusion.s12", 2.3),
        ],
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    nointer, fusion = lines[2], lines[3]  # nointer's mean 2.15 < fusion's 2.233
    assert nointer.startswith("| fusion-nointer | 2 | 2.150 | 0.100 | 0: 2.100, 1: 2.200 |")
    assert fusion.startswith("| fusion | 3 | 2.233 | 0.400 | 0: 2.000, 1: 2.400, 12: 2.300 |")
    assert "| 50.00 |" in fusion  # >1 px: mean of 40, 60, 50
    assert "Order of the mean MAE: fusion-nointer < fusion." in done.stdout
    assert "3 test triplets" in done.stdout


def test_seed_table_refuses_a_seed_twice(tmp_path):
    done = _seed_table(tmp_path, [_row("fusion", 2.0), _row("fusion.s0", 2.1)])
    assert done.returncode != 0 and "seed 0 of fusion twice" in done.stderr


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_makefile_seed_runs_train_each_arch_with_its_seed(tmp_path):
    done = subprocess.run(
        [
            "make",
            "-n",
            "-C",
            str(PAPER),
            f"OUT={tmp_path}",
            "SEEDS=1 7",
            "SEED_ARCHS=fusion fusion-nointer",
            "seeds",
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    trains = [line for line in done.stdout.splitlines() if " train " in line]

    def option(line: str, name: str) -> str:
        return line.split(f"--{name} ")[1].split()[0]

    seeded = {
        (option(t, "arch"), option(t, "seed"), option(t, "out")) for t in trains if "--seed" in t
    }
    assert seeded == {
        (a, s, str(tmp_path / "seeds" / f"{a}.s{s}"))
        for a in ("fusion", "fusion-nointer")
        for s in ("1", "7")
    }
    # seed 0 is Table 1's own run folder, trained once for both tables
    main_runs = {(option(t, "arch"), option(t, "out")) for t in trains if "--seed" not in t}
    assert main_runs == {(a, str(tmp_path / "runs" / a)) for a in ("fusion", "fusion-nointer")}
    assert "seed_table.py" in done.stdout


def _load_script(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, PAPER / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _BlurMeter:
    """A stand-in method: predicts 10 x mean |defocus - left| everywhere (0 without blur)."""

    name = "blur-meter"
    inputs = ("defocus", "left")

    def predict(self, images):
        import numpy as np

        level = 10.0 * float(np.abs(images["defocus"] - images["left"]).mean())
        return np.full(images["left"].shape[:2], level, np.float32)


def test_cue_ablation_replaces_one_image_and_scores_each_condition(tmp_path):
    import cv2
    import numpy as np

    from hdfd_cli import io

    cues = _load_script("cue_ablation")
    rng = np.random.default_rng(0)
    for name in ("0000", "0001"):
        left = rng.random((32, 64, 3)).astype(np.float32)
        io.write_triplet(
            tmp_path / "data" / "test" / name,
            io.Triplet(
                left=left,
                right=left,
                defocus=cv2.GaussianBlur(left, (0, 0), 2.0),
                disparity=np.full((32, 64), 3.0, np.float32),
            ),
            bits=16,
        )
    triplets = io.find_triplets([tmp_path / "data"], split="test")
    maes = cues.cue_maes(_BlurMeter(), triplets)
    assert maes["no blur"] == pytest.approx(3.0, abs=1e-6)  # predicts 0 px against 3 px
    assert maes["no parallax"] is None  # the method reads no right view
    assert abs(maes["all cues"] - 3.0) > 0.1
    lines = cues.table({"blur-meter": maes}, len(triplets))
    assert lines[2].startswith(f"| blur-meter | {maes['all cues']:.3f} | 3.000 (")
    assert lines[2].endswith("| – |")
