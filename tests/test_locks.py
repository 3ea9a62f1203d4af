"""Output folders: one writer at a time (a second one is refused naming the holder, a dead
holder's lock is taken over, shards lock apart but never beside an unsharded run or shards
of another count, nested output folders are refused), the lock never follows a planted link,
SIGTERM releases it like Ctrl-C, and clean-up removes the temporaries a killed run left and
touches only those this tool named."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from fakes import tiny_train_config, write_random_dataset

from hdfd_cli import lock
from hdfd_cli.errors import InputError
from hdfd_cli.io import atomic_path, write_json
from hdfd_cli.lock import LOCK_NAME, folder_lock, remove_orphans
from hdfd_cli.methods import baselines
from hdfd_cli.steps import infer
from hdfd_cli.steps.train import train
from hdfd_cli.synth.datasets import SynthConfig, synthesize


def test_a_planted_lock_symlink_is_refused_and_its_target_untouched(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(victim)
    with pytest.raises(InputError, match="symbolic link"), folder_lock(out):
        pass
    assert victim.read_text() == "precious\n"


def test_infer_refuses_a_planted_lock_symlink_in_one_line(tmp_path):
    from fakes import make_triplet

    triplet = make_triplet(tmp_path / "t")
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    out = tmp_path / "pred"
    out.mkdir()
    (out / LOCK_NAME).symlink_to(victim)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "hdfd_cli",
            "-q",
            "infer",
            str(triplet),
            "--model",
            "sgbm",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    assert "symbolic link" in result.stderr and "Traceback" not in result.stderr
    assert result.stderr.count("\n") == 1
    assert victim.read_text() == "precious\n"


def test_clean_up_removes_only_this_tools_temporaries(tmp_path):
    folder = tmp_path / "projects" / "thesis"
    folder.mkdir(parents=True)
    users = [
        folder / ".chapter3.tmp-backup.tex",
        folder / ".x.tmp-1a2b.png",
        folder / ".notes.hdfd-tmp-short.txt",
    ]
    for path in users:
        path.write_text("mine")
    ours = folder / ".disparity.hdfd-tmp-0123456789abcdef.pfm"
    ours.write_bytes(b"Pf\n")
    assert remove_orphans(tmp_path) == [ours]
    assert all(p.read_text() == "mine" for p in users)


def test_atomic_path_names_are_what_clean_up_recognises(tmp_path):
    with atomic_path(tmp_path / "a.json") as tmp:
        seen = tmp
        tmp.write_text("{}")
        assert remove_orphans(tmp_path) == [tmp]  # as a killed writer would leave it
        tmp.write_text("{}")
    assert seen.name.startswith(".a.hdfd-tmp-") and (tmp_path / "a.json").is_file()
    write_json(tmp_path / "b.json", {"x": np.float32(1.0).item()})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.json"]


def test_a_map_without_any_finite_value_is_never_written_as_a_result(tmp_path):
    from fakes import make_triplet

    from hdfd_cli.errors import HdfdError
    from hdfd_cli.methods.baselines import SGBMBaseline
    from hdfd_cli.steps import infer

    class Broken(SGBMBaseline):
        def predict(self, images):
            return np.full_like(super().predict(images), np.nan)

    triplet = make_triplet(tmp_path / "t")
    with pytest.raises(HdfdError, match="non-finite"):
        infer.infer(
            [triplet],
            Broken(max_disparity_px=16.0),
            tmp_path / "pred",
            infer.InferConfig(workers=1),
            progress=True,
        )
    assert not list((tmp_path / "pred").rglob("disparity.*"))


def test_a_float_image_with_nan_pixels_is_refused_naming_the_file(tmp_path):
    import cv2

    from hdfd_cli.errors import FormatError
    from hdfd_cli.io import read_image

    image = np.full((8, 8, 3), 0.5, np.float32)
    image[2, 3] = np.nan
    path = tmp_path / "left.tiff"
    cv2.imwrite(str(path), image)
    with pytest.raises(FormatError, match="left.tiff: 1 pixels are NaN"):
        read_image(path)


def _children(pid: int) -> set[int]:
    from pathlib import Path

    found = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        text = (task / "children").read_text() if (task / "children").exists() else ""
        found |= {int(v) for v in text.split()}
    return found


def _alive(pid: int) -> bool:
    from pathlib import Path

    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_synth_workers_die_with_a_killed_parent(tmp_path):
    import os
    import signal
    import time

    command = [
        sys.executable,
        "-m",
        "hdfd_cli",
        "-q",
        "synth",
        "--procedural",
        "--train",
        "200",
        "--test",
        "0",
        "--size",
        "256x128",
        "--workers",
        "2",
        "--seed",
        "3",
        "--out",
        str(tmp_path / "ds"),
    ]
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        workers: set[int] = set()
        while time.monotonic() < deadline and len(workers) < 2:
            workers = _children(parent.pid)
            time.sleep(0.2)
        assert len(workers) >= 2, "the workers never started"
        time.sleep(1.0)  # let them initialise (the death signal is set in the initializer)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)]
    finally:
        if parent.poll() is None:
            parent.kill()


SYNTH = SynthConfig(train=2, test=0, seed=3, size=(48, 32))


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.mark.usefixtures("one_torch_thread")
def test_second_writer_is_refused_naming_the_holder(tmp_path):
    data = write_random_dataset(tmp_path / "data", n_train=2, n_test=1)
    sgbm = baselines.SGBMBaseline(max_disparity_px=16.0)
    for folder, start in (
        (tmp_path / "ds", lambda f: synthesize(None, f, SYNTH, progress=True)),
        (tmp_path / "run", lambda f: train([data], f, tiny_train_config(device="cpu", steps=1))),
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


def test_synth_resume_removes_orphaned_temp_files(tmp_path):
    out = tmp_path / "ds"
    synthesize(None, out, SYNTH, progress=True)
    orphan = out / "train" / "000001" / ".right.hdfd-tmp-0badc0de0badc0de.png"
    orphan.write_bytes(b"\x89PNG" + bytes(1000))
    (out / ".manifest.hdfd-tmp-1234567812345678.json").write_text("{")
    synthesize(None, out, SYNTH, progress=True)
    assert not list(out.rglob("*.hdfd-tmp-*"))


def test_infer_removes_orphaned_temp_files(tmp_path):
    data = write_random_dataset(tmp_path / "data", n_train=0, n_test=1, h=32, w=64)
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


def _holding(folder, name=LOCK_NAME, shared=False):
    """A separate process holding ``folder``'s lock (``name``) until killed."""
    code = (
        "import sys, time; from hdfd_cli.lock import folder_lock\n"
        "with folder_lock(sys.argv[1], sys.argv[2], sys.argv[3] == '1'):\n"
        "    print('held', flush=True); time.sleep(120)\n"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code, str(folder), name, "1" if shared else "0"],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "held"
    return holder


