"""The typed result of a fit, and its ``.npz`` file.

File keys (``artiseg fit --out``): ``labels`` (D, H, W) int, 0 = none, 1..R; ``posterior`` (R+1, D, H, W)
float32; ``poses`` (T, R, 4, 4) float64 ``frame_from_ref`` in world units (``poses[0]`` is the identity);
``spacing`` (3,); ``origin`` (3,); and the diagnostics ``frame_loglik`` (T,), ``sigma`` (T, R),
``iterations`` (T,), ``converged`` (T,), ``alpha`` (R+1,), ``beta`` (), ``format_version`` () and
``timings_json`` / ``history_json`` (JSON text); where known, how the result was made: ``config_json`` (the fit's
:class:`~artiseg.config.fit.FitConfig`, as :func:`~artiseg.config.fit.config_to_dict` writes it) and ``carve_json`` (the
:class:`~artiseg.config.carve.CarveOptions` of volumes that ``artiseg fit`` carved from silhouettes). Files without them
(older versions) still load. The confidence of the labels (:class:`Confidence`, :mod:`artiseg.core.confidence`):
``margin`` (D, H, W) float32 voxel^2 (NaN off the object), ``part_decided``, ``part_merge_cost``, ``part_separation`` (R,) float64,
``part_closest`` (R,) int, ``part_identified`` (R,) bool, ``decided_margin`` (); and ``part_count_json``, the
candidate counts of ``fit(parts="auto")`` (:class:`PartCount`).
Where the shape was refined against the silhouettes (:class:`ShapeRefinement`): ``refined_labels`` (D, H, W) int64,
``phantom_score`` (D, H, W) float32 and ``refine_json`` (its options).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..checks import check_device, check_rigid, check_vector3
from ..config.carve import CarveOptions
from ..config.fit import FitConfig, config_from_dict, config_to_dict
from ..errors import ConfigError, InputError, InputTypeError, ResultFileError
from ..io.atomic import save_npz_atomic
from ..io.readers import read_npz
from ..io.volumes import VolumeSequence
from .state import IterationRecord

__all__ = ["FrameDiagnostics", "Confidence", "PartCount", "ShapeRefinement", "FitResult", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_REQUIRED = ("labels", "posterior", "poses", "spacing", "origin")


@dataclasses.dataclass(eq=False)
class FrameDiagnostics:
    """Per-frame diagnostics of the last pose refinement.

    Attributes:
        loglik: ``(T,)`` expected log-likelihood of each frame's evidence (frame 0: 0).
        sigma: ``(T, R)`` noise level of every part in every frame (world units).
        iterations: ``(T,)`` pose-solver iterations (the most over parts).
        converged: ``(T,)`` bool, every part's pose step fell below ``pose.tol`` (or gained less than the float32
            cost resolves) within ``pose.final_iterations`` (the default 8 is a budget that the refinement often
            spends: False there is not a failure, the EPE of the benchmark is measured with it).
    """

    loglik: Tensor
    sigma: Tensor
    iterations: Tensor
    converged: Tensor


@dataclasses.dataclass(eq=False)
class Confidence:
    """How clearly the data decide the labels, measured from the fit itself, without ground truth
    (:mod:`artiseg.core.confidence` defines each measure).

    Attributes:
        margin: ``(D, H, W)`` float32, voxel^2: how much better, summed over frames, the voxel's own part's fitted
            motion explains it than the best other part's; NaN off the object. Decided: ``>= decided_margin``.
        decided: ``(R,)`` the fraction of each part's voxels that are decided.
        merge_cost: ``(R,)`` voxel^2 per voxel and frame: what one rigid motion for the part and its closest
            neighbour loses against their own motions (``inf``: no neighbour).
        separation: ``(R,)`` voxels: how far apart the part's and its closest neighbour's motions carry the smaller
            one's voxels (95th percentile over frames).
        closest: ``(R,)`` int64: that neighbour, 1..R (0: none).
        identified: ``(R,)`` bool: the part is told apart from every neighbour.
        decided_margin: the threshold of a decided voxel, voxel^2.
    """

    margin: Tensor
    decided: Tensor
    merge_cost: Tensor
    separation: Tensor
    closest: Tensor
    identified: Tensor
    decided_margin: float = 1.0

    def unidentified(self) -> dict[int, int]:
        """``{part: the part it cannot be told from}`` (labels 1..R; 0: an empty part, told from nothing)."""
        return {i + 1: int(self.closest[i]) for i in torch.nonzero(~self.identified.cpu()).flatten().tolist()}

    def decided_fraction(self) -> float:
        """The fraction of the labelled voxels whose margin is decided."""
        m = self.margin[torch.isfinite(self.margin) | (self.margin == float("inf"))]
        return float((m >= self.decided_margin).float().mean()) if m.numel() else 0.0

    def summary(self) -> str:
        """One line: decided voxels, and the parts that cannot be told apart."""
        lost = self.unidentified()
        text = f"{self.decided_fraction():.0%} of the labelled voxels decided by the motion (margin >= " \
               f"{self.decided_margin:g} voxel^2); "  # fmt: skip
        if not lost:
            return text + f"all {len(self.identified)} parts told apart"
        told = ", ".join(f"{p} from {q}" if q else f"{p} (empty)" for p, q in lost.items())
        return text + f"not told apart: part {told}"


@dataclasses.dataclass(frozen=True)
class PartCount:
    """How ``fit(parts="auto")`` chose the part count.

    Attributes:
        chosen: the count of the result.
        tried: ``(parts, identified parts)`` of every fit it ran, in order (upward from 2 parts, at most
            ``max_parts``).
        max_parts: the most parts it could choose.
        scores: the score of each fit of ``tried``, the least share of a part's voxels that the motion decides,
            each share taken at its lower confidence bound (``parts.share_z``; :mod:`artiseg.core.partcount`); empty
            in files written before it was recorded.
    """

    chosen: int
    tried: tuple[tuple[int, int], ...]
    max_parts: int
    scores: tuple[float, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return {"chosen": self.chosen, "tried": [list(t) for t in self.tried], "max_parts": self.max_parts,
                "scores": list(self.scores)}  # fmt: skip


@dataclasses.dataclass(eq=False)
class ShapeRefinement:
    """Frame 0's shape refined against every frame's silhouettes (:func:`artiseg.hull.refine_shape`).

    Attributes:
        labels: ``(D, H, W)`` int64, the fit's labels with the phantom voxels set to 0 (the fitted label elsewhere).
        score: ``(D, H, W)`` float, the phantom score of every labelled voxel (voxels, in ``[-inside_clip, clip]``: the
            mean over frames of how far its moved centre lies outside the silhouettes; above the threshold:
            phantom); NaN on voxels of label 0 and on voxels that no camera of any frame sees.
        options: the :class:`~artiseg.config.refine.RefineOptions` fields it was made with.
    """

    labels: Tensor
    score: Tensor
    options: dict[str, float]

    @property
    def shape(self) -> Tensor:
        """``(D, H, W)`` bool, the refined frame-0 shape."""
        return self.labels > 0

    def posterior(self, posterior: Tensor) -> Tensor:
        """A posterior ``(R + 1, D, H, W)`` with the parts' probability of every phantom voxel given to label 0."""
        phantom = (self.labels == 0).to(posterior.device)
        parts = posterior[1:] * ~phantom
        return torch.cat([1.0 - parts.sum(0, keepdim=True), parts]).clamp(0.0, 1.0)

    def to(self, device: torch.device | str) -> ShapeRefinement:
        """This refinement with its tensors on ``device``."""
        return dataclasses.replace(self, labels=self.labels.to(device), score=self.score.to(device))


