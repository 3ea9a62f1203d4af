"""infer() and evaluate() on generated triplets: outputs, skipping, ranges, errors, reports."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from fakes import make_triplet

from hdfd_cli import io
from hdfd_cli.cli import app as cli
from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.methods import baselines
from hdfd_cli.steps import evaluate, infer, metrics


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "data"
    for split, seeds in (("train", (0, 2)), ("test", (2, 3, 4))):  # 0002 in both splits
        for seed in seeds:
            make_triplet(root / split / f"{seed:04d}", seed=seed)
    return root


def sgbm():
    return baselines.SGBMBaseline(max_disparity_px=30.0)


def test_infer_writes_outputs_that_match_the_method(dataset, tmp_path):
    out = tmp_path / "out"
    written = infer.infer([dataset / "test"], sgbm(), out, infer.InferConfig(batch_size=2))
    assert [p.name for p in written] == list(infer.OUTPUT_FILES) * 3
    folder = out / "0002"
    pfm = io.read_pfm(folder / "disparity.pfm")
    loaded = io.read_triplet(dataset / "test" / "0002")
    direct = sgbm().predict({"left": loaded.left, "right": loaded.right})
    np.testing.assert_array_equal(pfm, direct)
    png = io.read_disparity_png(folder / "disparity.png")
    assert np.nanmax(np.abs(png - pfm)) <= 0.5 / 256 + 1e-6
    preview = io.read_png(folder / "disparity_color.png")
    assert preview.shape == (48, 96, 3) and preview.dtype == np.uint8
    side = io.read_json(folder / "disparity.json")
    assert side["size"] == {"height": 48, "width": 96}
    assert side["model"]["algorithm"].startswith("OpenCV StereoSGBM")
    assert side["inputs"] == {"left": "left.png", "right": "right.png"}
    assert side["outputs"]["disparity_png"]["scale"] == 256.0
    assert side["time"]["forward_s_per_image"] > 0
    assert not list(out.rglob(".*tmp*"))  # no temporary files left behind


def test_dataset_folder_keeps_duplicate_names_apart(dataset, tmp_path):
    written = infer.infer([dataset], sgbm(), tmp_path / "out")
    folders = sorted({p.parent.relative_to(tmp_path / "out").as_posix() for p in written})
    assert folders == ["test/0002", "test/0003", "test/0004", "train/0000", "train/0002"]


def test_skips_done_unless_overwrite(dataset, tmp_path):
    out = tmp_path / "out"
    first = infer.infer([dataset / "test"], sgbm(), out)
    assert infer.infer([dataset / "test"], sgbm(), out) == []
    (out / "0003" / "disparity.json").unlink()  # as if interrupted before the sidecar
    again = infer.infer([dataset / "test"], sgbm(), out)
    assert {p.parent.name for p in again} == {"0003"}
    redo = infer.infer([dataset / "test"], sgbm(), out, infer.InferConfig(overwrite=True))
    assert redo == first


def test_a_new_model_redoes_what_another_model_did(dataset, tmp_path):
    out = tmp_path / "out"
    infer.infer([dataset / "test"], sgbm(), out)
    wider = baselines.SGBMBaseline(max_disparity_px=46.0)
    assert wider.describe() != sgbm().describe()
    redone = infer.infer([dataset / "test"], wider, out)
    assert {p.parent.name for p in redone} == {"0002", "0003", "0004"}
    side = io.read_json(out / "0003" / "disparity.json")
    assert side["model"] == json.loads(json.dumps(wider.describe()))
    assert infer.infer([dataset / "test"], wider, out) == []
    (out / "0004" / "disparity.json").write_text("{trunc", encoding="utf-8")
    assert {p.parent.name for p in infer.infer([dataset / "test"], wider, out)} == {"0004"}


def test_preview_ranges_fixed_and_shared(dataset, tmp_path):
    config = infer.InferConfig(value_range=(0.0, 40.0))
    written = infer.infer([dataset / "test"], sgbm(), tmp_path / "fixed", config)
    sidecars = [io.read_json(p) for p in written if p.name == "disparity.json"]
    assert all(s["outputs"]["preview"]["range_px"] == [0.0, 40.0] for s in sidecars)

    written = infer.infer(
        [dataset / "test"], sgbm(), tmp_path / "shared", infer.InferConfig(value_range="shared")
    )
    maps = [io.read_pfm(p) for p in written if p.suffix == ".pfm"]
    want = [min(float(m.min()) for m in maps), max(float(m.max()) for m in maps)]
    for side in (io.read_json(p) for p in written if p.name == "disparity.json"):
        assert side["outputs"]["preview"]["range_px"] == want
        assert side["outputs"]["preview"]["range_mode"] == "shared"
    assert [p.name for p in written] == list(infer.OUTPUT_FILES) * 3


def test_mixed_sizes_and_formats_are_batched_by_size(tmp_path):
    make_triplet(tmp_path / "in" / "a", h=40, w=80, seed=1)
    make_triplet(tmp_path / "in" / "b", h=56, w=72, seed=2)
    make_triplet(tmp_path / "in" / "c", h=40, w=80, seed=3)
    gray = (io.read_image(tmp_path / "in" / "c" / "left.png").mean(axis=2) * 255).astype(np.uint8)
    io.write_png(tmp_path / "in" / "c" / "left.png", gray)  # grey 8-bit becomes 3 channels
    rgb16 = io.read_png(tmp_path / "in" / "a" / "right.png").astype(np.uint16) * 257
    (tmp_path / "in" / "a" / "right.png").unlink()
    io.write_png(tmp_path / "in" / "a" / "right.tif", rgb16)  # 16-bit TIFF
    jpeg = io.read_png(tmp_path / "in" / "b" / "left.png")
    (tmp_path / "in" / "b" / "left.png").unlink()
    io.write_png(tmp_path / "in" / "b" / "left.jpg", jpeg)  # 8-bit JPEG
    triplets = sorted((tmp_path / "in").iterdir())  # what a shell glob in/* expands to
    written = infer.infer(triplets, sgbm(), tmp_path / "out", infer.InferConfig(batch_size=2))
    sizes = {p.parent.name: io.read_pfm(p).shape for p in written if p.suffix == ".pfm"}
    assert sizes == {"a": (40, 80), "b": (56, 72), "c": (40, 80)}
    side = io.read_json(tmp_path / "out" / "a" / "disparity.json")
    assert side["inputs"]["right"] == "right.tif"
    assert io.read_json(tmp_path / "out" / "b" / "disparity.json")["inputs"]["left"] == "left.jpg"


def test_batches_by_size_groups_and_flushes():
    items = [
        infer.LoadedTriplet(path=Path(str(i)), images={"left": np.zeros((h, 4, 3), np.float32)})
        for i, h in enumerate((2, 3, 2, 2, 3))
    ]
    batches = [[int(t.path.name) for t in b] for b in infer.batches_by_size(items, 2)]
    assert batches == [[0, 2], [1, 4], [3]]


def test_bad_inputs_fail_before_writing(dataset, tmp_path):
    out = tmp_path / "out"
    (dataset / "test" / "0004" / "right.png").unlink()
    with pytest.raises(InputError, match=r"0004: missing right image, which sgbm"):
        infer.infer([dataset / "test"], sgbm(), out)
    assert not out.exists() or not any(out.iterdir())

    small = io.read_png(dataset / "test" / "0003" / "left.png")[:40]
    io.write_png(dataset / "test" / "0003" / "left.png", small)
    make_triplet(dataset / "test" / "0004", seed=4)
    with pytest.raises(InputError, match=r"0003: images differ in size \(left 96×40, right 96×48"):
        infer.infer([dataset / "test"], sgbm(), out)
    assert not out.exists() or not any(out.iterdir())

    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    with pytest.raises(InputError, match="output folder is not writable"):
        infer.infer([dataset / "train"], sgbm(), blocker / "out")
    with pytest.raises(InputError, match="no such file or folder"):
        infer.infer([tmp_path / "nowhere"], sgbm(), out)


def test_exposure_matching_in_load_triplet(tmp_path):
    folder = make_triplet(tmp_path / "t", h=120, w=200, seed=5)
    left = io.read_image(folder / "left.png")
    blurred = cv2.GaussianBlur(left, (0, 0), 2.0)
    y, x = np.meshgrid(np.linspace(-1, 1, 120), np.linspace(-1, 1, 200), indexing="ij")
    from hdfd_cli.color import linear_to_srgb, srgb_to_linear

    dim = linear_to_srgb(srgb_to_linear(blurred) * 0.6 * (1 - 0.25 * (x**2 + y**2))[..., None])
    io.write_image(folder / "defocus.png", dim, bits=16)
    plain = infer.load_triplet(folder, ("defocus", "left"))
    matched = infer.load_triplet(folder, ("defocus", "left"), match_exposure_first=True)
    assert plain.exposure is None and matched.exposure["field_degree"] == 4
    before = np.abs(plain.images["defocus"] - blurred).mean()
    after = np.abs(matched.images["defocus"] - blurred).mean()
    assert after < before / 8 and after < 0.01
    only_defocus = infer.load_triplet(folder, ("defocus",), match_exposure_first=True)
    assert set(only_defocus.images) == {"defocus"}


def test_evaluate_scores_the_test_split(dataset, tmp_path):
    config = evaluate.EvaluateConfig(
        max_disparity_px=15.0, figure=tmp_path / "fig" / "grid.png", figure_rows=2
    )
    rep = evaluate.evaluate([dataset], [baselines.build_baseline("sgbm")], config)
    assert rep.triplets == 3 and rep.policy["split"] == "test"
    (result,) = rep.methods
    assert result.description["max_disparity_px"] == 15.0  # from the data, capped
    # independent check of one triplet: re-run and score it directly
    loaded = io.read_triplet(dataset / "test" / "0002", need_disparity=True)
    est = baselines.SGBMBaseline(max_disparity_px=15.0).predict(
        {"left": loaded.left, "right": loaded.right}
    )
    errors = metrics.image_errors(est, loaded.disparity, 15.0)
    assert result.per_image[0]["mae_px"] == pytest.approx(errors.mae_px, abs=1e-9)
    assert result.per_image[0]["valid_pixels"] == 48 * 96 // 2  # only the far plane < 15 px
    grid = io.read_png(tmp_path / "fig" / "grid.png")
    assert grid.shape[1] == 5 * 240  # left, right, ground truth, sgbm, sgbm error


def test_evaluate_reads_each_ground_truth_once(dataset, monkeypatch):
    reads = []
    real_read_pfm = io.read_pfm

    def counting_read_pfm(path):
        reads.append(Path(path))
        return real_read_pfm(path)

    monkeypatch.setattr(io.layout, "read_pfm", counting_read_pfm)  # read_triplet's own name
    rep = evaluate.evaluate([dataset], [baselines.build_baseline("sgbm")])  # range from the data
    assert rep.methods[0].description["max_disparity_px"] == pytest.approx(21.0)
    assert sorted(reads) == sorted(
        dataset / "test" / n / "disparity.pfm" for n in ("0002", "0003", "0004")
    )


def test_evaluate_errors(dataset, tmp_path):
    with pytest.raises(InputError, match="at least one"):
        evaluate.evaluate([dataset], [])
    make_triplet(dataset / "test" / "0009", seed=9, gt=False)
    with pytest.raises(InputError, match="missing ground truth"):
        evaluate.evaluate([dataset], [sgbm()])


def test_cli_evaluate_formats(dataset):
    runner = CliRunner()
    base = ["evaluate", str(dataset), "--baseline", "sgbm"]
    result = runner.invoke(cli.cli, [*base, "--format", "json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["rows"][0]["method"] == "sgbm" and data["triplets"] == 3
    result = runner.invoke(cli.cli, ["-q", *base, "--format", "csv", "--averaging", "pixel"])
    lines = result.stdout.strip().splitlines()
    assert lines[0].startswith("method,bad_1px_pct") and lines[1].startswith("sgbm,")
    assert ",pixel," in lines[1]
    result = runner.invoke(cli.cli, base)
    assert result.exit_code == 0 and ">1 px (%)" in result.stdout and "sgbm" in result.stdout
    assert runner.invoke(cli.cli, ["evaluate", str(dataset)]).exit_code == 2
    bad_range = ["infer", str(dataset), "--model", "x.pt", "--out", "o", "--range", "9:1"]
    assert runner.invoke(cli.cli, bad_range).exit_code == 2


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="per-thread niceness is Linux-only")
def test_io_threads_yield_to_the_forward_pass():
    import threading

    def niceness():
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    with infer.io_pool(1, "test") as pool:
        expected = min(19, niceness() + infer.IO_THREAD_NICENESS)  # Linux caps niceness at 19
        assert pool.submit(niceness).result() == expected


def test_prefetch_keeps_order_and_starts_at_once():
    import threading
    import time

    started = []
    lock = threading.Lock()

    def load(i):
        with lock:
            started.append(i)
        time.sleep(0.01 * (3 - i % 3))  # later items finish first
        return i * 10

    with infer.io_pool(3, "test") as pool:
        results = infer.prefetch(pool, range(7), load, depth=3)
        deadline = time.monotonic() + 5.0
        while len(started) < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert sorted(started) == [0, 1, 2]  # submitted before the first next(), no more
        assert list(results) == [0, 10, 20, 30, 40, 50, 60]


class _Planes:
    """A deterministic stand-in model: disparity from the left image, some pixels invalid.

    ``fail_on``: the left image (float32 array) whose prediction raises.
    """

    name = "planes"
    inputs = ("left", "right")

    def __init__(self, fail_on: np.ndarray | None = None):
        self.fail_on = fail_on

    def describe(self):
        return {"kind": "test", "precision": "fp32", "device": "cpu"}

    def predict(self, images):
        left = images["left"]
        if self.fail_on is not None and np.array_equal(left, self.fail_on):
            raise RuntimeError("forward failed")
        d = (left.mean(axis=2) * 40.0 + images["right"][..., 1] * 3.0).astype(np.float32)
        d[:2, :5] = np.nan
        return d


def _files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _sequential_reference(triplets, method, out, shared=False):
    """The rule, one triplet after the other without any thread: read, predict, write."""
    run = infer.RunInfo(method.describe(), 1, "shared" if shared else "auto")
    loaded = [infer.load_triplet(t, method.inputs) for t in triplets]
    maps = [method.predict(item.images) for item in loaded]
    shown = None
    if shared:
        ranges = [io.disparity_range(d) for d in maps]
        shown = (min(r[0] for r in ranges), max(r[1] for r in ranges))
    for t, item, d in zip(triplets, loaded, maps):
        infer.write_outputs(out / t.name, item, d, 0.0, run, shown)


def _without_timing(files: dict[str, bytes]) -> dict[str, object]:
    """Sidecars parsed, their timing (forward seconds, batch size, clock) removed."""
    out: dict[str, object] = {}
    for name, data in files.items():
        if name.endswith(".json"):
            side = json.loads(data)
            side.pop("time")
            out[name] = side
        else:
            out[name] = data
    return out


@pytest.mark.parametrize("batch_size,workers", [(1, 1), (2, 2), (4, 3)])
@pytest.mark.parametrize("value_range", ["auto", "shared"])
def test_pipelined_outputs_are_byte_identical_to_sequential_writes(
    tmp_path, batch_size, workers, value_range
):
    triplets = [
        make_triplet(tmp_path / "in" / f"{i:04d}", h=40 + 8 * (i % 2), seed=i) for i in range(5)
    ]
    _sequential_reference(triplets, _Planes(), tmp_path / "ref", value_range == "shared")
    config = infer.InferConfig(batch_size=batch_size, workers=workers, value_range=value_range)
    written = infer.infer(triplets, _Planes(), tmp_path / "out", config)
    assert written == [tmp_path / "out" / t.name / f for t in triplets for f in infer.OUTPUT_FILES]
    got, want = _files(tmp_path / "out"), _files(tmp_path / "ref")
    assert got.keys() == want.keys()
    assert _without_timing(got) == _without_timing(want)


def _assert_complete_or_not_done(out: Path, triplets) -> set[str]:
    """Each output folder holds all files with a valid sidecar, or no sidecar (then only
    whole files written before it, in ``OUTPUT_FILES`` order); no temporary file anywhere.
    Returns the complete ones."""
    assert not [p for p in out.rglob("*") if "hdfd-tmp-" in p.name]
    complete = set()
    for t in triplets:
        names = {p.name for p in (out / t.name).glob("*")} if (out / t.name).exists() else set()
        assert names in [set(infer.OUTPUT_FILES[:k]) for k in (0, 1, 2, 3, 4)], (t.name, names)
        if infer.SIDECAR in names:
            assert io.read_json(out / t.name / infer.SIDECAR)["triplet"] == str(t)
            complete.add(t.name)
    return complete


@pytest.mark.parametrize("where", ["decode", "forward", "encode"])
def test_error_mid_run_leaves_no_half_written_triplet(tmp_path, monkeypatch, where):
    triplets = [make_triplet(tmp_path / "in" / f"{i:04d}", seed=i) for i in range(7)]
    bad = triplets[3]
    method = _Planes()
    if where == "decode":
        (bad / "right.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 64)  # undecodable
        error = FormatError
    elif where == "forward":
        method = _Planes(fail_on=infer.load_triplet(bad, ("left",)).images["left"])
        error = RuntimeError
    else:
        real = io.write_disparity_preview

        def failing_preview(path, *args, **kwargs):
            if Path(path).parent.name == bad.name:
                raise OSError("disk full")
            return real(path, *args, **kwargs)

        monkeypatch.setattr(io, "write_disparity_preview", failing_preview)
        error = OSError
    out = tmp_path / "out"
    with pytest.raises(error):
        infer.infer(triplets, method, out, infer.InferConfig(batch_size=2, workers=2))
    complete = _assert_complete_or_not_done(out, triplets)
    assert bad.name not in complete
    if where == "encode":  # PFM and PNG written before the failing preview; no sidecar
        assert {p.name for p in (out / bad.name).iterdir()} == set(infer.OUTPUT_FILES[:2])
        monkeypatch.setattr(io, "write_disparity_preview", real)
    else:
        assert not (out / bad.name).exists()
    assert {"0000", "0001"} <= complete  # predicted and queued before the failure: finished
    if where == "decode":
        make_triplet(bad, seed=3)
    rerun = infer.infer(triplets, _Planes(), out, infer.InferConfig(batch_size=2))
    assert {p.parent.name for p in rerun} == {t.name for t in triplets} - complete
    _sequential_reference(triplets, _Planes(), tmp_path / "ref")
    assert _without_timing(_files(out)) == _without_timing(_files(tmp_path / "ref"))
