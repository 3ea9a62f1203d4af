"""infer/evaluate with real (tiny, untrained) checkpoints from the models engineer's API."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from fakes import make_triplet

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import CheckpointError, InputError
from hdfd_cli.methods import model as methods
from hdfd_cli.models import build_model, predict
from hdfd_cli.models.checkpoint import save_checkpoint
from hdfd_cli.steps import infer, report

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_checkpoint(path, arch, seed=0):
    torch.manual_seed(seed)
    model = build_model(arch, preset="tiny")
    return save_checkpoint(path, model, arch, model.config)


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return {
        "fusion": tiny_checkpoint(root / "fusion.pt", "fusion"),
        "stereo": tiny_checkpoint(root / "stereo.safetensors", "stereo", seed=1),
        "dfd": tiny_checkpoint(root / "dfd.pt", "dfd", seed=2),
    }


@pytest.fixture
def triplets(tmp_path):
    return [
        make_triplet(tmp_path / "in" / f"t{i}", h=40 + 8 * (i == 2), w=72, seed=i) for i in range(3)
    ]


def test_infer_output_equals_the_model_prediction(ckpts, triplets, tmp_path):
    method = methods.resolve_model(str(ckpts["fusion"]), device="cpu", precision="fp32")
    assert method.inputs == ("defocus", "left", "right") and method.info["arch"] == "fusion"
    written = infer.infer(triplets, method, tmp_path / "out", infer.InferConfig(batch_size=2))
    assert len(written) == 12
    t = io.read_triplet(triplets[0])
    images = {n: torch.from_numpy(t.image(n)).permute(2, 0, 1)[None] for n in method.inputs}
    want = predict(method.model, images, precision="fp32")[0, 0].numpy()
    got = io.read_pfm(tmp_path / "out" / "t0" / "disparity.pfm")
    scale = float(np.abs(want).max())  # untrained nets give large values: compare to scale
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-4 * scale)
    side = io.read_json(tmp_path / "out" / "t0" / "disparity.json")
    assert side["model"]["arch"] == "fusion" and side["precision"] == "fp32"
    assert side["model"]["sha256"] == method.sha256 and side["time"]["batch_size"] == 2
    # batching does not change the numbers
    single = infer.infer(triplets, method, tmp_path / "one", infer.InferConfig(batch_size=1))
    for a, b in zip(written, single):
        if a.suffix == ".pfm":
            np.testing.assert_allclose(io.read_pfm(a), io.read_pfm(b), rtol=0, atol=1e-4 * scale)


def test_warm_up_runs_once_per_method(ckpts, triplets, tmp_path):
    method = methods.resolve_model(str(ckpts["dfd"]), device="cpu", precision="fp32")
    sizes = []
    real = method._network_with_optics  # the network's forward, which warm-up prepares

    def recording(batch, optics=None):
        sizes.append(next(iter(batch[0].values())).shape[:2])
        return real(batch, optics)

    method._network_with_optics = recording
    config = infer.InferConfig(batch_size=1, overwrite=True)
    infer.infer(triplets, method, tmp_path / "out", config)
    infer.infer(triplets, method, tmp_path / "out", config)  # a second run: no warm-up
    side = method.model.stride
    assert sizes.count((side, side)) == 1 and method.warmed
    assert sizes.count((40, 72)) == 4 and sizes.count((48, 72)) == 2


def test_arch_decides_which_images_are_read(ckpts, tmp_path):
    no_defocus = make_triplet(tmp_path / "nd", seed=5)
    (no_defocus / "defocus.png").unlink()
    no_right = make_triplet(tmp_path / "nr", seed=6)
    (no_right / "right.png").unlink()
    stereo = methods.resolve_model(str(ckpts["stereo"]), device="cpu")
    dfd = methods.resolve_model(str(ckpts["dfd"]), device="cpu")
    assert stereo.inputs == ("left", "right") and dfd.inputs == ("defocus", "left")
    assert len(infer.infer([no_defocus], stereo, tmp_path / "o1")) == 4
    assert len(infer.infer([no_right], dfd, tmp_path / "o2")) == 4
    fusion = methods.resolve_model(str(ckpts["fusion"]), device="cpu")
    with pytest.raises(InputError, match=r"nr: missing right image, which fusion \(arch fusion"):
        infer.infer([no_right], fusion, tmp_path / "o3")
    assert not (tmp_path / "o3" / "nr").exists()


def test_bad_checkpoints_are_clear(tmp_path):
    truncated = tmp_path / "cut.pt"
    good = tiny_checkpoint(tmp_path / "good.pt", "stereo")
    truncated.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match="cut.pt"):
        methods.resolve_model(str(truncated), device="cpu")
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(CheckpointError, match="garbage.safetensors"):
        methods.resolve_model(str(garbage), device="cpu")
    with pytest.raises(InputError, match="no such checkpoint"):
        methods.resolve_model(str(tmp_path / "missing.pt"))
    (tmp_path / "weights.bin").write_bytes(b"x")
    with pytest.raises(InputError, match="not a checkpoint"):
        methods.resolve_model(str(tmp_path / "weights.bin"))
    with pytest.raises(InputError, match="unknown device"):
        methods.resolve_model(str(good), device="tpu")


def test_one_device_resolution_for_infer_and_train(monkeypatch):
    from hdfd_cli.steps import train_setup  # where training resolves its device

    assert train_setup.resolve_device is methods.resolve_device
    assert methods.resolve_device("cpu", local_rank=3) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert methods.resolve_device("auto", local_rank=1) == torch.device("cpu")
    with pytest.raises(InputError, match="CUDA is not available"):
        methods.resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert methods.resolve_device("auto", local_rank=1) == torch.device("cuda:1")
    assert methods.resolve_device("cuda") == torch.device("cuda")  # infer: no rank, no index


def test_cli_infer_prints_paths_and_maps_errors(ckpts, triplets, tmp_path, monkeypatch, capsys):
    runner = CliRunner()
    out = tmp_path / "cli-out"
    args = [
        "-q",
        "infer",
        *map(str, triplets),
        "--model",
        str(ckpts["fusion"]),
        "--out",
        str(out),
        "--precision",
        "fp32",
        "--range",
        "0:40",
    ]
    result = runner.invoke(cli.cli, args)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert len(lines) == 12 and all(__import__("os").path.isfile(p) for p in lines)
    assert runner.invoke(cli.cli, args).stdout == result.stdout  # all done: the same list
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    monkeypatch.setattr(
        "sys.argv",
        ["hdfd", "infer", str(triplets[0]), "--model", str(bad), "--out", str(tmp_path / "o")],
    )
    with pytest.raises(SystemExit) as info:
        cli.main()
    assert info.value.code == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("hdfd: error: ") and "bad.pt" in err and "\n" not in err


def test_evaluate_models_and_baseline(ckpts, tmp_path):
    root = tmp_path / "data"
    for i in range(2):
        make_triplet(root / "test" / f"{i:04d}", h=40, w=72, seed=i)
    make_triplet(root / "train" / "0000", h=40, w=72, seed=9)
    runner = CliRunner()
    result = runner.invoke(
        cli.cli,
        [
            "-q",
            "evaluate",
            str(root),
            "--model",
            str(ckpts["fusion"]),
            "--model",
            str(ckpts["stereo"]),
            "--baseline",
            "sgbm",
            "--format",
            "markdown",
            "--figure",
            str(tmp_path / "grid.png"),
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code == 0, result.output
    rows = [line for line in result.stdout.splitlines() if line.startswith("| ")][1:]
    assert [r.split("|")[1].strip() for r in rows] == ["fusion", "stereo", "sgbm"]
    grid = io.read_png(tmp_path / "grid.png")
    # defocus, left, right, ground truth, then (disparity, error) for 3 methods
    assert grid.shape[1] == 10 * 240
    tall = runner.invoke(
        cli.cli,
        ["-q", "evaluate", str(root), "--baseline", "sgbm", "--device", "cpu"]
        + ["--figure", str(tmp_path / "tall.png"), "--figure-layout", "tall"],
    )
    assert tall.exit_code == 0, tall.output
    kinds = ["left", "right", "ground truth", "sgbm", "sgbm |error|"]  # what SGBM reads
    picture = io.read_png(tmp_path / "tall.png")
    assert picture.shape[1] == report.label_column_width(kinds) + 2 * 240  # 2 test triplets
    assert 5 * 133 < picture.shape[0] < 5 * 133 + 80  # 5 rows of 240x133 tiles, the legend


def test_cli_infer_reads_a_dslr_raw_triplet(ckpts, tmp_path):
    from dng import bayer, write_dng

    folder = tmp_path / "raw" / "scene"
    folder.mkdir(parents=True)
    for name, counts in (
        ("left", (1000, 2000, 1400)),
        ("right", (900, 1900, 1300)),
        ("defocus", (1100, 2100, 1500)),
    ):
        write_dng(folder / f"{name}.dng", bayer(counts, height=70, width=90))
    result = CliRunner().invoke(
        cli.cli,
        [
            "-q",
            "infer",
            str(folder),
            "--model",
            str(ckpts["fusion"]),
            "--out",
            str(tmp_path / "out"),
            "--precision",
            "fp32",
        ],
    )
    assert result.exit_code == 0, result.output
    disparity = io.read_pfm(tmp_path / "out" / "scene" / "disparity.pfm")
    assert disparity.shape == (70, 90) and np.isfinite(disparity).all()