def _stop(holder) -> None:
    holder.kill()
    holder.wait()


def test_an_unsharded_synth_and_a_shard_never_write_one_folder_together(tmp_path):
    out = tmp_path / "ds"
    shard = SynthConfig(**{**SYNTH.__dict__, "shard": (0, 2)})
    holder = _holding(out, ".hdfd.shard-1-of-2.lock")
    other = _holding(out, LOCK_NAME, shared=True)  # shard 1/2 as synth holds it
    try:
        with pytest.raises(InputError, match="is writing this folder"):
            synthesize(None, out, SYNTH, progress=True)  # unsharded: refused
        assert synthesize(None, out, shard, progress=True).written == 1  # shard 0/2 runs
        three = SynthConfig(**{**SYNTH.__dict__, "shard": (0, 3)})
        with pytest.raises(InputError, match="a shard of another count"):
            synthesize(None, out, three, progress=True)
    finally:
        _stop(holder), _stop(other)
    busy = _holding(out)  # an unsharded run: a shard is refused
    try:
        with pytest.raises(InputError, match=f"process {busy.pid} is writing this folder"):
            synthesize(None, out, shard, progress=True)
    finally:
        _stop(busy)


def test_a_shared_lock_file_is_removed_by_its_last_holder_only(tmp_path):
    out = tmp_path / "ds"
    other = _holding(out, LOCK_NAME, shared=True)
    try:
        with folder_lock(out, shared=True):
            pass
        assert (out / LOCK_NAME).exists()  # the other shard still holds it
        with pytest.raises(InputError, match="is writing this folder"), folder_lock(out):
            pass
    finally:
        _stop(other)
    with folder_lock(out, shared=True) as path:
        pass
    assert not path.exists()


@pytest.mark.parametrize("outer_first", [True, False])
def test_nested_output_folders_are_refused_either_way(tmp_path, outer_first):
    outer, inner = tmp_path / "O", tmp_path / "O" / "000000"
    first, second = (outer, inner) if outer_first else (inner, outer)
    holder = _holding(first)
    try:
        where = "inside .*O, which process" if outer_first else "inside it is being written"
        with pytest.raises(InputError, match=where), folder_lock(second):
            pass
        with folder_lock(tmp_path / "P"):  # a sibling is fine
            pass
    finally:
        _stop(holder)
    with folder_lock(second):  # the first writer gone: allowed
        pass


