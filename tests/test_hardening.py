"""Issue 15's found items, each reproduced: batch-1 BatchNorm, damaged run files on resume,
orphaned temp files, two writers, misleading messages, inconsistent rules, datasets that are
not what was asked. (Fuzzing: test_fuzz.py; real SIGKILLs: test_crash.py.)"""

from __future__ import annotations

import json
import logging
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fakes import tiny_train_config

from hdfd_cli import io, lock
from hdfd_cli.errors import CheckpointError, InputError
from hdfd_cli.io import Triplet, write_triplet
from hdfd_cli.methods import baselines
from hdfd_cli.steps import infer
from hdfd_cli.steps.train import TrainConfig, train
from hdfd_cli.synth.datasets import SynthConfig, synthesize, synthesize_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SYNTH = SynthConfig(train=2, test=0, seed=3, size=(48, 32))


def _dataset(root: Path, n_train=2, n_test=1, h=64, w=64) -> Path:
    rng = np.random.default_rng(0)
    for split, count in (("train", n_train), ("test", n_test)):
        for i in range(count):
            write_triplet(
                root / split / f"s{i}",
                Triplet(
                    left=rng.random((h, w, 3), dtype=np.float32),
                    right=rng.random((h, w, 3), dtype=np.float32),
                    defocus=rng.random((h, w, 3), dtype=np.float32),
                    disparity=rng.uniform(2, 10, (h, w)).astype(np.float32),
                    meta={},
                ),
            )
    return root


def _train_config(**changes) -> TrainConfig:
    return tiny_train_config(**{"device": "cpu", **changes})


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


# ----------------------------------------------------------------------------- 1. batch 1


def test_batch_size_one_is_refused_in_one_line_and_leaves_no_run_files(tmp_path):
    data, run = _dataset(tmp_path / "data", n_test=0), tmp_path / "run"
    with pytest.raises(InputError, match="BatchNorm one value per channel"):
        train([data], run, _train_config(batch_size=1, steps=1))
    assert not [p.name for p in run.glob("*")]  # nothing that would demand --overwrite
    result = train([data], run, _train_config(batch_size=2, steps=1))  # no --overwrite needed
    assert result.steps == 1
    frozen = train(
        [data], tmp_path / "frozen", _train_config(batch_size=1, steps=1, batch_norm="frozen")
    )
    assert frozen.steps == 1


