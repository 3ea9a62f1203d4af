"""HybridNet's SGBM hint (votes, gate), the layout switch, and starting a run from an older
layout's checkpoint (`checkpoint.warm_start`, `train --init-from`, `--model-option`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from hdfd_cli.cli import app as cli
from hdfd_cli.errors import HdfdError
from hdfd_cli.models import build_model
from hdfd_cli.models.checkpoint import load_checkpoint, save_checkpoint, warm_start
from hdfd_cli.models.hybrid import GatedRefinement, StereoHint, hint_volume, stereo_hint

pytestmark = pytest.mark.usefixtures("one_torch_thread")
IMAGES = ("defocus", "left", "right")


def _shifted_pair(shift_px: int, h: int = 96, w: int = 192, seed: int = 0):
    """A textured (1, 3, h, w) left view and its right view, where every pixel lies
    ``shift_px`` further left."""
    rng = np.random.default_rng(seed)
    wide = rng.random((3, h, w + shift_px)).astype(np.float32)
    wide = torch.from_numpy(wide)[None]
    wide = torch.nn.functional.avg_pool2d(wide, 3, stride=1, padding=1)  # SGBM-friendly texture
    return wide[..., :w], wide[..., shift_px:]


def test_the_hint_finds_a_known_shift_and_votes_for_its_hypothesis():
    left, right = _shifted_pair(12)
    hint = stereo_hint(left, right, max_disparity_px=64)
    valid = hint.valid[0, 0] > 0
    assert valid[:, 40:].float().mean() > 0.9
    inner = hint.disparity_px[0, 0, :, 40:][valid[:, 40:]]
    assert float(((inner - 12.0).abs() < 0.25).float().mean()) > 0.95
    votes = hint_volume(hint, hypotheses=17)[0, 0]  # (D, h/4, w/4)
    assert votes.shape == (17, 24, 48)
    assert int(votes[:, :, 12:].sum(dim=(1, 2)).argmax()) == 3  # 12 px = hypothesis 3


def test_the_gate_takes_the_hint_only_where_it_is_valid_and_trusted():
    refine = GatedRefinement(c_guide=2, channels=4, dilations=(1,))
    disparity = torch.full((1, 1, 8, 8), 10.0)
    hint = torch.full((1, 1, 8, 8), 20.0)
    valid = torch.zeros(1, 1, 8, 8)
    valid[..., :4] = 1.0
    guide = torch.zeros(1, 2, 8, 8)
    with torch.no_grad():
        refine.gate.bias.fill_(30.0)  # trust fully
        out = refine(disparity, guide, hint, valid)
    assert torch.allclose(out[..., :4], hint[..., :4])
    assert torch.allclose(out[..., 4:], disparity[..., 4:])
    with torch.no_grad():
        refine.gate.bias.fill_(-30.0)
        assert torch.allclose(refine(disparity, guide, hint, valid), disparity)


def test_hint_volume_ignores_invalid_pixels():
    hint = StereoHint(torch.full((1, 1, 8, 8), 8.0), torch.zeros(1, 1, 8, 8))
    assert float(hint_volume(hint, 5).abs().sum()) == 0.0


def _inputs(seed: int = 1) -> dict[str, torch.Tensor]:
    left, right = _shifted_pair(9, h=64, w=128, seed=seed)
    return {"defocus": left.clone(), "left": left, "right": right}


OPTICS = torch.tensor([[4.0, 0.3]])


def test_warm_start_from_the_layout_without_hint_computes_the_same(tmp_path):
    torch.manual_seed(0)
    old = build_model("hybrid", "tiny", stereo_hint=False).eval()
    path = save_checkpoint(tmp_path / "old.pt", old, "hybrid", old.config)
    new = build_model("hybrid", "tiny").eval()
    assert new.config.stereo_hint
    report = warm_start(new, path)
    assert report["widened"] == [
        "aggregation.enter.0.weight",
        "refine_half.enter.0.weight",
        "refine_full.enter.0.weight",
    ]
    assert report["fresh"] == ["refine_full.gate.weight", "refine_full.gate.bias"]
    assert not report["dropped"] and len(report["copied"]) > 40
    with torch.no_grad():
        new.refine_full.gate.bias.fill_(-40.0)  # a closed gate: the hint is used only inside
        a, b = old(_inputs(), OPTICS).disparities[-1], new(_inputs(), OPTICS).disparities[-1]
    assert torch.allclose(a, b, atol=1e-4)


def test_warm_start_refuses_another_arch(tmp_path):
    fusion = build_model("fusion", "tiny")
    path = save_checkpoint(tmp_path / "fusion.pt", fusion, "fusion", fusion.config)
    with pytest.raises(HdfdError, match="fusion checkpoint cannot start a hybrid"):
        warm_start(build_model("hybrid", "tiny"), path)


def test_a_checkpoint_from_before_the_hint_field_loads_in_its_layout(tmp_path):
    old = build_model("hybrid", "tiny", stereo_hint=False)
    config = {k: v for k, v in vars(old.config).items() if k != "stereo_hint"}
    path = save_checkpoint(tmp_path / "old.safetensors", old, "hybrid", old.config)
    payload_config = json.dumps(config)
    # rewrite the stored config as the first hybrid release wrote it (no stereo_hint key)
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as handle:
        metadata = dict(handle.metadata())
        tensors = {k: handle.get_tensor(k) for k in handle.keys()}  # noqa: SIM118
    metadata["config"] = payload_config
    save_file(tensors, str(path), metadata=metadata)
    model, info = load_checkpoint(path)
    assert "stereo_hint" not in info["config"] and model.config.stereo_hint is False


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("hintdata")
    result = CliRunner().invoke(
        cli.cli,
        [
            "-q",
            "synth",
            "--procedural",
            "--size",
            "128x64",
            "--max-disparity",
            "24",
            "--train",
            "4",
            "--test",
            "0",
            "--seed",
            "31",
            "--workers",
            "1",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    return out


def _train(data, out, *extra) -> CliRunner:
    return CliRunner().invoke(
        cli.cli,
        [
            "-q",
            "train",
            str(data / "train"),
            "--arch",
            "hybrid",
            "--preset",
            "tiny",
            "--patch",
            "128x64",
            "--batch-size",
            "2",
            "--steps",
            "2",
            "--workers",
            "0",
            "--out",
            str(out),
            *extra,
        ],
    )


def test_train_model_option_and_init_from(tiny_data, tmp_path):
    first = _train(tiny_data, tmp_path / "stage1", "--model-option", "stereo_hint=false")
    assert first.exit_code == 0, first.output
    saved = json.loads((tmp_path / "stage1" / "config.json").read_text())
    assert saved["model"]["stereo_hint"] is False
    assert saved["train"]["model_options"] == {"stereo_hint": False}
    second = _train(
        tiny_data, tmp_path / "stage2", "--init-from", str(tmp_path / "stage1" / "last.pt")
    )
    assert second.exit_code == 0, second.output
    model, _ = load_checkpoint(tmp_path / "stage2" / "last.pt")
    stage1, _ = load_checkpoint(tmp_path / "stage1" / "last.pt")
    assert model.config.stereo_hint
    weight = model.aggregation.enter[0].weight  # trained 2 steps from the widened stage-1 weight
    start = stage1.aggregation.enter[0].weight
    assert weight.shape[1] == start.shape[1] + 1
    assert torch.allclose(weight[:, :-1], start, atol=0.05)


def test_train_refuses_a_bad_model_option(tiny_data, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(
        "sys.argv",
        [
            "hdfd",
            "train",
            str(tiny_data / "train"),
            "--arch",
            "hybrid",
            "--model-option",
            "stereo_hint=maybe",
            "--out",
            str(tmp_path / "bad"),
        ],
    )
    with pytest.raises(SystemExit) as info:
        cli.main()
    err = capsys.readouterr().err.strip()
    assert info.value.code == 1 and "\n" not in err
    assert err == "hdfd: error: model option stereo_hint='maybe': expected a bool like True"
    assert not (tmp_path / "bad" / "config.json").exists()