def test_infer_into_a_folder_nested_in_a_running_infer_is_refused_in_one_line(tmp_path):
    from fakes import make_triplet

    triplet = make_triplet(tmp_path / "t")
    holder = _holding(tmp_path / "O")
    try:
        result = subprocess.run(
            [sys.executable, "-m", "hdfd_cli", "-q", "infer", str(triplet), "--model", "sgbm"]
            + ["--out", str(tmp_path / "O" / "000000")],
            capture_output=True,
            text=True,
            timeout=120,
        )
    finally:
        _stop(holder)
    assert result.returncode == 1
    assert result.stderr.count("\n") == 1 and f"process {holder.pid}" in result.stderr
    assert not (tmp_path / "O" / "000000").exists()


def _wait_for(predicate, timeout_s: float) -> bool:
    import time

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_is_handled_like_ctrl_c(tmp_path):
    """synth with workers: one line, exit 143, lock released, workers gone, no temporaries."""
    import signal

    out = tmp_path / "ds"
    command = [sys.executable, "-m", "hdfd_cli", "-q", "synth", "--procedural", "--train"]
    command += ["200", "--test", "0", "--size", "256x128", "--workers", "2", "--out", str(out)]
    parent = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        assert _wait_for(lambda: len(_children(parent.pid)) >= 2, 60), "no workers"
        assert _wait_for(lambda: any(out.glob("train/*/meta.json")), 120), "no sample"
        workers = _children(parent.pid)
        os.kill(parent.pid, signal.SIGTERM)
        err = parent.communicate(timeout=30)[1].decode()
    finally:
        if parent.poll() is None:
            parent.kill()
    assert parent.returncode == 143, err
    assert err.splitlines() == ["hdfd: terminated (SIGTERM)"]
    assert not (out / LOCK_NAME).exists()
    assert _wait_for(lambda: not [p for p in workers if _alive(p)], 2.0)
    assert not list(out.rglob("*.hdfd-tmp-*"))
    with folder_lock(out):  # free for the next run
        pass


@pytest.mark.slow  # a train and an infer process: 10-40 s on a shared 2-core machine
def test_sigterm_in_infer_and_train_releases_the_lock(tmp_path):
    import signal

    data = write_random_dataset(tmp_path / "data", n_train=2, n_test=40, h=64, w=64)
    runs = {
        "pred": ["infer", str(data / "test"), "--model", "classical", "--workers", "1"],
        "run": ["train", str(data), "--arch", "fusion", "--preset", "tiny", "--steps", "100000"]
        + ["--batch-size", "2", "--patch", "64x64", "--workers", "0", "--device", "cpu"]
        + ["--val-every", "0"],
    }
    for name, args in runs.items():
        out = tmp_path / name
        process = subprocess.Popen(
            [sys.executable, "-m", "hdfd_cli", "-q", *args, "--out", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            assert _wait_for(lambda out=out: lock.is_held(out / LOCK_NAME), 120), name
            os.kill(process.pid, signal.SIGTERM)
            err = process.communicate(timeout=60)[1].decode()
        finally:
            if process.poll() is None:
                process.kill()
        assert process.returncode == 143, (name, err)
        assert err.splitlines()[-1] == "hdfd: terminated (SIGTERM)", (name, err)
        assert not (out / LOCK_NAME).exists(), name


def test_a_sigterm_whose_exception_is_swallowed_still_stops_the_command(monkeypatch):
    """The handler's exception is lost when it lands in a ``__del__`` (or an import's weakref
    callback: seen once as exit 0 after a SIGTERM); the block still ends in Terminated."""
    import signal

    from hdfd_cli.errors import Terminated
    from hdfd_cli.runtime import stop_if_terminated, terminate_gracefully

    class SignalsOnCollection:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # the handler runs here, and its raise is swallowed
                pass

    swallowed = []
    monkeypatch.setattr(sys, "unraisablehook", lambda info: swallowed.append(info.exc_type))
    reached_after = False
    with pytest.raises(Terminated), terminate_gracefully():
        item = SignalsOnCollection()
        del item
        reached_after = True
    assert reached_after and swallowed == [Terminated]
    stop_if_terminated()  # cleared once the block is left: nothing pending
