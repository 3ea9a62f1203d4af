"""Tests of the fast layer paths in hdfd_cli.models.blocks and the frozen parameter layout.

The phase-wise transposed convolution and FastPReLU must compute what torch's layers compute
(fp32 to ~1e-5 relative, forward and backward), and no arch/preset may change its state_dict
keys or shapes (trained checkpoints must keep loading).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from hdfd_cli.models import INPUTS, blocks, build_model
from hdfd_cli.models.blocks import (
    FastPReLU,
    PhaseDeconv4x4,
    deinterleave_phases,
    interleave_phases,
    phase_conv_transpose4x4,
    set_deconv_impl,
)
from hdfd_cli.models.inference import fold_batchnorm
from hdfd_cli.models.names import PAPER_ARCHS, PAPER_PRESETS

# sha256[:16] of "key:shape" lines, number of keys, number of elements: the state_dict layout
# of every arch/preset as built by main at 1c82664 (before the fast paths). Never update these
# to make a test pass: a change here breaks every shipped or running checkpoint.
STATE_DICT_LAYOUT = {
    ("dfd", "paper"): ("3f4414a3fd29d812", 598, 8970843),
    ("dfd", "medium"): ("099163970c1df424", 598, 2262363),
    ("dfd", "small"): ("2f8a37c0b5e86fd8", 598, 575451),
    ("dfd", "tiny"): ("680865dae0cde59f", 598, 42155),
    ("stereo", "paper"): ("3f4414a3fd29d812", 598, 8970843),
    ("stereo", "medium"): ("099163970c1df424", 598, 2262363),
    ("stereo", "small"): ("2f8a37c0b5e86fd8", 598, 575451),
    ("stereo", "tiny"): ("680865dae0cde59f", 598, 42155),
    ("fusion", "paper"): ("602cea411d66c0a1", 1188, 17677491),
    ("fusion", "medium"): ("67f334d53b3ddeeb", 1188, 4458163),
    ("fusion", "small"): ("73929c0b7f9d330c", 1188, 1134003),
    ("fusion", "tiny"): ("0b68f2dfb9ab267b", 1188, 83155),
    ("fusion-nointer", "paper"): ("452ae9e882570c71", 1180, 17414323),
    ("fusion-nointer", "medium"): ("74dc851a00bea6ef", 1180, 4392115),
    ("fusion-nointer", "small"): ("2bd7a36f5b741bd8", 1180, 1117363),
    ("fusion-nointer", "tiny"): ("3cc07b7197c40c23", 1180, 82067),
    ("fusion-less", "paper"): ("621dbba954c039c6", 1184, 17545907),
    ("fusion-less", "medium"): ("6ee6fccf06732d2a", 1184, 4425139),
    ("fusion-less", "small"): ("9e99f3c38dbdd658", 1184, 1125683),
    ("fusion-less", "tiny"): ("f66b0212bf0fefc0", 1184, 82611),
    ("fusion-identity", "paper"): ("452ae9e882570c71", 1180, 17414323),
    ("fusion-identity", "medium"): ("74dc851a00bea6ef", 1180, 4392115),
    ("fusion-identity", "small"): ("2bd7a36f5b741bd8", 1180, 1117363),
    ("fusion-identity", "tiny"): ("3cc07b7197c40c23", 1180, 82067),
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(autouse=True)
def restore_deconv_impl():
    """Every test starts from "auto" and leaves the global choice as it found it."""
    before = set_deconv_impl("auto")
    yield
    set_deconv_impl(before)


@contextlib.contextmanager
def deconv_impl(impl: str):
    """Temporarily select the PhaseDeconv4x4 path."""
    before = set_deconv_impl(impl)
    try:
        yield
    finally:
        set_deconv_impl(before)


@pytest.mark.slow
def test_state_dict_layout_of_every_arch_and_preset_is_unchanged():
    assert {(a, p) for a in PAPER_ARCHS for p in PAPER_PRESETS} == set(STATE_DICT_LAYOUT)
    for (arch, preset), expected in STATE_DICT_LAYOUT.items():
        with torch.device("meta"):
            state = build_model(arch, preset).state_dict()
        text = "\n".join(f"{k}:{tuple(v.shape)}" for k, v in state.items())
        digest = hashlib.sha256(text.encode()).hexdigest()[:16]
        got = (digest, len(state), sum(v.numel() for v in state.values()))
        assert got == expected, f"{arch}/{preset}: state_dict layout changed"


@pytest.mark.parametrize("size", [(1, 1), (5, 7), (6, 3), (9, 12)])
@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
@pytest.mark.parametrize("with_bias", [False, True])
def test_phase_deconv_equals_conv_transpose2d(size, layout, with_bias):
    gen = torch.Generator().manual_seed(hash((size, with_bias)) % 2**31)
    x = torch.randn(2, 6, *size, generator=gen).contiguous(memory_format=layout)
    weight = torch.randn(6, 5, 4, 4, generator=gen)
    bias = torch.randn(5, generator=gen) if with_bias else None
    grad_out = torch.randn(2, 5, 2 * size[0], 2 * size[1], generator=gen)

    def run(fn):
        leaves = [t.clone().requires_grad_(True) for t in (x, weight)]
        leaves += [bias.clone().requires_grad_(True)] if with_bias else []
        out = fn(*leaves)
        grads = torch.autograd.grad(out, leaves, grad_out.contiguous(memory_format=layout))
        return out, grads

    ref, ref_grads = run(lambda a, w, *b: F.conv_transpose2d(a, w, *b, stride=2, padding=1))
    new, new_grads = run(lambda a, w, *b: phase_conv_transpose4x4(a, w, *b))
    assert new.shape == ref.shape == (2, 5, 2 * size[0], 2 * size[1])
    assert size == (1, 1) or new.is_contiguous(memory_format=layout)  # 1x1: layout ambiguous
    torch.testing.assert_close(new, ref, rtol=1e-5, atol=1e-5)
    for got, want in zip(new_grads, ref_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_interleave_adjoint_and_border_zeros():
    phases = torch.randn(1, 8, 4, 6)
    grad = torch.randn(1, 2, 6, 10)
    # <interleave(p), g> == <p, deinterleave(g)> and the never-read cells get zero gradient
    lhs = (interleave_phases(phases) * grad).sum()
    back = deinterleave_phases(grad, torch.contiguous_format)
    torch.testing.assert_close(lhs, (phases * back).sum())
    phase01 = back.unflatten(1, (2, 2, 2))[:, 0, 1]  # a = 0 uses rows 0..h-1, b = 1 cols 1..w
    assert phase01[..., -1, :].abs().sum() == 0 and phase01[..., :, 0].abs().sum() == 0


def test_phase_deconv_module_paths_agree_and_keep_the_parameter():
    layer = PhaseDeconv4x4(7, 3)
    assert [n for n, _ in layer.named_parameters()] == ["weight"]
    assert isinstance(layer, nn.ConvTranspose2d)
    x = torch.randn(1, 7, 5, 9)
    with deconv_impl("native"):
        native = layer(x)
    with deconv_impl("phase"):
        phased = layer(x)
    torch.testing.assert_close(phased, native, rtol=1e-5, atol=1e-5)
    assert torch.equal(native, F.conv_transpose2d(x, layer.weight, stride=2, padding=1))


def test_deconv_impl_choice():
    cpu32, cpu16 = torch.zeros(1), torch.zeros(1, dtype=torch.bfloat16)
    assert not blocks._uses_phases(cpu32) and blocks._uses_phases(cpu16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert blocks._uses_phases(cpu32)
    with deconv_impl("phase"):
        assert blocks._uses_phases(cpu32)
    with deconv_impl("native"):
        assert not blocks._uses_phases(cpu16)
    with pytest.raises(ValueError, match="unknown deconv impl"):
        set_deconv_impl("fast")


def test_phase_deconv_bf16_close_to_fp32():
    layer = PhaseDeconv4x4(16, 8).to(torch.bfloat16)
    x = torch.randn(1, 16, 6, 10).to(torch.bfloat16, memory_format=torch.channels_last)
    with torch.no_grad():
        got = layer(x)  # auto: phases for bf16 on CPU
        want = F.conv_transpose2d(x.float(), layer.weight.float(), stride=2, padding=1)
    assert got.dtype == torch.bfloat16 and got.is_contiguous(memory_format=torch.channels_last)
    assert float((got.float() - want).abs().max()) <= 0.02 * float(want.abs().max())


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_fast_prelu_equals_prelu_with_and_without_autograd(layout):
    plain = nn.PReLU(6)
    with torch.no_grad():
        plain.weight.uniform_(-0.5, 0.5)
    fast = FastPReLU(6)
    fast.load_state_dict(plain.state_dict())
    x = torch.randn(2, 6, 5, 7).contiguous(memory_format=layout)
    with torch.no_grad():
        assert torch.equal(fast(x), plain(x))
    leaf = x.clone().requires_grad_(True)
    assert torch.equal(fast(leaf), plain(leaf))
    grads_fast = torch.autograd.grad(fast(leaf).square().sum(), (leaf, fast.weight))
    grads_plain = torch.autograd.grad(plain(leaf).square().sum(), (leaf, plain.weight))
    for a, b in zip(grads_fast, grads_plain, strict=True):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("arch", PAPER_ARCHS)
def test_built_networks_use_fast_prelu_only(arch):
    model = build_model(arch, "tiny")
    assert any(type(m) is FastPReLU for m in model.modules())
    assert not any(type(m) is nn.PReLU for m in model.modules())


def _images(arch: str, height: int, width: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    return {n: torch.rand(1, 3, height, width, generator=gen) for n in INPUTS[arch]}


def test_network_phase_path_matches_native_path_fp32():
    torch.manual_seed(0)
    # the decoder (the only user of the deconvs) is shared by every arch; eval mode, since
    # batch statistics over the 1x2 innermost hourglass maps amplify rounding 1000-fold
    model = build_model("dfd", "tiny").eval()
    images = _images("dfd", 64, 128)
    outputs = {}
    for impl in ("native", "phase"):
        net = copy.deepcopy(model)
        with deconv_impl(impl):
            out = net(images)
            out[-1].square().mean().backward()
        grads = {n: p.grad for n, p in net.named_parameters()}
        outputs[impl] = (out[-1].detach(), grads)
    (ref, ref_grads), (new, new_grads) = outputs["native"], outputs["phase"]
    torch.testing.assert_close(new, ref, rtol=1e-5, atol=1e-5 * float(ref.abs().max()))
    for name, want in ref_grads.items():
        scale = float(want.abs().max()) + 1e-12
        torch.testing.assert_close(new_grads[name], want, rtol=1e-4, atol=1e-5 * scale)


def test_folded_phase_deconv_keeps_the_eval_function():
    torch.manual_seed(0)
    block = blocks.DeconvBNAct(6, 4)
    with torch.no_grad():
        block[1].running_mean.uniform_(-1, 1)
        block[1].running_var.uniform_(0.5, 2)
    block.eval()
    x = torch.randn(1, 6, 5, 7)
    with torch.no_grad(), deconv_impl("native"):
        want = block(x)
    folded = fold_batchnorm(copy.deepcopy(block))
    assert isinstance(folded[1], nn.Identity) and folded[0].bias is not None
    with torch.no_grad(), deconv_impl("phase"):
        torch.testing.assert_close(folded(x), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("size", [(64, 128), (67, 101)])
def test_inference_fast_paths_give_the_autograd_paths_values(size):
    """No-grad forward (in-place sums, broadcast upsampling, deconvs written into buffers)
    equals the grad-recording forward bitwise on the phase path, and the native path to 1e-5."""
    torch.manual_seed(0)
    model = build_model("fusion", "tiny").eval()
    images = _images("fusion", *size)
    with deconv_impl("phase"):
        recorded = [t.detach() for t in model(images)]
        with torch.no_grad():
            fast = model(images)
    with deconv_impl("native"), torch.no_grad():
        native = model(images)
    for a, b, c in zip(fast, recorded, native, strict=True):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-5 * float(c.abs().max()))


def test_decoder_writes_into_buffers_only_without_autograd_and_bn_statistics():
    decoder_block = blocks.DeconvBNAct(4, 2)
    x = torch.randn(1, 4, 3, 3).to(torch.bfloat16)
    assert not decoder_block.can_write_into(x)  # BN in training mode
    decoder_block.eval()
    assert not decoder_block.can_write_into(x)  # parameters record gradients
    with torch.no_grad():
        assert decoder_block.can_write_into(x)
        assert not decoder_block.can_write_into(x.float())  # auto: native for fp32
        out = torch.empty(1, 2, 5, 6)
        decoder_block.to(torch.bfloat16).forward_into(x, out)
        torch.testing.assert_close(out, decoder_block(x).float()[..., :5, :6])


def test_inference_fast_paths_are_off_while_tracing():
    seen = []

    def probe(x: torch.Tensor) -> torch.Tensor:
        seen.append(blocks.eager_inference(x))
        return x + 1

    with torch.no_grad():
        assert blocks.eager_inference(torch.zeros(1))
        torch.jit.trace(probe, torch.zeros(1), check_trace=False)
    assert seen == [False]  # exported graphs keep the general, size-matched ops
    assert not blocks.eager_inference(torch.zeros(1, requires_grad=True))
