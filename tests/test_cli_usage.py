"""What a user sees around a run: usage errors exit 2, -v says what ran, completion offers
the shipped model names."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from fakes import make_triplet

from hdfd_cli.models import names

HDFD = [sys.executable, "-m", "hdfd_cli"]


def _run(args, env_extra=None, **kwargs):
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run([*HDFD, *args], capture_output=True, text=True, env=env, **kwargs)


@pytest.mark.parametrize("variable, value", [("HDFD_DEVICE", "gpu9"), ("HDFD_PRECISION", "fp8")])
def test_bad_environment_values_are_usage_errors(tmp_path, variable, value):
    make_triplet(tmp_path / "t")
    result = _run(["infer", str(tmp_path / "t"), "--out", str(tmp_path / "o")], {variable: value})
    assert result.returncode == 2, result.stderr
    assert variable in result.stderr and value in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "o").exists()


def test_verbose_names_device_precision_model_optics_and_range(tmp_path):
    make_triplet(tmp_path / "t")
    result = _run(
        [
            "-v",
            "infer",
            str(tmp_path / "t"),
            "--out",
            str(tmp_path / "o"),
            "--device",
            "cpu",
            "--precision",
            "fp32",
            "--focus-disparity",
            "10",
            "--aperture-k",
            "0.1",
        ]
    )
    assert result.returncode == 0, result.stderr
    assert "hybrid on cpu, precision fp32" in result.stderr
    line = next(li for li in result.stderr.splitlines() if "optics" in li and "disparity" in li)
    assert "command line (d_f 10.00 px, K 0.1000)" in line
    assert " px;" in line and line.rstrip().endswith(" s")
    quiet = _run(["infer", str(tmp_path / "t"), "--out", str(tmp_path / "q"), "--device", "cpu"])
    assert "hybrid on cpu" not in quiet.stderr and " px; " not in quiet.stderr  # only warnings


def test_completion_offers_the_shipped_models():
    env = {
        "COMP_WORDS": "hdfd infer --model ",
        "COMP_CWORD": "3",
        "_HDFD_COMPLETE": "bash_complete",
    }
    result = subprocess.run(
        [sys.executable, "-c", "from hdfd_cli.cli import main; main()"],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
    )
    offered = {
        line.split(",", 1)[1] for line in result.stdout.splitlines() if line.startswith("plain,")
    }
    assert set(names.shipped_model_names()) <= offered
    assert {"hybrid", "sgbm", "classical"} <= offered


def test_dot_dot_triplet_writes_inside_the_output_folder(tmp_path):
    make_triplet(tmp_path / "scene")
    (tmp_path / "scene" / "sub").mkdir()
    result = _run(
        ["--quiet", "infer", "..", "--model", "sgbm", "--out", str(tmp_path / "pred")],
        cwd=tmp_path / "scene" / "sub",
    )
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "pred" / "scene" / "disparity.pfm").is_file()
    assert (
        not list(tmp_path.glob("disparity*"))
        and not (tmp_path / "scene" / "disparity.json").exists()
    )
