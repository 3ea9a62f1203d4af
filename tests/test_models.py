"""Tests of hdfd_cli.models: shapes, gradients, ablations, counting, predict, precision, ONNX."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from hdfd_cli.errors import InputError
from hdfd_cli.models import (
    ARCH_SPECS,
    ARCHS,
    INPUTS,
    PAPER_ARCHS,
    PRESETS,
    build_model,
    count_macs,
    count_parameters,
    predict,
    preset_config,
    resolve_precision,
)
from hdfd_cli.models.export import export_onnx
from hdfd_cli.models.inference import (
    cpu_has_fast_bf16,
    disparity_maps,
    fold_batchnorm,
    pad_to_multiple,
)

SIZES = [(64, 96), (67, 101)]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_images(arch: str, height: int, width: int, batch: int = 1, seed: int = 0):
    """Random [0, 1] images for every input of an arch."""
    gen = torch.Generator().manual_seed(seed)
    return {name: torch.rand(batch, 3, height, width, generator=gen) for name in INPUTS[arch]}


def calibrate_batchnorm(model: nn.Module, arch: str, seed: int = 0) -> nn.Module:
    """Give every BN real running statistics and non-trivial affine parameters."""
    gen = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the calibration batches
            with torch.no_grad():
                m.weight.copy_(torch.rand(m.num_features, generator=gen) * 0.5 + 0.75)
                m.bias.copy_(torch.rand(m.num_features, generator=gen) * 0.2 - 0.1)
    model.train()
    with torch.no_grad():
        for k in range(2):
            model(make_images(arch, 64, 64, batch=2, seed=seed + 100 + k))
    return model.eval()


def assert_close(got: torch.Tensor, expected: torch.Tensor, rel: float = 1e-5) -> None:
    """Max abs difference within `rel` of the expected tensor's largest magnitude."""
    scale = expected.abs().max().clamp_min(1.0)
    assert (got - expected).abs().max() <= rel * scale, (got - expected).abs().max()


def tiny(arch: str, seed: int = 0) -> nn.Module:
    torch.manual_seed(seed)
    return calibrate_batchnorm(build_model(arch, "tiny"), arch, seed)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize("size", SIZES)
def test_forward_shapes_any_size(arch, size):
    model = build_model(arch, "tiny")
    outputs = disparity_maps(model(make_images(arch, *size, batch=2)))
    assert len(outputs) == ARCH_SPECS[arch].outputs
    for out in outputs:
        assert out.shape == (2, 1, *size) and out.dtype == torch.float32
        assert torch.isfinite(out).all()


def test_stacked_tensor_input_equals_dict_input():
    model = tiny("fusion")
    images = make_images("fusion", 64, 96)
    stacked = torch.cat([images[n] for n in INPUTS["fusion"]], dim=1)
    with torch.no_grad():
        a, b = model(images), model(stacked)
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_inputs_per_arch():
    assert INPUTS["dfd"] == ("defocus", "left")
    assert INPUTS["stereo"] == ("left", "right")
    for arch in ARCHS[2:]:
        assert INPUTS[arch] == ("defocus", "left", "right")
    assert set(PRESETS) >= {"paper", "small", "tiny"}


@pytest.mark.parametrize("arch", ARCHS)
def test_gradients_reach_every_parameter(arch):
    torch.manual_seed(1)
    model = build_model(arch, "tiny").train()
    with torch.no_grad():  # HybridNet's residual read-outs start at zero: wake them up
        for name, param in model.named_parameters():
            if ".residual." in name:
                param.normal_(0.0, 0.01)
    images = make_images(arch, 64, 96, batch=2, seed=1)
    target = torch.full((2, 1, 64, 96), 5.0)
    loss = sum((out - target).abs().mean() for out in disparity_maps(model(images)))
    loss.backward()
    for name, param in model.named_parameters():
        assert param.grad is not None, name
        assert param.grad.abs().sum() > 0, name


