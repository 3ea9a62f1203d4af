"""Methods: checkpoints and shipped models resolved into runnable predictors, and devices.

A *method* is anything with ``name``, ``inputs``, ``describe()`` and ``predict(images)``
(the interface of ``hdfd_cli.methods.baselines``). :func:`resolve_model` turns a ``--model`` value
into a :class:`ModelMethod`:

- a checkpoint path (``.pt``/``.pth``/``.safetensors``), or
- the name of a shipped model, looked up in ``hdfd_cli/pretrained/models.json``
  (:func:`shipped_models`); :data:`DEFAULT_MODEL` is the one ``infer`` uses by default.

:func:`resolve_device` is the one device resolution of the package (``infer``, ``evaluate``
and ``train``). Nothing here reads images or writes files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from hdfd_cli import choices, io
from hdfd_cli.errors import CheckpointError, HdfdError, InputError
from hdfd_cli.methods.baselines import Method, OpticsMethod
from hdfd_cli.models.names import DEFAULT_MODEL as DEFAULT_MODEL
from hdfd_cli.models.names import SHIPPED_INDEX
from hdfd_cli.optics import OPTICS_KEY as OPTICS_KEY
from hdfd_cli.optics import Optics

logger = logging.getLogger(__name__)

CHECKPOINT_SUFFIXES = (".pt", ".pth", ".safetensors")
PRETRAINED_DIR = SHIPPED_INDEX.parent
PRETRAINED_INDEX = SHIPPED_INDEX.name
SATURATION_FRACTION = 0.005
"""Share of pixels within the top 5 % of a model's range that makes `infer` warn."""


from hdfd_cli.search_range import default_search_range_px as default_search_range_px  # noqa: E402
from hdfd_cli.search_range import searched_range_px  # noqa: E402

default_max_disparity_px = default_search_range_px
"""The name of `default_search_range_px` before 0.2.0 (removed in 0.3.0)."""


def resolve_device(device: str = "auto", local_rank: int | None = None):
    """Turn a ``--device`` value into a ``torch.device``.

    ``auto`` → CUDA when available, else CPU; ``cpu`` / ``cuda`` / ``cuda:N`` as given. With
    ``local_rank`` (a torchrun process), ``auto`` and a bare ``cuda`` become
    ``cuda:<local_rank>``.

    Raises:
        InputError: unknown device, or CUDA asked for but not available.
    """
    import torch

    name = device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and local_rank is not None:
        name = f"cuda:{local_rank}"
    try:
        resolved = torch.device(name)
    except (RuntimeError, ValueError):
        raise InputError(f"unknown device {device!r}; use auto, cpu or cuda[:N]") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} asked for, but CUDA is not available here")
    if resolved.type not in ("cpu", "cuda"):
        raise InputError(f"unsupported device {device!r}; use auto, cpu or cuda[:N]")
    return resolved


GUARD_MODES = choices.GUARD_MODES
"""How the guard combines SGBM and the network (`ModelMethod.guard_mode`)."""


