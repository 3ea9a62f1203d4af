"""`hdfd infer` in pipelines: streamed paths, honest reruns, --keep-going, globs, env vars."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from fakes import make_triplet

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import IncompleteRunError
from hdfd_cli.methods import baselines
from hdfd_cli.steps import infer

CLI_PAGE = Path(__file__).resolve().parents[1] / "docs" / "cli.md"  # lists HDFD_*


@pytest.fixture
def ten(tmp_path):
    """Ten small triplets under one parent folder."""
    root = tmp_path / "data"
    for i in range(10):
        make_triplet(root / f"{i:04d}", h=32, w=64, seed=i)
    return root


@dataclass
class _Result:
    exit_code: int
    stdout: str
    stderr: str


@pytest.fixture
def hdfd(monkeypatch, capsys):
    """Run the console entry point (exit codes and error lines as a user sees them)."""

    def run(*args, env=None):
        with monkeypatch.context() as patch:
            for name, value in (env or {}).items():
                patch.setenv(name, value)
            patch.setattr(sys, "argv", ["hdfd", "-q", *map(str, args)])
            with pytest.raises(SystemExit) as info:
                cli.main()
        captured = capsys.readouterr()
        return _Result(info.value.code, captured.out, captured.err)

    return run


def test_rerun_prints_the_same_paths(ten, tmp_path, hdfd):
    out = tmp_path / "out"
    first = hdfd("infer", ten, "--out", out)
    assert first.exit_code == 0, first.output
    lines = first.stdout.splitlines()
    assert len(lines) == 10 * len(infer.OUTPUT_FILES)
    assert all(Path(line).is_file() for line in lines)
    again = hdfd("infer", ten, "--out", out)  # everything skipped
    assert again.exit_code == 0 and sorted(again.stdout.splitlines()) == sorted(lines)
    (out / "0003" / infer.SIDECAR).unlink()  # one triplet unfinished: redone, same list
    third = hdfd("infer", ten, "--out", out)
    assert sorted(third.stdout.splitlines()) == sorted(lines)


def test_each_triplet_is_reported_as_soon_as_it_is_written(tmp_path):
    triplets = [make_triplet(tmp_path / "in" / f"{i:04d}", h=32, w=64, seed=i) for i in range(7)]
    events: list[tuple[str, str]] = []
    sgbm = baselines.SGBMBaseline(max_disparity_px=30.0)

    class Recording:
        name, inputs = "recording", sgbm.inputs

        def describe(self):
            return sgbm.describe()

        def predict(self, images):
            events.append(("predict", ""))
            time.sleep(0.02)
            return sgbm.predict(images)

    def on_triplet(outcome):
        assert all(p.is_file() for p in outcome.files)  # written before it is reported
        events.append(("report", outcome.triplet.name))

    config = infer.InferConfig(batch_size=1, workers=1)
    infer.infer(triplets, Recording(), tmp_path / "out", config, on_triplet=on_triplet)
    last_predict = max(i for i, (kind, _) in enumerate(events) if kind == "predict")
    first_report = events.index(("report", "0000"))
    assert first_report < last_predict  # not held back until the end of the run
    assert sorted(name for kind, name in events if kind == "report") == [t.name for t in triplets]


@pytest.mark.slow
def test_keep_going_past_a_broken_triplet(ten, tmp_path, hdfd):
    broken = ten / "0006"
    (broken / "left.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)  # undecodable
    result = hdfd("infer", ten, "--out", tmp_path / "out", "--keep-going")
    assert result.exit_code == 1
    done = {Path(line).parent.name for line in result.stdout.splitlines()}
    assert done == {f"{i:04d}" for i in range(10)} - {"0006"}
    assert len(result.stdout.splitlines()) == 9 * len(infer.OUTPUT_FILES)
    naming = [line for line in result.stderr.splitlines() if "0006" in line]
    assert len(naming) == 1 and "left.png" in naming[0]
    assert "1 of 10 triplets failed" in result.stderr.splitlines()[-1]
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out" / "0006").exists()

    stops = hdfd("infer", ten, "--out", tmp_path / "stop")  # without: the first error ends it
    assert stops.exit_code == 1 and "0006" in stops.stderr and "failed" not in stops.stderr


def test_keep_going_in_the_library_counts_inputs_missing_up_front(ten, tmp_path):
    (ten / "0002" / "right.png").unlink()
    seen = []
    config = infer.InferConfig(keep_going=True)
    with pytest.raises(IncompleteRunError, match="1 of 10 triplets failed") as info:
        infer.infer(
            [ten], baselines.SGBMBaseline(30.0), tmp_path / "out", config, on_triplet=seen.append
        )
    assert [f.name for f, _ in info.value.failed] == ["0002"]
    assert "missing right image" in info.value.failed[0][1]
    assert sum(1 for o in seen if o.files) == 9


def test_quoted_globs_are_expanded(ten, tmp_path, hdfd):
    result = hdfd("infer", str(ten / "000[1-3]"), "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    assert {Path(line).parent.name for line in result.stdout.splitlines()} == {
        "0001",
        "0002",
        "0003",
    }
    result = hdfd("infer", str(ten / "nothing*"), "--out", tmp_path / "out")
    assert result.exit_code == 1 and "matches this pattern" in result.stderr
    assert io.expand_globs([ten / "0004"]) == [ten / "0004"]


@pytest.mark.slow
def test_environment_variables(ten, tmp_path, hdfd):
    one = ten / "0000"
    ok = hdfd(
        "infer",
        one,
        "--out",
        tmp_path / "env",
        env={
            "HDFD_MODEL": "stereo",
            "HDFD_DEVICE": "cpu",
            "HDFD_PRECISION": "fp32",
            "HDFD_WORKERS": "1",
        },
    )
    assert ok.exit_code == 0, ok.stderr
    side = io.read_json(tmp_path / "env" / "0000" / infer.SIDECAR)
    assert side["model"]["source"] == "stereo" and side["precision"] == "fp32"
    flag_wins = hdfd(
        "infer", one, "--out", tmp_path / "flag", "--model", "dfd", env={"HDFD_MODEL": "stereo"}
    )
    assert io.read_json(tmp_path / "flag" / "0000" / infer.SIDECAR)["model"]["arch"] == "dfd"
    assert flag_wins.exit_code == 0
    bad = hdfd("infer", one, "--out", tmp_path / "bad", env={"HDFD_DEVICE": "tpu"})
    assert bad.exit_code == 2 and "'tpu' is not auto, cpu, cuda or cuda:N" in bad.stderr
    bad = hdfd("infer", one, "--out", tmp_path / "bad", env={"HDFD_WORKERS": "0"})
    assert bad.exit_code == 2 and "HDFD_WORKERS" in bad.stderr
    old_name = hdfd(
        "infer", one, "--out", tmp_path / "old", env={"HDFD_INFER_MODEL_SPEC": "nosuch"}
    )
    assert old_name.exit_code == 0  # the undocumented internal names are gone
    page = CLI_PAGE.read_text(encoding="utf-8")
    for name in cli.ENVIRONMENT:
        assert f"`{name}`" in page
