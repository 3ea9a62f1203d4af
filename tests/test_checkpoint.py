"""Tests of hdfd_cli.models.checkpoint: round trips, and refusal of unsafe or broken files."""

from __future__ import annotations

import pathlib
import pickle

import pytest
import torch
from torch import nn

from hdfd_cli.errors import CheckpointError
from hdfd_cli.models import INPUTS, build_model, predict
from hdfd_cli.models.checkpoint import FORMAT_VERSION, load_checkpoint, save_checkpoint

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def trained_tiny(arch: str = "fusion"):
    """A tiny network after one Adam step, with its optimizer (non-trivial train_state)."""
    torch.manual_seed(0)
    model = build_model(arch, "tiny")
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=0.002)
    images = {k: torch.rand(2, 3, 64, 64) for k in INPUTS[arch]}
    loss = sum(out.abs().mean() for out in model(images))
    loss.backward()
    optimizer.step()
    return model.eval(), optimizer, images


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_round_trip(tmp_path, suffix):
    model, optimizer, images = trained_tiny()
    train_state = {
        "optimizer": optimizer.state_dict(),
        "epoch": 3,
        "step": 120,
        "rng": torch.get_rng_state(),
        "history": [0.5, 0.25],
    }
    path = save_checkpoint(
        tmp_path / f"run{suffix}",
        model,
        "fusion",
        model.config,
        metrics={"mae_px": 1.25, "bad3": 0.05},
        train_state=train_state,
    )
    assert path.is_file() and list(tmp_path.iterdir()) == [path]
    loaded, info = load_checkpoint(path)
    assert not loaded.training
    assert info["arch"] == "fusion" and info["preset"] == "tiny"
    assert info["format_version"] == FORMAT_VERSION and info["metrics"]["mae_px"] == 1.25
    assert info["config"]["features"] == model.config.features
    assert "state_dict" not in info
    loaded_state = loaded.state_dict()
    for key, tensor in model.state_dict().items():
        assert torch.equal(loaded_state[key], tensor), key
    assert torch.equal(predict(loaded, images, "fp32"), predict(model, images, "fp32"))
    state = info["train_state"]
    assert state["epoch"] == 3 and torch.equal(state["rng"], train_state["rng"])
    restored = torch.optim.Adam(loaded.parameters(), lr=1e-3)
    restored.load_state_dict(state["optimizer"])
    first = next(iter(optimizer.state_dict()["state"].values()))["exp_avg"]
    assert torch.equal(next(iter(restored.state_dict()["state"].values()))["exp_avg"], first)


def test_pt_is_a_plain_dict_loadable_weights_only(tmp_path):
    model, _, _ = trained_tiny("dfd")
    path = save_checkpoint(tmp_path / "m.pt", model, "dfd", model.config)
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {
        "format_version",
        "hdfd_version",
        "arch",
        "preset",
        "config",
        "state_dict",
    }
    assert payload["config"]["stem_channels"] == [8, 8]


def test_wrapper_prefixes_are_stripped(tmp_path):
    model, _, _ = trained_tiny("stereo")

    class Wrapper(nn.Module):  # what DistributedDataParallel's state_dict looks like
        def __init__(self, net):
            super().__init__()
            self.module = net

    path = save_checkpoint(tmp_path / "m.pt", Wrapper(model), "stereo", model.config)
    assert all(not k.startswith("module.") for k in torch.load(path)["state_dict"])
    load_checkpoint(path)


class Booby:
    """An object whose unpickling would create a file (stands for arbitrary code)."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return (pathlib.Path.touch, (self.marker,))


def test_pickled_object_is_refused_without_running_it(tmp_path):
    model, _, _ = trained_tiny("dfd")
    marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pt"
    torch.save(
        {
            "format_version": 1,
            "arch": "dfd",
            "config": {},
            "hook": Booby(marker),
            "state_dict": model.state_dict(),
        },
        path,
    )
    with pytest.raises(CheckpointError, match="pickled Python objects") as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)
    assert not marker.exists()


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_truncated_file_is_refused(tmp_path, suffix):
    model, _, _ = trained_tiny("dfd")
    path = save_checkpoint(tmp_path / f"m{suffix}", model, "dfd", model.config)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="not a readable") as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value)


def test_garbage_and_missing_files(tmp_path):
    garbage = tmp_path / "x.pt"
    garbage.write_bytes(b"definitely not a checkpoint" * 10)
    with pytest.raises(CheckpointError, match="x.pt"):
        load_checkpoint(garbage)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")


def test_unknown_arch_and_newer_format_are_refused(tmp_path):
    model, _, _ = trained_tiny("dfd")
    base = {
        "format_version": 1,
        "hdfd_version": "9",
        "arch": "dfd",
        "preset": "tiny",
        "config": {"features": 16, "stem_channels": [8, 8], "decoder_channels": [16, 8]},
        "state_dict": model.state_dict(),
    }
    torch.save({**base, "arch": "fusion-xl"}, tmp_path / "arch.pt")
    with pytest.raises(CheckpointError, match="unknown arch 'fusion-xl'"):
        load_checkpoint(tmp_path / "arch.pt")
    torch.save({**base, "format_version": FORMAT_VERSION + 1}, tmp_path / "new.pt")
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path / "new.pt")
    torch.save(base, tmp_path / "ok.pt")
    load_checkpoint(tmp_path / "ok.pt")


def test_weights_that_do_not_fit_are_refused(tmp_path):
    model, _, _ = trained_tiny("dfd")
    path = save_checkpoint(tmp_path / "m.pt", model, "fusion", build_model("fusion", "tiny").config)
    with pytest.raises(CheckpointError, match="do not match arch 'fusion'"):
        load_checkpoint(path)
    wider = build_model("dfd", "tiny", features=32, stem_channels=(16, 16)).config
    path = save_checkpoint(tmp_path / "w.safetensors", model, "dfd", wider)
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(path)


def test_save_refuses_non_plain_state_and_bad_suffix(tmp_path):
    model, _, _ = trained_tiny("dfd")
    with pytest.raises(CheckpointError, match="train_state.sampler"):
        save_checkpoint(
            tmp_path / "m.pt",
            model,
            "dfd",
            model.config,
            train_state={"sampler": Booby(tmp_path / "m")},
        )
    with pytest.raises(CheckpointError, match="suffix"):
        save_checkpoint(tmp_path / "m.ckpt", model, "dfd", model.config)
    with pytest.raises(CheckpointError, match="unknown arch"):
        save_checkpoint(tmp_path / "m.pt", model, "hg", model.config)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_raw_pickle_checkpoint_message_is_whole_and_safe(tmp_path, protocol):
    from hdfd_cli.models.checkpoint import load_checkpoint

    path = tmp_path / "raw.pt"
    path.write_bytes(pickle.dumps({"state_dict": {}, "arch": "fusion"}, protocol=protocol))
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path)
    text = str(info.value)
    assert "weights_only" not in text and not text.endswith("`torch.)")
    assert "\n" not in text and text.startswith(str(path))