@dataclass
class ModelMethod:
    """A loaded checkpoint behind the method interface of ``hdfd_cli.methods.baselines``.

    Attributes:
        name: display name (shipped name, file stem, or run folder for best/last.pt).
        inputs: the images its arch reads (``models.INPUTS[arch]``).
        model: the network, on ``device``, eval mode.
        info: the checkpoint's info dict (arch, preset, config, metrics...).
        source: the checkpoint path as given.
        sha256: hash of the checkpoint file.
        device: torch device it runs on.
        precision: precision asked for (``auto``, ``fp32``, ``bf16``).
        precision_used: what ``auto`` resolved to on this device.
        shipped: a shipped model (``spec`` was its name), not a file given by path.
        labelled: ``name`` was given by the user (``--label``), not derived.
        search_range_px: hypothesis range of a cost-volume model (None: 20 % of each
            image's width, see :func:`default_search_range_px`); others have a fixed range.
        estimate_optics: a model that uses optics estimates missing ones from the triplet
            (False: it runs without the defocus evidence instead).
        use_stereo_hint: False runs a HybridNet built with the SGBM hint with an empty one
            (ablations only).
        guard: a model that uses optics runs behind the stereo guard
            (`hdfd_cli.methods.guard`): the defocused image aligned first, then SGBM kept
            where it is reliable and the network taken where the evidence prefers it
            (False: the network alone).
        guard_mode: how the guard combines them: ``sgm`` (a semi-global matching of the
            stereo and blur costs with the network as a soft prior:
            `hdfd_cli.methods.prior_sgm`) or ``pick`` (per pixel, SGBM's map or the
            network's: `hdfd_cli.methods.guard`).
        last_guards: the guard's summaries of the last batch, in order (None without it).
        warmed: :meth:`warm_up` has run (it runs once per method, not once per run).
        warned: the warnings already given (each kind once per run).
    """

    name: str
    inputs: tuple[str, ...]
    model: Any
    info: dict[str, Any]
    source: str
    sha256: str
    device: Any
    precision: str
    precision_used: str
    shipped: bool = False
    labelled: bool = False
    search_range_px: float | None = None
    estimate_optics: bool = True
    use_stereo_hint: bool = True
    guard: bool = True
    guard_mode: str = "sgm"
    last_guards: list[dict[str, Any]] | None = field(default=None, repr=False, compare=False)
    warmed: bool = field(default=False, repr=False, compare=False)
    warned: set = field(default_factory=set, repr=False, compare=False)

    @property
    def uses_optics(self) -> bool:
        """The network reads (d_f, K) besides its images (HybridNet)."""
        return OPTICS_KEY in getattr(self.model, "optional_inputs", ())

    def describe(self) -> dict[str, Any]:
        """JSON-ready description, for sidecars and reports."""
        return {
            "kind": "checkpoint",
            "source": self.source,
            "sha256": self.sha256,
            "arch": self.info.get("arch"),
            "preset": self.info.get("preset"),
            "inputs": list(self.inputs),
            "device": str(self.device),
            "precision": self.precision_used,
            "guard": self.guard and self.uses_optics,
            **({"guard_mode": self.guard_mode} if self.guard and self.uses_optics else {}),
        }

    def warm_up(self) -> None:
        """Build the cached inference copy (BN folded, precision cast) on a small input, so
        that the first real batch's time is the forward pass only. Only the first call
        does any work (``predict`` rebuilds the copy by itself if the weights change)."""
        if self.warmed:
            return
        side = int(getattr(self.model, "stride", 64))
        blank = np.zeros((side, side, 3), np.float32)
        self._network_with_optics([dict.fromkeys(self.inputs, blank)])
        self.warmed = True

    def predict(self, images: dict[str, np.ndarray]) -> np.ndarray:
        """One triplet: name → float32 (H, W, 3) sRGB in [0, 1]; returns float32 (H, W) px."""
        return self.predict_batch([images])[0]

    def predict_batch(self, batch: Sequence[dict[str, Any]]) -> list[np.ndarray]:
        """Same-size triplets in one forward pass; returns float32 (H, W) px per triplet.

        A model that uses optics takes each triplet's from its ``optics`` entry (an
        :class:`~hdfd_cli.optics.Optics` or a (d_f, K) pair with NaN where unknown; absent:
        unknown); :meth:`predict_with_optics` also returns the optics it used.
        """
        optics = [Optics.from_array(images.get(OPTICS_KEY)) for images in batch]
        return [d for d, _ in self.predict_with_optics(batch, optics)]

    def predict_with_optics(
        self, batch: Sequence[dict[str, Any]], optics: Sequence[Optics] | None = None
    ) -> list[tuple[np.ndarray, Optics | None]]:
        """Same-size triplets in one forward pass: (float32 (H, W) px, the optics used) per
        triplet. The optics used are the given ones with the missing values the network
        estimated filled in (None for a model that takes no optics).

        Behind the guard (``guard`` and a model that uses optics) each triplet's defocused
        image is aligned first and the network's output is guarded against SGBM; a triplet
        whose blur contradicts its optics runs again without them (optics used: ``off``).
        """
        if not (self.guard and self.uses_optics):
            self.last_guards = None
            return self._network_with_optics(batch, optics)
        from hdfd_cli.methods.guard import align_defocus

        aligned, alignments = [], []
        for images in batch:
            alignment = None
            if "defocus" in images and "left" in images:
                defocus, alignment = align_defocus(images["left"], images["defocus"])
                images = {**images, "defocus": defocus}
            aligned.append(images)
            alignments.append(alignment)
        results = self._network_with_optics(aligned, optics)
        guarded = []
        self.last_guards = []
        for images, (network_px, used), alignment in zip(aligned, results, alignments):
            disparity_px, used, summary = self._guarded(images, network_px, used)
            if alignment is not None:
                summary["defocus_alignment"] = alignment.as_dict()
            guarded.append((disparity_px, used))
            self.last_guards.append(summary)
        return guarded

    def _guarded(
        self, images: dict[str, Any], network_px: np.ndarray, used: Optics | None
    ) -> tuple[np.ndarray, Optics | None, dict[str, Any]]:
        """The guard on one triplet (see :meth:`predict_with_optics`): the disparity, the
        optics used and the guard's JSON-ready summary."""
        from hdfd_cli.methods.guard import AGREEMENT_MIN, guard_disparity

        width_px = images["left"].shape[1]
        range_px = searched_range_px(self.search_range_px, width_px)
        combine = guard_disparity
        if self.guard_mode == "sgm":
            combine = self._sgm_or_pick(images["left"].shape[:2], network_px, range_px)
        rows = used.as_array() if used is not None else None
        result = combine(images, rows, network_px, range_px)
        if not result.blur_used and not math.isnan(result.blur_agreement):
            self._warn_once(
                "blur",
                "%s: the defocused image's blur contradicts the optics "
                "(only %.0f %% of the checked pixels fit them, need %.0f %%); "
                "running without the blur (wrong focus_disparity_px/K, or no "
                "blur?)",
                self.name,
                100 * result.blur_agreement,
                100 * AGREEMENT_MIN,
            )
            network_px, _ = self._network_with_optics([images], [Optics()], estimate=False)[0]
            result = combine(images, None, network_px, range_px)
            used = Optics(source="off")
        elif used is not None and result.blur_used and math.isfinite(result.blur_agreement):
            # the share of checked pixels whose blur the optics explain: their confidence
            used = dataclasses.replace(used, confidence=round(result.blur_agreement, 4))
        return result.disparity_px, used, result.as_dict()

    def _sgm_or_pick(self, size_hw: tuple[int, int], network_px: np.ndarray, range_px: float):
        """`prior_sgm.prior_sgm_disparity`, or the pick guard (warned about once) when its
        volumes would exceed ``HDFD_SGM_MAX_GIB`` (`hdfd_cli.limits.sgm_max_gib`)."""
        from hdfd_cli.limits import SGM_MAX_GIB_ENV, sgm_max_gib
        from hdfd_cli.methods.guard import guard_disparity
        from hdfd_cli.methods.prior_sgm import prior_sgm_disparity, volume_gib

        needed, budget = volume_gib(size_hw, network_px, range_px), sgm_max_gib()
        if needed <= budget:
            return prior_sgm_disparity
        self._warn_once(
            "sgm-memory",
            "%s: the sgm guard would need %.1f GiB for a %dx%d image (%s=%.1f): "
            "using --guard-mode pick for it",
            self.name,
            needed,
            size_hw[1],
            size_hw[0],
            SGM_MAX_GIB_ENV,
            budget,
        )
        return guard_disparity

    def _network_with_optics(
        self,
        batch: Sequence[dict[str, Any]],
        optics: Sequence[Optics] | None = None,
        estimate: bool | None = None,
    ) -> list[tuple[np.ndarray, Optics | None]]:
        """The network alone: (float32 (H, W) px, the optics used) per triplet; ``estimate``
        overrides ``estimate_optics`` for this call."""
        import torch

        from hdfd_cli.models import predict_with_optics

        tensors = {}
        for name in self.inputs:
            arrays = [images[name] for images in batch]
            # one triplet: a view, not a copy (predict copies while padding anyway)
            stacked = arrays[0][None] if len(arrays) == 1 else np.stack(arrays)
            tensor = torch.from_numpy(np.ascontiguousarray(stacked)).permute(0, 3, 1, 2)
            if self.device.type == "cuda":
                tensor = tensor.pin_memory().to(self.device, non_blocking=True)
            tensors[name] = tensor
        range_px = self._network_range_px(batch)
        if not self.uses_optics:
            prediction = predict_with_optics(self.model, tensors, precision=self.precision_used)
            out = prediction.disparity[:, 0].float().cpu().numpy()
            return [(np.ascontiguousarray(d), None) for d in out]
        given = list(optics) if optics is not None else [Optics()] * len(batch)
        rows = np.stack([o.as_array() for o in given])
        prediction = predict_with_optics(
            self.model,
            tensors,
            precision=self.precision_used,
            optics=torch.from_numpy(rows).to(self.device),
            search_range_px=range_px,
            estimate_optics=self.estimate_optics if estimate is None else estimate,
            use_stereo_hint=self.use_stereo_hint,
        )
        out = prediction.disparity[:, 0].float().cpu().numpy()
        estimated = prediction.estimated_optics
        used = (
            given
            if estimated is None
            else [o.filled(row) for o, row in zip(given, estimated.tolist())]
        )
        self._warn_estimated(estimated, rows)
        self._warn_saturated(out, range_px)
        return [(np.ascontiguousarray(d), o) for d, o in zip(out, used)]

    def _network_range_px(self, batch: Sequence[dict[str, Any]]) -> float:
        """The range the network searches on a batch: the requested one; without one, the
        default narrowed to the scenes' own range on large images
        (`hdfd_cli.search_range.network_range_px`, the largest over the batch)."""
        from hdfd_cli.search_range import NETWORK_MIN_RANGE_PX, network_range_px

        width_px = batch[0][self.inputs[0]].shape[1]
        range_px = searched_range_px(self.search_range_px, width_px)
        if self.search_range_px is not None or not {"left", "right"} <= set(self.inputs):
            return range_px
        if range_px <= NETWORK_MIN_RANGE_PX:  # nothing to narrow at this width
            return range_px
        from hdfd_cli.sgbm import scene_range_px

        scenes = [scene_range_px(i["left"], i["right"], range_px) for i in batch]
        known = [s for s in scenes if s is not None]
        return network_range_px(range_px, max(known) if len(known) == len(scenes) else None)

    def check_range(self, ground_truth_px: np.ndarray | None) -> None:
        """Warn (once) when a ground truth reaches beyond the range the model searches."""
        if ground_truth_px is None or not self.uses_optics:
            return
        finite = ground_truth_px[np.isfinite(ground_truth_px)]
        range_px = searched_range_px(self.search_range_px, ground_truth_px.shape[1])
        if finite.size and float(finite.max()) > range_px:
            self._warn_once(
                "gt-range",
                "%s: ground truth reaches %.0f px, beyond the %.0f px "
                "this model searches (pass --max-disparity)",
                self.name,
                float(finite.max()),
                range_px,
            )

    def _warn_once(self, kind: str, message: str, *args: Any) -> None:
        if kind not in self.warned:
            self.warned.add(kind)
            logger.warning(message, *args)

    def _warn_estimated(self, estimated, given: np.ndarray) -> None:
        """Optics that were missing and were estimated from the triplet: say so, once."""
        if estimated is None:
            return
        for row, known in zip(estimated.tolist(), given.tolist()):
            if not all(math.isfinite(v) for v in row):
                continue
            parts = [
                text
                for text, ok in (
                    (f"focus disparity {row[0]:.1f} px", known[0]),
                    (f"K {row[1]:.3f}", known[1]),
                )
                if not math.isfinite(ok)
            ]
            self._warn_once(
                "optics",
                "%s: optics missing (no focus_disparity_px/K in meta.json "
                "or on the command line); estimated from the triplet: %s",
                self.name,
                ", ".join(parts) or "none",
            )
            return

    def _warn_saturated(self, disparities: np.ndarray, range_px: float) -> None:
        """Predictions piling up at the top of the range: the scene may exceed it."""
        top = disparities >= 0.95 * range_px
        if top.size and float(top.mean()) > SATURATION_FRACTION:
            self._warn_once(
                "range",
                "%s: %.1f %% of the pixels are at the top of the %.0f px "
                "disparity range; the scene may reach beyond it (raise "
                "--max-disparity)",
                self.name,
                100.0 * float(top.mean()),
                range_px,
            )


