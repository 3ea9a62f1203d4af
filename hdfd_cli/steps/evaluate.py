"""`hdfd evaluate`: score methods (checkpoints, baselines) on test triplets with ground truth.

Every method runs on every triplet (batch 1, timed); the per-image errors give the Table 1
columns (``hdfd_cli.steps.metrics``) and ``hdfd_cli.steps.report`` renders them, plus an
optional picture grid. Each triplet's ``disparity.pfm`` is read once: when an SGBM baseline
takes its search range from the data, the maps read for the range are handed on to the scoring
pass.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hdfd_cli import io
from hdfd_cli.errors import InputError
from hdfd_cli.methods.baselines import Method, SGBMBaseline
from hdfd_cli.methods.model import OPTICS_KEY, distinct_names, method_batch_predict
from hdfd_cli.optics import OpticsOverride
from hdfd_cli.steps import metrics, report
from hdfd_cli.steps.infer import (
    check_inputs_present,
    io_pool,
    prefetch,
    prepare_output_folder,
)
from hdfd_cli.triplets import Triplet, load_triplet

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluateConfig:
    """Options of :func:`evaluate`.

    Attributes:
        max_disparity_px: ground truth at or above this is not scored (None: no cap).
        averaging: ``"image"`` or ``"pixel"`` (see ``hdfd_cli.steps.metrics``).
        split: dataset split to score; ``None`` = ``test`` when the folder has one.
        figure: write a Fig. 4-style grid PNG here (None: no figure).
        figure_rows: triplets shown in the figure (the first ones).
        figure_layout: ``wide`` (one row per triplet) or ``tall`` (one column per triplet),
            see ``report.figure_grid``.
        workers: decoding threads.
        optics: optics given on the command line (models that use them; see
            ``hdfd_cli.optics``).
    """

    max_disparity_px: float | None = None
    averaging: str = "image"
    split: str | None = None
    figure: Path | None = None
    figure_rows: int = 4
    figure_layout: str = "wide"
    workers: int = 2
    optics: OpticsOverride = field(default_factory=OpticsOverride)

    def __post_init__(self) -> None:
        if self.averaging not in metrics.AVERAGING_MODES:
            raise InputError(f"averaging must be image or pixel, got {self.averaging!r}")
        if self.figure_layout not in report.FIGURE_LAYOUTS:
            raise InputError(f"figure layout must be wide or tall, got {self.figure_layout!r}")
        if self.max_disparity_px is not None and self.max_disparity_px <= 0:
            raise InputError(f"--max-disparity must be positive, got {self.max_disparity_px}")


TIMING_RULE = (
    "mean wall time of one prediction per image (batch 1, after one untimed "
    "warm-up run; host-device copies included, file reading excluded)"
)


def evaluate(
    data: Iterable[str | os.PathLike[str]],
    methods: Sequence[Method],
    config: EvaluateConfig = EvaluateConfig(),
    progress: bool | None = None,
) -> report.EvaluationReport:
    """Score methods on the test triplets of ``data`` (Table 1 columns).

    Args:
        data: dataset folders (their ``test/`` split when present), triplet folders or
            parents of triplets; every triplet needs ``disparity.pfm``.
        methods: models (``methods.resolve_model``) and baselines, scored in this order. An
            SGBM baseline without a search range gets the largest ground truth of the set.
        config: options.
        progress: tqdm ``disable`` semantics.

    Returns:
        The report (rows, policy, per-image scores); the figure is written when asked.

    Raises:
        InputError: no method, missing images or ground truth, unwritable figure folder.
    """
    if not methods:
        raise InputError("evaluate needs at least one --model or --baseline")
    paths = [Path(p) for p in data]
    split = config.split or ("test" if any((p / "test").is_dir() for p in paths) else None)
    triplets = io.find_triplets(paths, split=split)
    for method in methods:
        check_inputs_present(triplets, method)
    missing_gt = [t for t in triplets if not (t / "disparity.pfm").is_file()]
    if missing_gt:
        raise InputError(
            f"{missing_gt[0]}: missing ground truth disparity.pfm "
            f"({len(missing_gt)} of {len(triplets)} test triplets lack it)"
        )
    if config.figure is not None:
        io.check_output_image(config.figure, bits=8)
        prepare_output_folder(Path(config.figure).parent)
    methods, ground_truths = _with_data_range(
        distinct_names(methods), triplets, config.max_disparity_px
    )
    scores, samples = _score_all(triplets, methods, config, progress, ground_truths)
    policy = metrics.policy(config.max_disparity_px, config.averaging) | {
        "timing": TIMING_RULE,
        "split": split,
    }
    results = [_method_result(m, scores[m.name], config.averaging) for m in methods]
    rep = report.EvaluationReport([str(p) for p in paths], len(triplets), policy, results)
    if config.figure is not None:
        report.write_figure_grid(config.figure, samples, layout=config.figure_layout)
    return rep


def _with_data_range(methods, triplets, cap: float | None):
    """Fill in the SGBM (and classical) search range from the data: the largest finite
    ground truth.

    Returns:
        The methods (SGBM with its range) and the ground-truth maps read for the range,
        triplet → float32 (H, W) px (empty when no range was needed), for the scoring pass
        to use instead of reading each ``disparity.pfm`` a second time.
    """
    if not any(_wants_data_range(m) for m in methods):
        return list(methods), {}
    ground_truths = {folder: io.read_ground_truth(folder) for folder in triplets}
    top = 0.0
    for gt in ground_truths.values():
        top = max(top, float(np.nanmax(np.where(np.isfinite(gt), gt, np.nan), initial=0.0)))
    # No disparity beyond the image width can be matched: ground truth above it (1e10 px)
    # must not size SGBM's search (its disparity count is a C int).
    top = min(top, float(max(gt.shape[1] for gt in ground_truths.values())))
    if cap is not None:
        top = min(top, cap)
    logger.info("SGBM search range from the data: 0..%.2f px", top)
    ranged = [
        dataclasses.replace(m, max_disparity_px=top) if _wants_data_range(m) else m for m in methods
    ]
    return ranged, ground_truths


def _wants_data_range(method: Method) -> bool:
    """SGBM, or a method marked ``range_from_data`` (classical ones), without a range yet."""
    marked = isinstance(method, SGBMBaseline) or getattr(method, "range_from_data", False)
    return marked and getattr(method, "max_disparity_px", 0) is None


@dataclass
class _Scores:
    errors: list[metrics.ImageErrors] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    per_image: list[dict[str, Any]] = field(default_factory=list)


def _score_all(triplets, methods, config: EvaluateConfig, progress, ground_truths):
    """Run every method on every triplet; returns scores per method and figure samples.

    ``ground_truths``: maps already read (triplet → px), each handed over once and dropped.
    """
    from tqdm import tqdm

    needed = tuple(n for n in ("defocus", "left", "right") if any(n in m.inputs for m in methods))
    scores = {m.name: _Scores() for m in methods}
    samples: list[report.FigureSample] = []

    uses_optics = any(getattr(m, "uses_optics", False) for m in methods)

    def load(folder: Path) -> Triplet:
        item = load_triplet(
            folder, needed, need_disparity=True, ground_truth_px=ground_truths.pop(folder, None)
        )
        return item.with_optics(config.optics) if uses_optics else item

    with (
        io_pool(config.workers, "hdfd-read") as readers,
        tqdm(total=len(triplets), disable=progress, unit="triplet", desc="evaluate") as bar,
    ):
        for index, item in enumerate(prefetch(readers, triplets, load, config.workers + 1)):
            if index == 0:
                for method in methods:  # warm-up (lazy init, caches, cuDNN autotune)
                    _predict_one(method, item)
            estimates = {m.name: _score_one(m, item, scores[m.name], config) for m in methods}
            if config.figure is not None and index < config.figure_rows:
                samples.append(_figure_sample(item, estimates, config))
            bar.update(1)
    return scores, samples


def _predict_one(method: Method, item: Triplet) -> tuple[np.ndarray, float]:
    images = {n: item.images[n] for n in method.inputs}
    if getattr(method, "uses_optics", False) and item.optics is not None:
        images[OPTICS_KEY] = item.optics
    start = time.perf_counter()
    estimate = method_batch_predict(method, [images])[0]
    return estimate, time.perf_counter() - start


def _score_one(method, item: Triplet, scores: _Scores, config) -> np.ndarray:
    estimate, seconds = _predict_one(method, item)
    if hasattr(method, "check_range"):
        method.check_range(item.ground_truth_px)
    errors = metrics.image_errors(estimate, item.ground_truth_px, config.max_disparity_px)
    scores.errors.append(errors)
    scores.seconds.append(seconds)
    bad = errors.bad_percent
    scores.per_image.append(
        {
            "triplet": str(item.path),
            "valid_pixels": errors.valid_pixels,
            "bad_1px_pct": bad[0],
            "bad_3px_pct": bad[1],
            "bad_5px_pct": bad[2],
            "mae_px": errors.mae_px,
            "seconds": seconds,
        }
    )
    return estimate


def _figure_sample(item: Triplet, estimates, config) -> report.FigureSample:
    return report.FigureSample(
        name=item.path.name,
        inputs=dict(item.images),
        ground_truth_px=item.ground_truth_px,
        estimates_px=estimates,
        scored=metrics.evaluation_mask(item.ground_truth_px, config.max_disparity_px),
    )


def _method_result(method: Method, scores: _Scores, averaging: str) -> report.MethodResult:
    return report.MethodResult(
        name=method.name,
        description=method.describe(),
        summary=metrics.summarize(scores.errors, averaging),
        pooled=metrics.summarize(scores.errors, "pixel"),
        seconds_per_image=float(np.mean(scores.seconds)) if scores.seconds else float("nan"),
        per_image=scores.per_image,
    )
