"""Every arch in every precision and memory layout, forced on any CPU.

bf16 runs everywhere (emulated, slowly, without AMX / AVX512-BF16), so these tests never pass
only because the CPU lacks a feature: the bf16 inference copy, bf16 autocast training with
channels_last weights (4-D and, for HybridNet's Conv3d, 5-D), and the `auto` policy.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from fakes import tiny_train_config, write_shifted_dataset

from hdfd_cli.cli import app as cli
from hdfd_cli.models import ARCHS, INPUTS, build_model, inference, names, predict, resolve_precision
from hdfd_cli.models.inference import prepare_inference_model, to_channels_last

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _images(arch: str, height: int = 64, width: int = 96, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    images = {n: torch.rand(1, 3, height, width, generator=gen) for n in INPUTS[arch]}
    return images


def _settings(arch: str) -> dict:
    """HybridNet's run-time inputs: optics given, a 24 px range."""
    if arch == "hybrid":
        return {"optics": torch.tensor([[8.0, 0.2]]), "search_range_px": 24.0}
    return {}


def _small(arch: str) -> torch.nn.Module:
    return build_model(arch, "tiny").eval()


@pytest.mark.parametrize("arch", ARCHS)
def test_bf16_inference_runs_and_tracks_fp32(arch):
    torch.manual_seed(0)
    model = _small(arch)
    images = _images(arch)
    fp32 = predict(model, images, precision="fp32", **_settings(arch))
    bf16 = predict(model, images, precision="bf16", **_settings(arch))
    assert bf16.dtype == torch.float32 and bf16.shape == fp32.shape == (1, 1, 64, 96)
    assert torch.isfinite(bf16).all()
    scale = float(fp32.abs().max().clamp_min(1.0))
    assert float((bf16 - fp32).abs().mean()) <= 0.05 * scale


def test_bf16_copy_keeps_hybrid_readouts_and_measurements_in_fp32():
    model = _small("hybrid")
    prepared = prepare_inference_model(model, "bf16", "cpu")
    dtypes = {name: p.dtype for name, p in prepared.named_parameters()}
    readouts = [n for n in dtypes if n.rsplit(".", 2)[-2] in model.readout_names]
    assert readouts and all(dtypes[n] == torch.float32 for n in readouts)
    assert dtypes["extractor.stem.0.0.weight"] == torch.bfloat16
    # the blur evidence measures fp32 images even when an autocast region is open
    left, defocus = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
    from hdfd_cli.models.hybrid import blur_evidence

    with torch.autocast("cpu", dtype=torch.bfloat16):
        evidence = blur_evidence(left, defocus)
    assert evidence.log_error.dtype == torch.float32


@pytest.mark.quality
def test_shipped_hybrid_in_bf16_agrees_with_fp32():
    from hdfd_cli.methods.model import resolve_model

    rng = np.random.default_rng(1)
    base = rng.random((96, 160, 3), dtype=np.float32)
    right = np.roll(base, -6, axis=1)
    images = {"left": base, "right": right, "defocus": base, "optics": np.array([6.0, 0.1])}
    out = {
        p: resolve_model("hybrid", device="cpu", precision=p).predict(images)
        for p in ("fp32", "bf16")
    }
    assert np.isfinite(out["bf16"]).all()
    assert abs(float(np.abs(out["bf16"] - 6).mean()) - float(np.abs(out["fp32"] - 6).mean())) < 0.1


def test_channels_last_conversion_covers_conv3d():
    model = to_channels_last(build_model("hybrid", "tiny"))
    five = [p for p in model.parameters() if p.dim() == 5]
    four = [p for p in model.parameters() if p.dim() == 4]
    assert five and all(p.is_contiguous(memory_format=torch.channels_last_3d) for p in five)
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in four)


@pytest.mark.parametrize("arch", ["dfd", "fusion", "hybrid"])
def test_bf16_autocast_training_step_every_family(arch, tmp_path):
    from hdfd_cli.steps.train import train

    write_shifted_dataset(tmp_path / "data", {"focus_disparity_px": 3.0, "K": 0.1})
    config = tiny_train_config(arch=arch, precision="bf16", val_limit=1)
    result = train([tmp_path / "data"], tmp_path / "run", config)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["precision"] == "bf16" and math.isfinite(result.train_loss)


def test_auto_picks_bf16_only_for_verified_archs_on_fast_devices(monkeypatch):
    monkeypatch.setattr(inference, "bf16_verified_archs", lambda: frozenset({"fusion"}))
    monkeypatch.setattr(inference, "cpu_has_fast_bf16", lambda: True)
    assert resolve_precision("auto", "cpu", "fusion") == "bf16"
    assert resolve_precision("auto", "cpu", "hybrid") == "fp32"
    assert resolve_precision("auto", "cpu") == "fp32"
    assert resolve_precision("auto", "cuda", "hybrid") == "fp32"
    assert resolve_precision("auto", "cuda", "fusion") == "bf16"
    assert resolve_precision("bf16", "cpu", "hybrid") == "bf16"
    monkeypatch.setattr(inference, "cpu_has_fast_bf16", lambda: False)
    assert resolve_precision("auto", "cpu", "fusion") == "fp32"


def test_verified_archs_need_a_record_for_the_shipped_weights(tmp_path, monkeypatch):
    index = {
        "a": {"arch": "fusion", "sha256": "x", "bf16": {"agrees": True, "sha256": "x"}},
        "b": {"arch": "dfd", "sha256": "new", "bf16": {"agrees": True, "sha256": "old"}},
        "c": {"arch": "stereo", "sha256": "y", "bf16": {"agrees": False, "sha256": "y"}},
        "d": {"arch": "hybrid", "sha256": "z"},
    }
    path = tmp_path / "models.json"
    path.write_text(json.dumps(index))
    monkeypatch.setattr(names, "SHIPPED_INDEX", path)
    names.bf16_verified_archs.cache_clear()
    try:
        assert names.bf16_verified_archs() == frozenset({"fusion"})
    finally:
        names.bf16_verified_archs.cache_clear()


def test_shipped_index_records_bf16_for_every_model():
    entries = json.loads(names.SHIPPED_INDEX.read_text())
    for name, entry in entries.items():
        record = entry.get("bf16")
        assert record is not None, f"{name}: no bf16 record (bench/bf16_agreement.py --record)"
        assert record["sha256"] == entry["sha256"], f"{name}: bf16 record of other weights"


def test_an_unanticipated_error_is_one_line_without_traceback(capsys):
    def broken() -> None:
        raise RuntimeError("Input type (float) and bias type (c10::BFloat16)\nsecond line")

    with pytest.raises(SystemExit) as exit_info:
        cli.run_guarded(broken, "hdfd")
    assert exit_info.value.code == cli.INTERNAL_ERROR_EXIT
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "RuntimeError" in err and "--debug" in err and "second line" not in err


def test_a_failed_train_start_leaves_no_run_folder(tmp_path):
    from click.testing import CliRunner

    (tmp_path / "data" / "train").mkdir(parents=True)
    run = tmp_path / "runs" / "new"
    result = CliRunner().invoke(
        cli.cli,
        [
            "-q",
            "train",
            str(tmp_path / "data"),
            "--out",
            str(run),
            "--arch",
            "dfd",
            "--preset",
            "tiny",
        ],
    )
    assert result.exit_code != 0
    assert not run.exists()