def shipped_models() -> dict[str, dict[str, Any]]:
    """The models shipped in ``hdfd_cli/pretrained``: name -> entry of ``models.json``.

    Each entry holds ``file`` (the safetensors file next to the index), ``arch``, ``preset``,
    the training recipe and the metrics it reached. Empty when nothing is shipped.
    """
    index = SHIPPED_INDEX
    if not index.is_file():
        return {}
    return dict(io.read_json(index))


def shipped_model_path(name: str) -> Path:
    """Checkpoint file of the shipped model ``name``.

    Raises:
        InputError: no shipped model has that name (the message lists the names).
    """
    models = shipped_models()
    if name not in models:
        names = ", ".join(sorted(models)) or "none are installed"
        raise InputError(f"{name}: no such checkpoint file or shipped model (shipped: {names})")
    path = PRETRAINED_DIR / models[name]["file"]
    if not path.is_file():
        raise InputError(f"{path}: shipped model {name!r} is listed but its file is missing")
    return path


def _is_model_name(spec: str) -> bool:
    """A bare word without a checkpoint suffix that is not an existing file is a name."""
    path = Path(spec)
    return (
        len(path.parts) == 1
        and path.suffix.lower() not in CHECKPOINT_SUFFIXES
        and not path.exists()
    )


def _display_name(spec: str, path: Path) -> str:
    """Shipped name, else the file stem (the run folder's name for ``best``/``last``)."""
    if _is_model_name(spec):
        return spec
    if path.stem in ("best", "last") and path.resolve().parent.name:
        return path.resolve().parent.name
    return path.stem