@dataclasses.dataclass(eq=False, repr=False)
class FitResult:
    """A segmentation of frame 0 into parts and the motion of every part.

    Attributes:
        labels: ``(D, H, W)`` int64, 0 = no part, 1..R.
        posterior: ``(R + 1, D, H, W)`` float32, the probability of each label (outside the object: label 0).
        poses: ``(T, R, 4, 4)`` float64 ``frame_from_ref`` in world units; ``poses[0]`` is the identity.
        spacing, origin: ``(3,)`` float64 of the grid, on the CPU whatever the device of the fit (grid metadata,
            like a tensor's shape; :meth:`to` leaves them there).
        diagnostics: :class:`FrameDiagnostics`.
        alpha: ``(R + 1,)``, beta: float: the estimated MRF parameters.
        history: one :class:`~artiseg.core.state.IterationRecord` per EM iteration.
        converged: EM stopped because labels stopped changing.
        timings: seconds per stage.
        config: the options of the fit (None where unknown: a file from before they were recorded).
        carve: the carving options (``CarveOptions`` fields, enums as their values) where the fit's volumes were
            carved from silhouettes by ``artiseg fit``; None otherwise or where unknown.
        confidence: how clearly the data decide the labels (:class:`Confidence`); None for files from before.
        part_count: how ``parts="auto"`` chose the count (:class:`PartCount`); None for a given count.
        refinement: frame 0's shape refined against the silhouettes of every frame (:class:`ShapeRefinement`,
            ``artiseg fit`` on silhouettes makes it), which the exports use; None where it was not refined.
    """

    labels: Tensor
    posterior: Tensor
    poses: Tensor
    spacing: Tensor
    origin: Tensor
    diagnostics: FrameDiagnostics
    alpha: Tensor
    beta: float
    history: list[IterationRecord]
    converged: bool
    timings: dict[str, float]
    config: FitConfig | None = None
    carve: dict[str, Any] | None = None
    confidence: Confidence | None = None
    part_count: PartCount | None = None
    refinement: ShapeRefinement | None = None

    @property
    def parts(self) -> int:
        """R."""
        return int(self.poses.shape[1])

    def carve_options(self) -> CarveOptions:
        """The carving options this result's volumes were carved with (the defaults where it records none)."""
        return CarveOptions(**(self.carve or {}))

    def __repr__(self) -> str:
        shape = "x".join(map(str, self.labels.shape))
        return (f"FitResult(parts={self.parts}, frames={self.poses.shape[0]}, grid={shape}, "
                f"device={self.labels.device}, converged={self.converged})")  # fmt: skip

    def same_grid(self, sequence: VolumeSequence) -> bool:
        """Whether the labels lie on the grid of ``sequence`` (its shape, spacing and origin): a start or a refit
        from this result reads the same voxels as the same places."""
        return (
            tuple(self.labels.shape) == tuple(sequence.volumes.shape[1:])
            and torch.allclose(self.spacing.double(), sequence.spacing.double().cpu())
            and torch.allclose(self.origin.double(), sequence.origin.double().cpu())
        )

    def to(self, device: torch.device | str) -> FitResult:
        """This result with its tensors on ``device`` (dtypes unchanged; ``spacing`` and ``origin`` stay on the
        CPU). A dtype is refused: labels are integers, and the posterior's float32 is what a result file holds."""
        if isinstance(device, torch.dtype):
            raise InputTypeError(f"FitResult.to takes a device, not a dtype ({device}): its tensors keep their dtypes")
        device = check_device(device, "FitResult.to")

        def move(x: Tensor) -> Tensor:
            return x.to(device)

        d = self.diagnostics
        diagnostics = FrameDiagnostics(move(d.loglik), move(d.sigma), move(d.iterations), move(d.converged))
        c = self.confidence
        confidence = None if c is None else dataclasses.replace(
            c, margin=move(c.margin), decided=move(c.decided), merge_cost=move(c.merge_cost), separation=move(c.separation),
            closest=move(c.closest),
            identified=move(c.identified),
        )  # fmt: skip
        return dataclasses.replace(
            self, labels=move(self.labels), posterior=move(self.posterior), poses=move(self.poses),
            diagnostics=diagnostics, alpha=move(self.alpha), confidence=confidence,
            refinement=None if self.refinement is None else self.refinement.to(device),
        )  # fmt: skip

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of the result file."""
        d = self.diagnostics
        return {
            "labels": self.labels.cpu().numpy().astype(np.int64),
            "posterior": self.posterior.cpu().numpy().astype(np.float32),
            "poses": self.poses.cpu().numpy().astype(np.float64),
            "spacing": self.spacing.cpu().numpy(),
            "origin": self.origin.cpu().numpy(),
            "frame_loglik": d.loglik.cpu().numpy(),
            "sigma": d.sigma.cpu().numpy(),
            "iterations": d.iterations.cpu().numpy(),
            "converged": d.converged.cpu().numpy(),
            "alpha": self.alpha.cpu().numpy(),
            "beta": np.asarray(self.beta),
            "em_converged": np.asarray(self.converged),
            "format_version": np.asarray(FORMAT_VERSION),
            "timings_json": np.asarray(json.dumps(self.timings)),
            "history_json": np.asarray(json.dumps([record.as_dict() for record in self.history])),
            **({} if self.config is None else {"config_json": np.asarray(json.dumps(config_to_dict(self.config)))}),
            **({} if self.carve is None else {"carve_json": np.asarray(json.dumps(self.carve))}),
            **({} if self.confidence is None else _confidence_arrays(self.confidence)),
            **(
                {}
                if self.part_count is None
                else {"part_count_json": np.asarray(json.dumps(self.part_count.as_dict()))}
            ),
            **({} if self.refinement is None else _refinement_arrays(self.refinement)),
        }

    def save(self, path: str | Path) -> Path:
        """Write the result to ``.npz`` atomically (never a half file); the name must end in ``.npz``. Refuses a
        ``config`` or ``carve`` that :meth:`load` would refuse."""
        if Path(path).suffix.lower() != ".npz":
            raise InputError(f"{path}: a result is an .npz archive, so its name must end in .npz")
        if self.config is not None and not isinstance(self.config, FitConfig):
            raise InputTypeError(f"FitResult.config must be a FitConfig or None, got {type(self.config).__name__}")
        if self.carve is not None and not _is_carve_record(self.carve):
            raise InputError(f"FitResult.carve must be CarveOptions fields (CarveOptions(...).as_dict()) or None, "
                             f"got {self.carve!r:.80}")  # fmt: skip
        return save_npz_atomic(path, self.arrays())

    @classmethod
    def load(cls, path: str | Path) -> FitResult:
        """Read a result file written by :meth:`save` (or any file with the required keys)."""
        arrays = read_npz(path)
        missing = [k for k in _REQUIRED if k not in arrays]
        if missing:
            raise ResultFileError(
                f"{path} is not an artiseg result: missing key(s) {', '.join(missing)} (found {', '.join(sorted(arrays))})"
            )
        raw = np.asarray(arrays.get("format_version", FORMAT_VERSION))
        if raw.shape != () or raw.dtype.kind not in "iu" or int(raw) < 1:
            raise ResultFileError(
                f"{path}: format_version must be a whole number >= 1, got {raw!r}; the file is damaged"
            )
        version = int(raw)
        if version > FORMAT_VERSION:
            raise ResultFileError(
                f"{path} has result format {version}, newer than this artiseg ({FORMAT_VERSION}); upgrade artiseg"
            )
        for key, kinds in (("poses", "f"), ("posterior", "f"), ("labels", "iu")):
            if arrays[key].dtype.kind not in kinds:
                what = "integers" if kinds == "iu" else "floats"
                raise ResultFileError(f"{path}: {key} must hold {what}, got dtype {arrays[key].dtype}")
        poses = torch.from_numpy(arrays["poses"]).double()
        labels = torch.from_numpy(arrays["labels"]).long()
        posterior = torch.from_numpy(arrays["posterior"]).float()
        if poses.ndim != 4 or poses.shape[-2:] != (4, 4):
            raise ResultFileError(f"{path}: poses must be (T, R, 4, 4), got {tuple(poses.shape)}")
        # a damaged file, not rounding: fits write exact rotations (1e-3 leaves room for other writers' float32)
        check_rigid(
            poses, f"{path}: poses", tol=1e-3, row_tol=1e-6, error=ResultFileError, hint="; the file is damaged"
        )
        if not bool(torch.isfinite(posterior).all()) or bool((posterior < 0).any() | (posterior > 1).any()):
            raise ResultFileError(f"{path}: posterior must hold probabilities in [0, 1]; the file is damaged")
        if labels.ndim != 3 or posterior.ndim != 4 or posterior.shape[1:] != labels.shape:
            raise ResultFileError(
                f"{path}: labels {tuple(labels.shape)} and posterior {tuple(posterior.shape)} must be (D, H, W) and "
                "(R + 1, D, H, W) on one grid; the file is damaged"
            )
        if posterior.shape[0] != poses.shape[1] + 1:
            raise ResultFileError(
                f"{path}: poses {tuple(poses.shape)} hold {poses.shape[1]} parts but posterior "
                f"{tuple(posterior.shape)} holds {posterior.shape[0] - 1} (and label 0); the file is damaged"
            )
        t, r = poses.shape[:2]
        if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) > r):
            raise ResultFileError(f"{path}: labels must lie in 0..{r} (the result has {r} parts), "
                                  f"got {int(labels.min())}..{int(labels.max())}")  # fmt: skip
        try:
            spacing = check_vector3(arrays["spacing"], "spacing", positive=True)
            origin = check_vector3(arrays["origin"], "origin")
        except (InputError, InputTypeError) as err:
            raise ResultFileError(f"{path}: {err}") from None

        def get(key: str, default: np.ndarray) -> Tensor:
            return torch.from_numpy(np.asarray(arrays.get(key, default)))

        def text(key: str, default: Any) -> Any:
            if key not in arrays:
                return default
            try:
                return json.loads(str(arrays[key]))
            except ValueError:
                raise ResultFileError(f"{path}: {key} is not valid JSON; the file is damaged") from None

        diagnostics = FrameDiagnostics(
            loglik=get("frame_loglik", np.zeros(t)),
            sigma=get("sigma", np.zeros((t, r))),
            iterations=get("iterations", np.zeros(t, dtype=np.int64)),
            converged=get("converged", np.ones(t, dtype=bool)),
        )
        return cls(
            labels=labels,
            posterior=posterior,
            poses=poses,
            spacing=spacing,
            origin=origin,
            diagnostics=diagnostics,
            alpha=get("alpha", np.zeros(r + 1)),
            beta=float(arrays.get("beta", 0.0)),
            history=_history(text("history_json", []), path),
            converged=bool(arrays.get("em_converged", True)),
            timings=text("timings_json", {}),
            config=_config(text("config_json", None), path),
            carve=_carve(text("carve_json", None), path),
            confidence=_confidence(arrays, labels.shape, r, path),
            part_count=_part_count(text("part_count_json", None), path),
            refinement=_refinement(arrays, labels, text("refine_json", None), path),
        )


def _history(data: Any, path: str | Path) -> list[IterationRecord]:
    """The EM iterations recorded in ``history_json`` (a list of :meth:`IterationRecord.as_dict` dicts)."""
    if not isinstance(data, list):
        raise ResultFileError(f"{path}: history_json must be a list of EM iterations; the file is damaged")
    try:
        return [IterationRecord.from_dict(item) for item in data]
    except ValueError as err:
        raise ResultFileError(f"{path}: history_json: {err}; the file is damaged") from None


def _config(data: Any, path: str | Path) -> FitConfig | None:
    if data is None:
        return None
    if not isinstance(data, dict):
        raise ResultFileError(f"{path}: config_json must be a table of config sections; the file is damaged")
    try:
        return config_from_dict(data)
    except ConfigError as err:
        raise ResultFileError(
            f"{path}: config_json, the fit's recorded options, does not load ({err}); the file is damaged"
        ) from None


def _is_carve_record(data: object) -> bool:
    """Whether ``data`` is a dict of :class:`~artiseg.config.carve.CarveOptions` fields that make valid options."""
    try:
        CarveOptions(**data)  # type: ignore[arg-type]
    except (TypeError, InputError):
        return False
    return isinstance(data, dict)


def _carve(data: Any, path: str | Path) -> dict[str, Any] | None:
    if data is not None and not _is_carve_record(data):
        raise ResultFileError(f"{path}: carve_json is not a set of carving options; the file is damaged")
    return data


_CONFIDENCE = ("margin", "part_decided", "part_merge_cost", "part_separation", "part_closest", "part_identified")


def _confidence_arrays(c: Confidence) -> dict[str, np.ndarray]:
    return {
        "margin": c.margin.cpu().numpy().astype(np.float32),
        "part_decided": c.decided.cpu().numpy().astype(np.float64),
        "part_merge_cost": c.merge_cost.cpu().numpy().astype(np.float64),
        "part_separation": c.separation.cpu().numpy().astype(np.float64),
        "part_closest": c.closest.cpu().numpy().astype(np.int64),
        "part_identified": c.identified.cpu().numpy().astype(bool),
        "decided_margin": np.asarray(float(c.decided_margin)),
    }


def _confidence(
    arrays: dict[str, np.ndarray], shape: tuple[int, ...], parts: int, path: str | Path
) -> Confidence | None:
    """The :class:`Confidence` of a result file (None where it has none: files from before)."""
    have = [k for k in _CONFIDENCE if k in arrays]
    if not have:
        return None
    if len(have) != len(_CONFIDENCE):
        missing = ", ".join(k for k in _CONFIDENCE if k not in arrays)
        raise ResultFileError(f"{path}: the confidence arrays are incomplete (missing {missing}); the file is damaged")
    margin = arrays["margin"]
    if margin.shape != tuple(shape) or margin.dtype.kind != "f":
        raise ResultFileError(f"{path}: margin must be floats on the labels' grid {tuple(shape)}, got "
                              f"{margin.dtype} {margin.shape}; the file is damaged")  # fmt: skip
    per_part = {}
    kinds_of = {"part_decided": "f", "part_merge_cost": "f", "part_separation": "f", "part_closest": "iu",
                "part_identified": "b"}  # fmt: skip
    for key, kinds in kinds_of.items():
        a = arrays[key]
        if a.shape != (parts,) or a.dtype.kind not in kinds:
            raise ResultFileError(f"{path}: {key} must be ({parts},) {'floats' if kinds == 'f' else kinds}, got "
                                  f"{a.dtype} {a.shape}; the file is damaged")  # fmt: skip
        per_part[key] = torch.from_numpy(np.ascontiguousarray(a))
    closest = per_part["part_closest"].long()
    if parts and (int(closest.min()) < 0 or int(closest.max()) > parts):
        raise ResultFileError(f"{path}: part_closest must lie in 0..{parts}; the file is damaged")
    threshold = np.asarray(arrays.get("decided_margin", 1.0))
    if threshold.shape != () or threshold.dtype.kind not in "fiu" or not np.isfinite(threshold):
        raise ResultFileError(f"{path}: decided_margin must be a number; the file is damaged")
    return Confidence(
        margin=torch.from_numpy(np.ascontiguousarray(margin)).float(), decided=per_part["part_decided"].double(),
        merge_cost=per_part["part_merge_cost"].double(), separation=per_part["part_separation"].double(), closest=closest, identified=per_part["part_identified"].bool(),
        decided_margin=float(threshold),
    )  # fmt: skip


def _part_count(data: Any, path: str | Path) -> PartCount | None:
    if data is None:
        return None
    try:
        tried = tuple((int(a), int(b)) for a, b in data["tried"])
        scores = tuple(float(v) for v in data.get("scores", ()))
        return PartCount(chosen=int(data["chosen"]), tried=tried, max_parts=int(data["max_parts"]), scores=scores)
    except (TypeError, KeyError, ValueError, AttributeError):
        raise ResultFileError(f"{path}: part_count_json is not a record of part counts; the file is damaged") from None


def _refinement_arrays(refinement: ShapeRefinement) -> dict[str, np.ndarray]:
    return {
        "refined_labels": refinement.labels.cpu().numpy().astype(np.int64),
        "phantom_score": refinement.score.detach().cpu().numpy().astype(np.float32),
        "refine_json": np.asarray(json.dumps(refinement.options)),
    }


def _refinement(
    arrays: dict[str, np.ndarray], labels: Tensor, options: Any, path: str | Path
) -> ShapeRefinement | None:
    """The refinement's keys (all three or none), checked against the fitted ``labels``: it only sets labels to 0."""
    keys = ("refined_labels", "phantom_score", "refine_json")
    present = [k for k in keys if k in arrays]
    if not present:
        return None
    if len(present) < len(keys):
        missing = ", ".join(k for k in keys if k not in arrays)
        raise ResultFileError(f"{path}: a refined shape lacks {missing}; the file is damaged")
    raw, score = arrays["refined_labels"], arrays["phantom_score"]
    if raw.dtype.kind not in "iu" or score.dtype.kind != "f":
        raise ResultFileError(f"{path}: refined_labels must hold integers and phantom_score floats, got dtypes "
                              f"{raw.dtype} and {score.dtype}; the file is damaged")  # fmt: skip
    if raw.shape != tuple(labels.shape) or score.shape != tuple(labels.shape):
        raise ResultFileError(f"{path}: refined_labels {raw.shape} and phantom_score {score.shape} must lie on the "
                              f"labels' grid {tuple(labels.shape)}; the file is damaged")  # fmt: skip
    refined = torch.from_numpy(raw).long()
    if bool(((refined != labels) & (refined != 0)).any()):
        raise ResultFileError(
            f"{path}: refined_labels must be the labels with some voxels set to 0; the file is damaged"
        )
    if not isinstance(options, dict) or not all(isinstance(v, (int, float)) for v in options.values()):
        raise ResultFileError(f"{path}: refine_json must be a table of refine options; the file is damaged")
    return ShapeRefinement(labels=refined, score=torch.from_numpy(score).float(), options=options)
