"""hdfd_cli.steps.train: recipe, run folder, exact resume, failure handling, DDP and the CLI.

All runs use the tiny preset on 64×64 patches of triplets written here in the real layout.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from fakes import tiny_train_config, write_shifted_dataset

from hdfd_cli.cli import app as cli
from hdfd_cli.errors import HdfdError, InputError
from hdfd_cli.io import Triplet, write_triplet
from hdfd_cli.models.checkpoint import load_checkpoint
from hdfd_cli.steps import train as train_module
from hdfd_cli.steps import train_setup
from hdfd_cli.steps.train import TrainConfig, multi_output_loss, train

REPO = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _write_dataset(root: Path, n_train=3, n_test=1, height=64, width=128, seed=0, nan=True):
    """A dataset folder (train/ test/) of random triplets; 2 patches of 64×64 per image."""
    rng = np.random.default_rng(seed)
    for split, count in (("train", n_train), ("test", n_test)):
        for i in range(count):

            def image():
                return rng.random((height, width, 3), dtype=np.float32)

            disparity = rng.uniform(2, 10, (height, width)).astype(np.float32)
            if nan:
                disparity[:4, :4] = np.nan
            write_triplet(
                root / split / f"s{i}",
                Triplet(left=image(), right=image(), defocus=image(), disparity=disparity, meta={}),
            )
    return root


def _config(**changes) -> TrainConfig:
    return tiny_train_config(**{"steps": 5, **changes})


def _records(run_dir: Path) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def _comparable(records):
    """metrics.jsonl records without the wall-clock throughput."""
    return [{k: v for k, v in r.items() if k != "patches_per_s"} for r in records]


def _weights(path: Path) -> dict[str, torch.Tensor]:
    model, _ = load_checkpoint(path)
    return model.state_dict()


def test_loss_sums_masked_mae_of_every_output():
    gt = torch.tensor([[[[1.0, 2.0], [float("nan"), 4.0]]]])
    outputs = [torch.full_like(gt, 2.0), torch.full_like(gt, 4.0)]
    loss, final = multi_output_loss(outputs, gt)
    # output 1: |2-1| + 0 + |2-4| = 3 over 3 px; output 2: 3 + 2 + 0 = 5 over 3 px.
    assert math.isclose(float(loss), 3 / 3 + 5 / 3, rel_tol=1e-6)
    assert math.isclose(float(final), 5 / 3, rel_tol=1e-6)
    empty, _ = multi_output_loss(outputs, torch.full_like(gt, float("nan")))
    assert float(empty) == 0.0


def test_optimizer_is_adam_with_coupled_l2():
    model = torch.nn.Linear(2, 1)
    optimizer, scheduler = train_module.make_optimizer(model, TrainConfig(), total_steps=10)
    assert type(optimizer) is torch.optim.Adam
    group = optimizer.param_groups[0]
    assert (group["lr"], group["betas"], group["weight_decay"]) == (1e-3, (0.9, 0.999), 0.002)
    assert not group.get("decoupled_weight_decay", False)
    cosine = TrainConfig(lr_schedule="cosine", warmup_steps=2)
    factor = train_setup.make_schedule(cosine, total_steps=10)
    assert [factor(0), factor(1), factor(2)] == [0.5, 1.0, 1.0] and factor(10) < 1e-12


def test_run_folder_contents(tmp_path):
    data = _write_dataset(tmp_path / "data")
    result = train([data], tmp_path / "run", _config(), progress=True)
    run = tmp_path / "run"
    assert {p.name for p in run.iterdir()} >= {"config.json", "metrics.jsonl", "last.pt", "best.pt"}
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["lr"] == 1e-3 and config["steps_per_epoch"] == 3
    assert config["flips"] == {"horizontal": False, "vertical": True}
    records = _records(run)
    kinds = [r["kind"] for r in records]
    assert kinds[0] == "baseline" and kinds.count("step") == 5 and kinds.count("epoch") == 2
    baseline = records[0]
    assert baseline["mean_disparity"]["mae_px"] > 0 and "bad3_percent" in baseline["val"]
    # Read-outs start at the training mean: the untrained network is the mean predictor.
    assert math.isclose(
        baseline["val"]["mae_px"], baseline["mean_disparity"]["mae_px"], rel_tol=1e-4
    )
    assert result.steps == 5 and result.val["images"] == 1
    _, info = load_checkpoint(run / "last.pt")
    state = info["train_state"]
    assert state["step"] == 5 and {"optimizer", "scheduler", "scaler", "rng"} <= set(state)


def test_holdout_validates_on_training_triplets_not_the_test_split(tmp_path):
    data = _write_dataset(tmp_path / "data", n_train=4, n_test=2)
    train([data], tmp_path / "run", _config(holdout=1, steps=2), progress=True)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    held = [p for p in config["data"]["test"]]
    assert len(held) == 1 and "/train/" in held[0].replace(os.sep, "/")
    assert held[0] not in config["data"]["train"] and len(config["data"]["train"]) == 3
    assert _records(tmp_path / "run")[0]["val"]["images"] == 1
    # The draw depends on the seed only, so a resumed run holds out the same triplet.
    train([data], tmp_path / "run", _config(holdout=1, steps=3), progress=True, resume=True)
    resumed = json.loads((tmp_path / "run" / "config.json").read_text())
    assert resumed["data"] == config["data"] and _records(tmp_path / "run")[-1]["step"] == 3
    folders = sorted((data / "train").iterdir())
    assert [str(p) for p in train_module.hold_out(folders, 1, 0)[1]] == held
    draws = {tuple(train_module.hold_out(folders, 2, seed)[1]) for seed in range(10)}
    assert len(draws) > 1
    with pytest.raises(InputError, match="leaves no training triplet"):
        train_module.hold_out(folders, 4, 0)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    """A dataset and a 5-step run (3 steps per epoch) that ran without interruption."""
    root = tmp_path_factory.mktemp("straight")
    data = _write_dataset(root / "data")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    train([data], root / "straight", _config(), progress=True)
    torch.set_num_threads(before)
    return data, root / "straight"


@pytest.mark.parametrize("interrupt_at", [2, 4])
def test_resume_is_bitwise_exact(tmp_path, monkeypatch, interrupt_at, straight_run):
    """Interrupted in epoch 1 or 2 (after last.pt of step 2 or 4), resumed with another
    worker count: the same weights, bit for bit, and the same metrics.jsonl."""
    data, straight_dir = straight_run

    real_step = train_module.train_step

    def interrupted(run, batch):
        if run.step == interrupt_at:
            raise KeyboardInterrupt
        return real_step(run, batch)

    monkeypatch.setattr(train_module, "train_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train([data], tmp_path / "resumed", _config(), progress=True)
    monkeypatch.setattr(train_module, "train_step", real_step)
    _, info = load_checkpoint(tmp_path / "resumed" / "last.pt")
    assert info["train_state"]["step"] == interrupt_at
    train([data], tmp_path / "resumed", _config(workers=1), progress=True, resume=True)

    straight, resumed = (
        _weights(straight_dir / "last.pt"),
        _weights(tmp_path / "resumed" / "last.pt"),
    )
    assert straight.keys() == resumed.keys()
    for name in straight:
        assert torch.equal(straight[name], resumed[name]), name
    assert _comparable(_records(straight_dir)) == _comparable(_records(tmp_path / "resumed"))


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    data = _write_dataset(tmp_path / "data")
    real_loss = train_module.multi_output_loss
    calls = []

    def poisoned(outputs, gt):
        calls.append(1)
        loss, final = real_loss(outputs, gt)
        return (loss * float("nan"), final) if len(calls) == 3 else (loss, final)

    monkeypatch.setattr(train_module, "multi_output_loss", poisoned)
    with pytest.raises(HdfdError, match=r"loss is nan at step 3; training stopped, last good"):
        train([data], tmp_path / "run", _config(), progress=True)
    _, info = load_checkpoint(tmp_path / "run" / "last.pt")
    assert info["train_state"]["step"] == 2
    assert all(torch.isfinite(t).all() for t in _weights(tmp_path / "run" / "last.pt").values())


def test_clear_errors_before_training(tmp_path):
    data = _write_dataset(tmp_path / "data")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no triplet found"):
        train([tmp_path / "empty"], tmp_path / "r0", _config())
    with pytest.raises(InputError, match="larger than the images"):
        train([data], tmp_path / "r1", _config(patch_width=192))
    with pytest.raises(InputError, match="multiple of the network stride 64"):
        train([data], tmp_path / "r2", _config(patch_width=96))
    with pytest.raises(InputError, match="fp16 training needs CUDA"):
        train([data], tmp_path / "r3", _config(precision="fp16", device="cpu"))
    no_gt = tmp_path / "nogt"
    write_triplet(
        no_gt / "a",
        Triplet(
            left=np.zeros((64, 64, 3), np.float32),
            right=np.zeros((64, 64, 3), np.float32),
            defocus=np.zeros((64, 64, 3), np.float32),
        ),
    )
    with pytest.raises(InputError, match="missing ground truth"):
        train([no_gt], tmp_path / "r4", _config())
    stereo_less = tmp_path / "noright"
    write_triplet(
        stereo_less / "a",
        Triplet(
            left=np.zeros((64, 64, 3), np.float32),
            defocus=np.zeros((64, 64, 3), np.float32),
            disparity=np.ones((64, 64), np.float32),
        ),
    )
    with pytest.raises(InputError, match="missing right image"):
        train([stereo_less], tmp_path / "r5", _config())
    with pytest.raises(InputError, match="right view's disparity"):
        train([data], tmp_path / "r6", _config(arch="stereo", hflip=True))
    with pytest.raises(InputError, match="fewer than one batch"):
        train([stereo_less], tmp_path / "r7", _config(arch="dfd"))
    assert not any((tmp_path / f"r{i}" / "last.pt").exists() for i in range(8))


def test_existing_run_needs_resume_or_overwrite(tmp_path):
    data = _write_dataset(tmp_path / "data")
    train([data], tmp_path / "run", _config(steps=1))
    with pytest.raises(InputError, match="--resume"):
        train([data], tmp_path / "run", _config(steps=1))
    with pytest.raises(InputError, match="cannot resume with changed batch_size"):
        train([data], tmp_path / "run", _config(steps=2, batch_size=1), resume=True)
    extended = train([data], tmp_path / "run", _config(steps=2), resume=True)
    assert extended.steps == 2
    fresh = train([data], tmp_path / "run", _config(steps=1), overwrite=True)
    assert fresh.steps == 1 and [r["kind"] for r in _records(tmp_path / "run")][0] == "baseline"


def test_resume_a_run_from_before_an_option_existed(tmp_path):
    """A config.json without a newer option resumes while that option keeps its default."""
    data = _write_dataset(tmp_path / "data")
    train([data], tmp_path / "run", _config(steps=1))
    config_path = tmp_path / "run" / "config.json"
    saved = json.loads(config_path.read_text(encoding="utf-8"))
    del saved["train"]["holdout"]
    config_path.write_text(json.dumps(saved), encoding="utf-8")
    assert train([data], tmp_path / "run", _config(steps=2), resume=True).steps == 2
    with pytest.raises(InputError, match="cannot resume with changed holdout"):
        train([data], tmp_path / "run", _config(steps=3, holdout=1), resume=True)


def test_bf16_autocast_trains_on_cpu(tmp_path):
    data = _write_dataset(tmp_path / "data")
    result = train([data], tmp_path / "run", _config(steps=2, precision="bf16", arch="dfd"))
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["precision"] == "bf16" and config["flips"]["horizontal"] is True
    assert math.isfinite(result.train_loss)


def test_cli_train_and_resume(tmp_path):
    data = _write_dataset(tmp_path / "data")
    args = [
        "train",
        str(data),
        "--arch",
        "dfd",
        "--preset",
        "tiny",
        "--out",
        str(tmp_path / "run"),
        "--steps",
        "2",
        "--batch-size",
        "2",
        "--patch",
        "64x64",
        "--workers",
        "0",
        "--precision",
        "fp32",
        "--json",
    ]
    result = CliRunner().invoke(cli.cli, ["-q", *args])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["steps"] == 2 and summary["val"]["mae_px"] > 0
    again = CliRunner().invoke(cli.cli, ["-q", *args])
    assert again.exit_code == 1 and "--resume" in str(again.exception)
    bad = CliRunner().invoke(cli.cli, ["train", str(data), "--out", "x", "--patch", "64by64"])
    assert bad.exit_code == 2 and "WIDTHxHEIGHT" in bad.output


def test_cli_choices_match_the_model_registry():
    from hdfd_cli.models import ARCHS, PRESETS

    params = {p.name: p for p in cli.train_command.params}
    assert tuple(params["arch"].type.choices) == ARCHS
    assert tuple(params["preset"].type.choices) == PRESETS


@pytest.mark.slow
def test_two_process_gloo_matches_one_process_with_doubled_batch(tmp_path):
    """torchrun with 2 CPU processes × batch 2 ≈ 1 process × batch 4 (same samples per step).

    BatchNorm is frozen here: with per-process batch statistics (the default) a 2-patch batch
    normalises differently from a 4-patch one, which is a property of BN, not of DDP.
    """
    data = _write_dataset(tmp_path / "data", n_train=4, nan=False)
    common = [
        "--arch",
        "fusion",
        "--preset",
        "tiny",
        "--steps",
        "3",
        "--patch",
        "64x64",
        "--workers",
        "0",
        "--precision",
        "fp32",
        "--val-every",
        "0",
        "--lr",
        "1e-4",
        "--batch-norm",
        "frozen",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node=2",
        "-m",
        "hdfd_cli",
        "-q",
        "train",
        str(data),
        "--out",
        str(tmp_path / "ddp"),
        "--batch-size",
        "2",
        *common,
    ]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    single = CliRunner().invoke(
        cli.cli,
        ["-q", "train", str(data), "--out", str(tmp_path / "one"), "--batch-size", "4", *common],
    )
    assert single.exit_code == 0, single.output
    ddp, one = _weights(tmp_path / "ddp" / "last.pt"), _weights(tmp_path / "one" / "last.pt")
    train_setup.seed_everything(0)
    init = dict(train_module.build_model("fusion", "tiny").named_parameters())
    moved = sum((one[k] - init[k]).norm() ** 2 for k in init) ** 0.5
    apart = sum((one[k] - ddp[k]).norm() ** 2 for k in init) ** 0.5
    # Same samples per step, gradients averaged over the two processes: only the order of
    # float summation differs (measured: apart ≈ 1e-4 × moved).
    assert apart < 1e-3 * moved, (float(apart), float(moved))
    ddp_config = json.loads((tmp_path / "ddp" / "config.json").read_text())
    assert ddp_config["world_size"] == 2 and ddp_config["steps_per_epoch"] == 2


@torch.no_grad()
def test_readout_init_makes_every_output_the_training_mean():
    torch.manual_seed(0)
    model = train_module.build_model("fusion", "tiny")
    assert train_module.init_readouts_to_mean(model, 17.5, (64, 64))
    outputs = model({k: torch.rand(2, 3, 64, 128) for k in model.input_names})
    assert len(outputs) == 5
    for out in outputs:
        torch.testing.assert_close(out, torch.full_like(out, 17.5))
    he = train_module.build_model("fusion", "tiny")
    assert float(he({k: torch.rand(2, 3, 64, 128) for k in he.input_names})[-1].std()) > 0


def test_time_limit_stops_then_resume_finishes(tmp_path):
    data = _write_dataset(tmp_path / "data")
    first = train([data], tmp_path / "run", _config(max_minutes=1e-6, readout_init="he"))
    assert first.steps == 1 and first.val is not None
    assert first.start_val["mae_px"] > 10 * first.mean_baseline["mae_px"]  # He init: far off
    done = train([data], tmp_path / "run", _config(readout_init="he"), resume=True)
    assert done.steps == 5


def test_a_run_resumes_when_its_init_checkpoint_moved(tmp_path):
    """A restored stage-3 state resumes on a machine where --init-from has another path."""
    import shutil

    from hdfd_cli.steps.train import train

    write_shifted_dataset(tmp_path / "data")
    first = train([tmp_path / "data"], tmp_path / "seed", tiny_train_config(arch="dfd"))
    start = tmp_path / "a" / "start.pt"
    start.parent.mkdir()
    shutil.copyfile(first.best_checkpoint, start)
    config = tiny_train_config(arch="dfd", steps=2, init_from=str(start))
    train([tmp_path / "data"], tmp_path / "run", config)
    moved = tmp_path / "b" / "start.pt"
    moved.parent.mkdir()
    shutil.move(start, moved)
    later = tiny_train_config(arch="dfd", steps=4, init_from=str(moved))
    assert train([tmp_path / "data"], tmp_path / "run", later, resume=True).steps == 4