def resolve_model(
    spec: str = DEFAULT_MODEL,
    device: str = "auto",
    precision: str = "auto",
    label: str | None = None,
    search_range_px: float | None = None,
    estimate_optics: bool = True,
    guard: bool = True,
    guard_mode: str = "sgm",
) -> ModelMethod:
    """Turn a ``--model`` value into a runnable method.

    ``spec`` is a checkpoint path (``.pt``/``.pth``/``.safetensors``) or the name of a shipped
    model (``shipped_models()``: dfd, stereo, fusion). Its ``name`` (the label of report rows)
    is ``label`` when given, else derived from ``spec`` (:func:`_display_name`).

    Raises:
        InputError: no such file or shipped model, unknown suffix, bad device or precision.
        CheckpointError: the file is not a loadable checkpoint (corrupt, truncated...).
    """
    from hdfd_cli.models import INPUTS
    from hdfd_cli.models.inference import precision_choice

    if guard_mode not in GUARD_MODES:
        raise InputError(f"guard mode must be one of {', '.join(GUARD_MODES)}, got {guard_mode!r}")
    shipped = _is_model_name(spec)
    path = shipped_model_path(spec) if shipped else Path(spec)
    if not path.is_file():
        raise InputError(f"{spec}: no such checkpoint file")
    if path.suffix.lower() not in CHECKPOINT_SUFFIXES:
        raise InputError(f"{spec}: not a checkpoint (expected {', '.join(CHECKPOINT_SUFFIXES)})")
    run_device = resolve_device(device)
    model, info = _load_checkpoint(path, run_device)
    arch = info.get("arch") or getattr(model, "arch", None)
    if arch not in INPUTS:
        raise CheckpointError(f"{spec}: checkpoint has unknown arch {arch!r}")
    precision_used, reason = precision_choice(precision, run_device, arch)
    logger.info(
        "%s: %s on %s, precision %s%s",
        label or _display_name(spec, path),
        arch,
        run_device,
        precision_used,
        f" ({reason})" if reason else "",
    )
    return ModelMethod(
        name=label or _display_name(spec, path),
        inputs=tuple(INPUTS[arch]),
        model=model,
        info={**info, "arch": arch},
        source=str(spec),
        sha256=_sha256(path),
        device=run_device,
        precision=precision,
        precision_used=precision_used,
        shipped=shipped,
        labelled=bool(label),
        search_range_px=search_range_px,
        estimate_optics=estimate_optics,
        guard=guard,
        guard_mode=guard_mode,
    )