def test_interconnection_parameter_deltas_paper_preset():
    with torch.device("meta"):  # shapes only: no memory, no initialisation
        counts = {arch: count_parameters(build_model(arch)) for arch in ARCHS}
    f = preset_config("paper").features
    one_conv = f * f + f  # 1x1 conv f -> f with bias
    assert counts["fusion"] - counts["fusion-nointer"] == 4 * one_conv
    assert counts["fusion"] - counts["fusion-less"] == 2 * one_conv
    assert counts["fusion-identity"] == counts["fusion-nointer"]
    assert counts["dfd"] == counts["stereo"]
    # the targets: about 9 M per sub-network and 18 M for Fusion-Net
    assert 8.5e6 < counts["dfd"] < 9.5e6
    assert 17e6 < counts["fusion"] < 19e6


def test_ablation_parameter_names():
    names = {arch: {n for n, _ in build_model(arch, "tiny").named_parameters()} for arch in ARCHS}
    extra = names["fusion"] - names["fusion-nointer"]
    assert extra == {
        f"{side}.{k}.{p}"
        for side in ("to_dfd", "to_stereo")
        for k in (0, 1)
        for p in ("weight", "bias")
    }
    assert names["fusion"] - names["fusion-less"] == {
        f"{side}.1.{p}" for side in ("to_dfd", "to_stereo") for p in ("weight", "bias")
    }
    assert names["fusion-identity"] == names["fusion-nointer"]
    # sub-network trunks drop into Fusion-Net
    trunk = {n.removeprefix("trunk.") for n in names["dfd"] if n.startswith("trunk.")}
    assert trunk == {n.removeprefix("dfd.") for n in names["fusion"] if n.startswith("dfd.")}


def _set_interconnects(model: nn.Module, weight_fn) -> None:
    with torch.no_grad():
        for conv in [*model.to_dfd, *model.to_stereo]:
            conv.weight.copy_(weight_fn(conv.weight))
            conv.bias.zero_()


def test_ablations_behave_as_described():
    base = tiny("fusion", seed=3)
    images = make_images("fusion", 64, 96, seed=3)
    with torch.no_grad():
        eye = lambda w: torch.eye(w.shape[0]).view_as(w)  # noqa: E731
        zero = lambda w: torch.zeros_like(w)  # noqa: E731
        identity = build_model("fusion-identity", "tiny").eval()
        identity.load_state_dict(base.state_dict(), strict=False)
        _set_interconnects(base, eye)
        assert torch.allclose(base(images)[-1], identity(images)[-1], rtol=1e-4, atol=1e-3)
        nointer = build_model("fusion-nointer", "tiny").eval()
        nointer.load_state_dict(base.state_dict(), strict=False)
        _set_interconnects(base, zero)
        assert torch.equal(base(images)[-1], nointer(images)[-1])
        less = build_model("fusion-less", "tiny").eval()
        _set_interconnects(base, eye)
        with torch.no_grad():
            base.to_dfd[1].weight.zero_()
            base.to_stereo[1].weight.zero_()
        less.load_state_dict(base.state_dict(), strict=False)
        assert torch.equal(base(images)[-1], less(images)[-1])
        _set_interconnects(base, eye)  # a non-zero second pair changes the output
        assert not torch.allclose(base(images)[-1], less(images)[-1], rtol=1e-2, atol=1e-2)


def test_count_macs_single_layers():
    class Probe(nn.Module):
        input_names = ("left",)

        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 8, 3, stride=2, padding=1)
            self.deconv = nn.ConvTranspose2d(8, 4, 4, stride=2, padding=1)

        def forward(self, images):
            return [self.deconv(self.conv(images["left"]))]

    # conv: 8 * 5 * 6 outputs x 27; deconv: 8 * 5 * 6 inputs x 4 * 16
    assert count_macs(Probe(), 10, 12) == 8 * 30 * 27 + 8 * 30 * 64
    assert count_macs(Probe(), 10, 12, batch=3) == 3 * (8 * 30 * 27 + 8 * 30 * 64)


