"""Shipped models (hdfd_cli/pretrained): name resolution, loading, running, and errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import InputError
from hdfd_cli.methods import model as methods
from hdfd_cli.models import INPUTS, build_model
from hdfd_cli.models.checkpoint import save_checkpoint
from hdfd_cli.steps import infer as infer_lib

NAMES = ("dfd", "stereo", "fusion")


def _triplet(path, seed: int = 0, height: int = 64, width: int = 128):
    """A small generated triplet: textured left, right shifted by 4 px, a blurred copy."""
    rng = np.random.default_rng(seed)
    left = rng.random((height, width + 4, 3), dtype=np.float32)
    right = left[:, 4:]  # x_right = x_left - 4 -> constant disparity 4 px
    left = left[:, :width]
    defocus = (left + np.roll(left, 1, axis=1) + np.roll(left, 1, axis=0)) / 3
    disparity = np.full((height, width), 4.0, np.float32)
    io.write_triplet(
        path,
        io.Triplet(
            left=left,
            right=np.ascontiguousarray(right),
            defocus=defocus.astype(np.float32),
            disparity=disparity,
            meta={"generated": "test_pretrained"},
        ),
    )
    return path


def test_index_lists_the_three_models_with_metrics_and_size():
    models = methods.shipped_models()
    assert set(NAMES) <= set(models)
    total = 0
    for name in NAMES:
        entry = models[name]
        path = methods.PRETRAINED_DIR / entry["file"]
        assert path.suffix == ".safetensors" and path.stat().st_size == entry["bytes"]
        assert entry["arch"] == name
        assert np.isfinite(entry["test_metrics"]["mae_px"])
        total += path.stat().st_size
    assert total <= 20 * 2**20


@pytest.mark.parametrize("name", NAMES)
def test_shipped_name_loads_and_runs(tmp_path, name):
    method = methods.resolve_model(name, device="cpu", precision="fp32")
    assert method.name == name and method.info["arch"] == name
    assert method.inputs == tuple(INPUTS[name])
    _triplet(tmp_path / "t" / "0000")
    written = infer_lib.infer(
        [tmp_path / "t"], method, tmp_path / "out", infer_lib.InferConfig(workers=1), progress=False
    )
    pfm = next(p for p in written if p.name == "disparity.pfm")
    disparity = io.read_pfm(pfm)
    assert disparity.shape == (64, 128) and np.isfinite(disparity).all()
    assert io.read_json(pfm.with_name("disparity.json"))["model"]["source"] == name


def test_unknown_name_lists_the_shipped_names():
    with pytest.raises(InputError, match=r"nosuch: .*shipped: dfd, fusion, hybrid, stereo"):
        methods.resolve_model("nosuch", device="cpu")


def test_paths_still_resolve_and_best_pt_is_named_after_its_run(tmp_path):
    torch.manual_seed(0)
    model = build_model("stereo", preset="tiny")
    run = tmp_path / "stereo-run"
    run.mkdir()
    save_checkpoint(run / "best.pt", model, "stereo", model.config)
    method = methods.resolve_model(str(run / "best.pt"), device="cpu")
    assert method.name == "stereo-run" and method.info["arch"] == "stereo"
    with pytest.raises(InputError, match="no such checkpoint file"):
        methods.resolve_model(str(tmp_path / "missing.pt"), device="cpu")


def test_infer_cli_uses_shipped_hybrid_by_default(tmp_path):
    _triplet(tmp_path / "t" / "0000")
    result = CliRunner().invoke(
        cli.cli,
        [
            "-q",
            "infer",
            str(tmp_path / "t"),
            "--out",
            str(tmp_path / "out"),
            "--device",
            "cpu",
            "--workers",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    sidecar = io.read_json(tmp_path / "out" / "0000" / "disparity.json")
    assert sidecar["model"]["source"] == "hybrid" and sidecar["model"]["arch"] == "hybrid"


def test_evaluate_labels_tell_a_run_from_the_shipped_model(tmp_path):
    import shutil

    _triplet(tmp_path / "data" / "test" / "0000", height=32, width=64)
    io.write_pfm(
        tmp_path / "data" / "test" / "0000" / "disparity.pfm", np.full((32, 64), 4.0, np.float32)
    )
    run = tmp_path / "runs" / "dfd"
    run.mkdir(parents=True)
    shutil.copy(methods.PRETRAINED_DIR / "dfd.safetensors", run / "best.safetensors")
    ckpt = str(run / "best.safetensors")
    both = [methods.resolve_model(ckpt, device="cpu"), methods.resolve_model("dfd", "cpu")]
    assert [m.name for m in both] == ["dfd", "dfd"]  # each alone: run folder, shipped name
    assert [m.name for m in methods.distinct_names(both)] == [ckpt, "dfd (shipped)"]
    twice = methods.distinct_names([both[1], both[1]])
    assert [m.name for m in twice] == ["dfd (shipped)", "dfd (shipped)#2"]
    labelled = methods.resolve_model(ckpt, "cpu", label="dfd")
    assert [m.name for m in methods.distinct_names([labelled, both[1]])] == [
        "dfd",
        "dfd (shipped)",
    ]  # a label the user gave is kept

    runner = CliRunner()
    args = [
        "-q",
        "evaluate",
        str(tmp_path / "data"),
        "--model",
        ckpt,
        "--model",
        "dfd",
        "--device",
        "cpu",
        "--format",
        "csv",
    ]
    result = runner.invoke(cli.cli, [*args, "--label", "mine", "--label", "shipped"])
    assert result.exit_code == 0, result.output
    assert [r.split(",")[0] for r in result.stdout.splitlines()[1:]] == ["mine", "shipped"]
    assert runner.invoke(cli.cli, [*args, "--label", "one"]).exit_code == 2