def test_a_failed_first_start_leaves_no_run_files(tmp_path, monkeypatch):
    data, run = _dataset(tmp_path / "data", n_test=0), tmp_path / "run"

    def boom(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr("hdfd_cli.steps.train.train_step", boom)
    with pytest.raises(RuntimeError):
        train([data], run, _train_config())
    assert not list(run.glob("*"))


# ----------------------------------------------------------------------------- 2. resume


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A 2-step run (last.pt at step 2) to be damaged and resumed to step 3."""
    root = tmp_path_factory.mktemp("stopped")
    data = _dataset(root / "data", n_test=0)
    train([data], root / "run", _train_config(steps=2))
    return data, root / "run"


def _copy_run(run: Path, to: Path) -> Path:
    to.mkdir()
    for path in run.iterdir():
        (to / path.name).write_bytes(path.read_bytes())
    return to


def test_resume_with_a_truncated_config_json_uses_last_pt(stopped_run, tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    result = train([data], run, _train_config(steps=3), resume=True)
    assert result.steps == 3
    assert "using the settings saved in last.pt" in caplog.text
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 3


def test_resume_with_damaged_config_and_checkpoint_is_one_clear_error(stopped_run, tmp_path):
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    (run / "config.json").write_text('{"train": {"arch"')
    (run / "last.pt").write_bytes((run / "last.pt").read_bytes()[:100])
    with pytest.raises(InputError, match="config.json: not valid JSON.*cannot resume"):
        train([data], run, _train_config(steps=3), resume=True)


def test_resume_with_a_torn_metrics_line_drops_it(stopped_run, tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    with open(run / "metrics.jsonl", "a") as fh:
        fh.write('{"kind": "step", "st')
    train([data], run, _train_config(steps=3), resume=True)
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "step"] == [1, 2, 3]
    assert "dropped 1 damaged line" in caplog.text


# ----------------------------------------------------------------------------- 3. orphans


def test_synth_resume_removes_orphaned_temp_files(tmp_path):
    out = tmp_path / "ds"
    synthesize(None, out, SYNTH, progress=True)
    orphan = out / "train" / "000001" / ".right.hdfd-tmp-0badc0de0badc0de.png"
    orphan.write_bytes(b"\x89PNG" + bytes(1000))
    (out / ".manifest.hdfd-tmp-1234567812345678.json").write_text("{")
    synthesize(None, out, SYNTH, progress=True)
    assert not list(out.rglob("*.hdfd-tmp-*"))


def test_train_resume_removes_orphaned_temp_files(stopped_run, tmp_path):
    data, run = stopped_run
    run = _copy_run(run, tmp_path / "run")
    (run / ".last.hdfd-tmp-0badc0de0badc0de.pt").write_bytes(b"PK\x03\x04")
    train([data], run, _train_config(steps=3), resume=True)
    assert not list(run.glob(".*hdfd-tmp-*"))


def test_infer_removes_orphaned_temp_files(tmp_path):
    data = _dataset(tmp_path / "data", n_train=0, n_test=1, h=32, w=64)
    out = tmp_path / "pred"
    (out / "s0").mkdir(parents=True)
    (out / "s0" / ".disparity.hdfd-tmp-0badc0de0badc0de.pfm").write_bytes(b"Pf\n")
    (out / ".hdfd-write-test-abc").write_bytes(b"")
    infer.infer(
        [data / "test"],
        baselines.SGBMBaseline(max_disparity_px=16.0),
        out,
        infer.InferConfig(workers=1),
        progress=True,
    )
    assert not list(out.rglob("*.hdfd-tmp-*")) and not list(out.glob(".hdfd-write-test-*"))
    assert (out / "s0" / "disparity.pfm").is_file()


# ----------------------------------------------------------------------------- 4. writers


def test_second_writer_is_refused_naming_the_holder(tmp_path):
    data = _dataset(tmp_path / "data", n_train=2, n_test=1)
    sgbm = baselines.SGBMBaseline(max_disparity_px=16.0)
    for folder, start in (
        (tmp_path / "ds", lambda f: synthesize(None, f, SYNTH, progress=True)),
        (tmp_path / "run", lambda f: train([data], f, _train_config(steps=1))),
        (
            tmp_path / "pred",
            lambda f: infer.infer(
                [data / "test"], sgbm, f, infer.InferConfig(workers=1), progress=True
            ),
        ),
    ):
        busy = pytest.raises(InputError, match=f"process {os.getpid()} is writing")
        with lock.folder_lock(folder), busy:
            start(folder)
        start(folder)  # released: the next writer runs
        assert not (folder / lock.LOCK_NAME).exists()


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / lock.LOCK_NAME).write_text(f"{_dead_pid()} hdfd synth\n")
    summary = synthesize(None, out, SYNTH, progress=True)
    assert summary.written == 2


def test_lock_in_another_process_refuses_then_frees(tmp_path):
    folder = tmp_path / "f"
    code = (
        "import sys, time; from hdfd_cli.lock import folder_lock\n"
        "with folder_lock(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)\n"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        busy = pytest.raises(InputError, match=f"process {holder.pid} is writing")
        with busy, lock.folder_lock(folder):
            pass
    finally:
        holder.kill()  # SIGKILL: no cleanup runs, the kernel drops the flock
        holder.wait()
    assert lock.lock_holder(folder / lock.LOCK_NAME) == holder.pid  # stale file left behind
    with lock.folder_lock(folder) as path:
        assert lock.lock_holder(path) == os.getpid()


def test_shards_lock_separately(tmp_path):
    out = tmp_path / "ds"
    with lock.folder_lock(out, ".hdfd.shard-1-of-2.lock"):
        summary = synthesize(
            None, out, SynthConfig(**{**SYNTH.__dict__, "shard": (0, 2)}), progress=True
        )
    assert summary.written == 1


# ----------------------------------------------------------------------------- 5. messages


def test_unknown_scene_preset_is_named(tmp_path):
    with pytest.raises(InputError, match="unknown scene preset 'nope'; choose from flying"):
        synthesize(None, tmp_path / "ds", SynthConfig(train=1, test=0, scene_preset="nope"))
    assert not (tmp_path / "ds").exists()


def test_zero_samples_is_named(tmp_path):
    with pytest.raises(InputError, match="nothing to synthesize"):
        synthesize(None, tmp_path / "ds", SynthConfig(train=0, test=0))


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


# ----------------------------------------------------------------------------- 6. rules


def test_synth_image_refuses_negative_disparity(tmp_path):
    rgb = np.full((16, 16, 3), 0.5, np.float32)
    io.write_image(tmp_path / "l.png", rgb)
    d = np.full((16, 16), 5.0, np.float32)
    d[3, 3] = -2.0
    io.write_pfm(tmp_path / "d.pfm", d)
    with pytest.raises(InputError, match="d.pfm: disparity has negative values"):
        synthesize_image(tmp_path / "l.png", tmp_path / "d.pfm", tmp_path / "o.png", 5.0, 7)
    assert not (tmp_path / "o.png").exists()


def test_mixed_bit_depth_stereo_pair_is_reported(tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    rgb = np.random.default_rng(0).random((16, 16, 3), dtype=np.float32)
    folder = tmp_path / "t"
    write_triplet(folder, Triplet(left=rgb, right=rgb, defocus=rgb, meta={}), bits=16)
    io.read_triplet(folder)
    assert "bit depth" not in caplog.text
    io.write_image(folder / "right.png", rgb, bits=8)
    io.read_triplet(folder)
    assert "stereo pair differs in bit depth (left.png 16-bit, right.png 8-bit)" in caplog.text


# ----------------------------------------------------------------------------- 7. datasets


def test_fewer_usable_frames_than_asked_is_refused(tmp_path):
    root = tmp_path / "midd"
    for i in range(3):
        scene = root / f"Scene{i}"
        scene.mkdir(parents=True)
        rgb = np.full((16, 24, 3), 0.3 + 0.1 * i, np.float32)
        io.write_image(scene / "im0.png", rgb)
        io.write_image(scene / "im1.png", rgb)
        io.write_pfm(scene / "disp0GT.pfm", np.full((16, 24), 4.0, np.float32))
    with pytest.raises(InputError, match=r"only 3 usable train frames, asked for 750 .*at most 3"):
        synthesize(root, tmp_path / "out", SynthConfig(train=750, test=1, noise=False))
    assert not (tmp_path / "out").exists()


def test_smaller_rerun_removes_the_samples_beyond_the_manifest(tmp_path):
    out = tmp_path / "ds"
    big = SynthConfig(**{**SYNTH.__dict__, "train": 4, "test": 2})
    synthesize(None, out, big, progress=True)
    small = SynthConfig(**{**SYNTH.__dict__, "train": 2, "test": 1})
    synthesize(None, out, small, progress=True)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["counts"] == {"train": 2, "test": 1}
    found = io.find_triplets([out])
    assert [f"{p.parent.name}/{p.name}" for p in found] == [
        "test/000000",
        "train/000000",
        "train/000001",
    ]


def test_folders_the_manifest_does_not_list_are_not_part_of_the_dataset(tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # another test may have run the CLI with -q
    out = tmp_path / "ds"
    synthesize(None, out, SYNTH, progress=True)
    stray = out / "train" / "000009"  # e.g. left by an older hdfd or copied in by hand
    write_triplet(stray, Triplet(left=np.full((32, 48, 3), 0.5, np.float32), meta={}))
    assert stray not in io.find_triplets([out])
    assert len(io.find_triplets([out])) == 2
    assert "1 triplet folder(s) not in manifest.json ignored" in caplog.text