def test_count_macs_interconnection_delta():
    height, width = 67, 101
    h4, w4 = math.ceil(math.ceil(height / 2) / 2), math.ceil(math.ceil(width / 2) / 2)
    assert (h4, w4) == (17, 26)
    f = preset_config("tiny").features
    full = count_macs(build_model("fusion", "tiny"), height, width)
    none = count_macs(build_model("fusion-nointer", "tiny"), height, width)
    assert full - none == 4 * f * f * h4 * w4


def test_eval_outputs_are_deterministic():
    model = tiny("fusion", seed=4)
    images = make_images("fusion", 67, 101, seed=4)
    with torch.no_grad():
        first, second = model(images), model(images)
    assert all(torch.equal(a, b) for a, b in zip(first, second))
    assert torch.equal(predict(model, images, "fp32"), predict(model, images, "fp32"))


@pytest.mark.parametrize("arch", ["dfd", "fusion"])
def test_predict_matches_forward_with_folded_bn(arch):
    model = tiny(arch, seed=5)
    images = make_images(arch, 67, 101, batch=2, seed=5)
    with torch.no_grad():
        reference = model(images)[-1]
    got = predict(model, images, "fp32", pad_multiple=1)
    assert got.shape == (2, 1, 67, 101) and got.dtype == torch.float32
    assert_close(got, reference)


def test_predict_pads_by_replication_and_crops():
    model = tiny("stereo", seed=6)
    images = make_images("stereo", 67, 101, seed=6)
    padded = {k: pad_to_multiple(v, 64) for k, v in images.items()}
    assert padded["left"].shape[-2:] == (128, 128)
    assert torch.equal(
        padded["left"][..., 100:, :101], images["left"][..., 66:67, :].expand(-1, -1, 28, -1)
    )
    with torch.no_grad():
        reference = model(padded)[-1][..., :67, :101]
    got = predict(model, images, "fp32")  # default pad multiple = stride 64
    assert model.stride == 64
    assert_close(got, reference)


def test_predict_keeps_training_mode_and_sees_weight_updates():
    model = tiny("dfd", seed=7).train()
    images = make_images("dfd", 64, 96, seed=7)
    before = predict(model, images, "fp32")
    assert model.training
    with torch.no_grad():
        model.decoder.out.bias.add_(1.5)
    after = predict(model, images, "fp32")
    assert torch.allclose(after, before + 1.5, atol=1e-4)


def test_bf16_agrees_with_fp32():
    model = tiny("fusion", seed=8)
    images = make_images("fusion", 67, 101, seed=8)
    d32 = predict(model, images, "fp32")
    d16 = predict(model, images, "bf16")
    assert d16.dtype == torch.float32 and d16.shape == d32.shape
    spread = (d32 - d32.mean()).abs().mean()
    assert (d16 - d32).abs().mean() < 0.05 * spread


def test_fold_batchnorm_removes_bn_and_keeps_function():
    seq = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4), nn.PReLU(4))
    seq.train()
    x = torch.rand(1, 3, 9, 11)
    with torch.no_grad():
        seq(x * 2.0 + 0.5)
        seq[1].weight.fill_(1.3)
        seq[1].bias.fill_(-0.2)
    seq.eval()
    with torch.no_grad():
        expected = seq(x)
        folded = fold_batchnorm(seq)
        assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
        assert torch.allclose(folded(x), expected, atol=1e-5)


def test_resolve_precision():
    assert resolve_precision("fp32", "cpu") == "fp32"
    assert resolve_precision("bf16", "cpu") == "bf16"
    assert resolve_precision("auto", "cuda", "hybrid") == "bf16"  # verified in models.json
    assert resolve_precision("auto", "cuda") == "fp32"  # no arch named: nothing verified
    fast = "bf16" if cpu_has_fast_bf16() else "fp32"
    assert resolve_precision("auto", "cpu", "hybrid") == fast
    with pytest.raises(InputError, match="precision"):
        resolve_precision("fp16")