def _load_checkpoint(path: Path, device) -> tuple[Any, dict[str, Any]]:
    from hdfd_cli.models.checkpoint import load_checkpoint

    try:
        model, info = load_checkpoint(path, map_location="cpu")
    except HdfdError:
        raise
    except Exception as err:  # torch/safetensors raise many types on a damaged file
        raise CheckpointError(
            f"{path}: cannot load checkpoint ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else 'no detail'})"
        ) from None
    return model.to(device).eval(), dict(info)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def distinct_names(methods: Sequence[Method]) -> list[Method]:
    """Give methods that share a derived name distinct ones, so report rows can be told apart.

    Among methods sharing a name, a shipped model becomes ``NAME (shipped)`` and a checkpoint
    file its path as given (``runs/fusion/best.pt``); names the user gave (``--label``) and
    baselines are kept. Names still shared (the same file twice) get ``#2``, ``#3``...
    """
    counts = Counter(m.name for m in methods)
    renamed = [_qualified(m) if counts[m.name] > 1 else m for m in methods]
    seen: Counter[str] = Counter()
    unique = []
    for method in renamed:
        seen[method.name] += 1
        if seen[method.name] > 1:
            method = dataclasses.replace(method, name=f"{method.name}#{seen[method.name]}")
        unique.append(method)
    return unique


def _qualified(method: Method) -> Method:
    """A clashing derived name made explicit (see :func:`distinct_names`)."""
    if not isinstance(method, ModelMethod) or method.labelled:
        return method
    name = f"{method.name} (shipped)" if method.shipped else method.source
    return dataclasses.replace(method, name=name)


def method_batch_predict(method: Method, batch: Sequence[dict[str, np.ndarray]]):
    """Run a method on same-size triplets (one forward pass when it supports batches)."""
    batch_fn = getattr(method, "predict_batch", None)
    if batch_fn is not None:
        return batch_fn(batch)
    return [method.predict(images) for images in batch]


def method_predict_with_optics(
    method: Method, batch: Sequence[dict[str, np.ndarray]], optics: Sequence[Optics | None]
) -> list[tuple[np.ndarray, Optics | None]]:
    """:func:`method_batch_predict` with each triplet's optics given, and the optics used
    returned with its disparity (None for a method that takes no optics)."""
    if getattr(method, "uses_optics", False):
        with_optics = cast(OpticsMethod, method)
        return with_optics.predict_with_optics(batch, [o or Optics() for o in optics])
    return [(d, None) for d in method_batch_predict(method, batch)]
