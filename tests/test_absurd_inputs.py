"""Inputs that are valid files holding absurd values: ground truth of 1e10 px or more, an
all-zero training set, JSON nested thousands deep, output names no image writer takes. Each
is one clean line (or, for evaluate, a score), never a traceback."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fakes import make_triplet, tiny_train_config, write_random_dataset

from hdfd_cli import io
from hdfd_cli.errors import FormatError, InputError
from hdfd_cli.methods import baselines
from hdfd_cli.steps import evaluate
from hdfd_cli.synth.datasets import synthesize_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _set_ground_truth(dataset, value, rows=slice(None)):
    for path in dataset.rglob("disparity.pfm"):
        gt = io.read_pfm(path)
        gt[rows] = value
        io.write_pfm(path, gt)
    return dataset


@pytest.mark.parametrize("value", [1e10, 1e30, 3e38])
def test_evaluate_scores_absurd_ground_truth_without_overflow(tmp_path, value):
    data = _set_ground_truth(write_random_dataset(tmp_path / "d", 0, 1, 32, 48), value, 3)
    methods = [baselines.build_baseline("sgbm"), baselines.build_baseline("classical")]
    report = evaluate.evaluate([data], methods, evaluate.EvaluateConfig(workers=1), True)
    for row in report.rows():
        assert np.isfinite(row["mae_px"]) and row["bad_1px_pct"] > 0


def test_classical_searches_no_further_than_the_image_is_wide(tmp_path):
    triplet = io.read_triplet(make_triplet(tmp_path / "t", h=24, w=40))
    images = {n: triplet.image(n) for n in io.IMAGE_NAMES}
    estimate = baselines.build_baseline("classical", 1000.0).predict(images)
    assert estimate.shape == (24, 40) and np.isfinite(estimate).all()


def _image_and_disparity(tmp_path, value):
    image = io.write_image(tmp_path / "l.png", np.full((24, 40, 3), 0.5, np.float32))
    disparity = np.full((24, 40), 3.0, np.float32)
    disparity[:4] = value
    return image, io.write_pfm(tmp_path / "d.pfm", disparity)


@pytest.mark.parametrize("value", [1e10, 3e38])
def test_synth_image_refuses_disparity_beyond_the_width(tmp_path, value):
    image, disparity = _image_and_disparity(tmp_path, value)
    with pytest.raises(InputError, match=r"d.pfm: disparity up to .* larger than the image"):
        synthesize_image(image, disparity, tmp_path / "o.png", 3.0, 7)
    assert not (tmp_path / "o.png").exists()


@pytest.mark.parametrize(
    ("out", "message"),
    [("x.txt", "cannot write a 16-bit image as .txt"), ("folder", "is a folder")],
)
def test_synth_image_refuses_an_output_no_image_writer_takes(tmp_path, out, message):
    image, disparity = _image_and_disparity(tmp_path, 3.0)
    (tmp_path / "folder").mkdir()
    with pytest.raises(InputError, match=message):
        synthesize_image(image, disparity, tmp_path / out, 1.0, 7)


def test_synth_image_creates_the_folder_of_its_output(tmp_path):
    image, disparity = _image_and_disparity(tmp_path, 3.0)
    assert synthesize_image(image, disparity, tmp_path / "new" / "o.png", 1.0, 7).is_file()


def test_evaluate_refuses_a_figure_name_before_scoring(tmp_path):
    data = write_random_dataset(tmp_path / "d", 0, 1, 32, 48)
    config = evaluate.EvaluateConfig(workers=1, figure=tmp_path / "g.txt")
    with pytest.raises(InputError, match="cannot write an 8-bit image as .txt"):
        evaluate.evaluate([data], [baselines.build_baseline("sgbm")], config, True)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (1e30, "disparity up to 1e\\+30 px is larger than the image width"),
        (0.0, "ground truth of every training triplet is 0 px"),
    ],
)
def test_train_refuses_absurd_or_all_zero_ground_truth(tmp_path, value, message):
    from hdfd_cli.steps.train import train

    data = _set_ground_truth(write_random_dataset(tmp_path / "d", 2, 0), value)
    with pytest.raises(InputError, match=message):
        train([data], tmp_path / "run", tiny_train_config(device="cpu", steps=1))
    assert not (tmp_path / "run").exists()


def _nested(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.mark.parametrize("depth", [65, 900, 5000, 200_000])
def test_deeply_nested_json_is_one_format_error(tmp_path, depth):
    path = tmp_path / "meta.json"
    path.write_text('{"x": ' + _nested(depth) + "}")
    with pytest.raises(FormatError, match="nested deeper than 64 levels"):
        io.read_json(path)


def test_json_as_deep_as_the_limit_is_read(tmp_path):
    path = tmp_path / "meta.json"
    path.write_text(_nested(64))
    assert io.read_json(path) is not None


def test_deeply_nested_meta_and_manifest_are_one_line_errors(tmp_path):
    data = write_random_dataset(tmp_path / "d", 1, 1)
    (data / "manifest.json").write_text(
        json.dumps({"samples": {"train": [{"name": "s0"}], "test": [{"name": "s0"}]}})[:-1]
        + ', "x": '
        + _nested(950)
        + "}"
    )
    with pytest.raises(FormatError, match="manifest.json: .*nested deeper"):
        io.find_triplets([data])
    triplet = make_triplet(tmp_path / "t")
    (triplet / "meta.json").write_text('{"x": ' + _nested(950) + "}")
    with pytest.raises(FormatError, match="meta.json: .*nested deeper"):
        io.read_triplet(triplet)