def test_build_and_input_errors():
    with pytest.raises(InputError, match="arch"):
        build_model("fusion-net")
    with pytest.raises(InputError, match="preset"):
        build_model("dfd", "huge")
    with pytest.raises(InputError, match="widht"):
        build_model("dfd", "tiny", widht=3)
    with pytest.raises(InputError, match="right"):
        predict(build_model("stereo", "tiny"), {"left": torch.rand(1, 3, 8, 8)})
    with pytest.raises(InputError, match="size"):
        build_model("stereo", "tiny")(
            {"left": torch.rand(1, 3, 8, 8), "right": torch.rand(1, 3, 8, 9)}
        )


def test_overrides_and_config():
    model = build_model("dfd", "tiny", stacks=1, hourglass_depth=3).eval()
    assert model.config.stacks == 1 and model.stride == 32
    assert len(model(make_images("dfd", 32, 32))) == 2
    assert dataclasses.asdict(model.config)["features"] == 16


@pytest.mark.slow
@pytest.mark.parametrize("arch", PAPER_ARCHS)
def test_onnx_export_every_arch(tmp_path, arch):
    """Every arch exports; the graph runs at another size and batch like torch does.

    Two-level hourglasses keep the trace short (the op types are those of four levels; the
    slow test exports the full depth).
    """
    onnx = pytest.importorskip("onnx")
    from onnx.reference import ReferenceEvaluator

    torch.manual_seed(9)
    model = calibrate_batchnorm(build_model(arch, "tiny", hourglass_depth=2), arch, seed=9)
    path = export_onnx(model, tmp_path / f"{arch}.onnx", height=64, width=64)
    graph = onnx.load(path)
    onnx.checker.check_model(graph)
    assert [i.name for i in graph.graph.input] == ["images"]
    if arch not in ("stereo", "fusion"):
        return  # the reference runtime is slow; the other archs use the same op types
    stacked = torch.rand(2, 3 * len(INPUTS[arch]), 48, 80)
    with torch.no_grad():
        expected = model(stacked)[-1]
    got = ReferenceEvaluator(str(path)).run(None, {"images": stacked.numpy()})[0]
    assert got.shape == (2, 1, 48, 80)
    assert_close(torch.from_numpy(got), expected, rel=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("dynamo", [False, True])
def test_onnx_export_full_depth(tmp_path, dynamo):
    """The full tiny Fusion-Net exports with both exporters (dynamo needs onnxscript)."""
    onnx = pytest.importorskip("onnx")
    if dynamo:
        pytest.importorskip("onnxscript")
    from onnx.reference import ReferenceEvaluator

    model = tiny("fusion")
    path = export_onnx(model, tmp_path / "fusion.onnx", dynamo=dynamo)
    onnx.checker.check_model(onnx.load(path))
    stacked = torch.rand(1, 9, 96, 160)
    with torch.no_grad():
        expected = model(stacked)[-1]
    got = ReferenceEvaluator(str(path)).run(None, {"images": stacked.numpy()})[0]
    assert_close(torch.from_numpy(got), expected, rel=1e-4)


def test_models_cli_json_and_table():
    import json

    from click.testing import CliRunner

    from hdfd_cli.cli.app import cli

    runner = CliRunner()
    args = ["models", "--arch", "dfd", "--arch", "fusion", "--preset", "tiny", "--size", "96x64"]
    result = runner.invoke(cli, [*args, "--format", "json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert [r["arch"] for r in rows] == ["dfd", "fusion"]
    fusion = build_model("fusion", "tiny")
    assert rows[1]["parameters"] == count_parameters(fusion)
    assert rows[1]["padded_size"] == "128x64" and rows[1]["outputs"] == 5
    assert rows[1]["macs"] == count_macs(fusion, 64, 128)
    table = runner.invoke(cli, args)
    assert table.exit_code == 0 and "fusion" in table.stdout and "128x64" in table.stdout
    assert runner.invoke(cli, ["models", "--preset", "huge"]).exit_code == 2
    assert runner.invoke(cli, ["models", "--size", "big"]).exit_code == 2
