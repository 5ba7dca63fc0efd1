"""The top of the library: fit a volume sequence, as a function and as an ``nn.Module``.

Data flow: volumes -> signed distance fields (:mod:`artiseg.core.distance`) -> frame-0 object voxels ->
EM (:mod:`artiseg.core.em`: warp, likelihood + MRF prior, E-step, M-step, integration over frames) ->
:class:`~artiseg.core.result.FitResult`.

Internally points are in the fit's frame, world points measured from ``origin`` (:mod:`artiseg.core.grid`); the
result is in plain world coordinates.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..checks import check_initial, check_parts, check_vector3, check_volumes, is_occupancy, machine_memory
from ..config.fit import FitConfig, InitMethod, Unidentified, config_from_dict, config_to_dict
from ..errors import InputError, InputTypeError
from ..io.volumes import VolumeSequence
from .confidence import PartEvidence
from .distance import CHUNK_VOXELS, fit_fields, kept_voxels
from .em import run_em
from .grid import recentre, voxel_centres
from .memory import release_freed
from .mstep import PoseProblem
from .partcount import Settled, choose_count, settle_parts
from .poses import nearest_rotations, to_matrix
from .result import Confidence, FitResult, FrameDiagnostics, PartCount
from .starts import frames_read
from .state import EMState, InitialGuess, select_frames

__all__ = ["fit", "ArticulatedSegmenter", "memory_estimate"]

log = logging.getLogger("artiseg")


@torch.inference_mode(False)  # the M-step differentiates: a caller's inference mode must not reach it
def fit(
    volumes: Tensor | VolumeSequence,
    parts: int | str,
    *,
    spacing: Tensor | Sequence[float] | float | None = None,
    origin: Tensor | Sequence[float] | float | None = None,
    config: FitConfig | None = None,
    progress: bool = False,
    init_labels: Tensor | None = None,
    init_poses: Tensor | None = None,
    max_parts: int | None = None,
) -> FitResult:
    """Segment frame 0 of a volume sequence into ``parts`` rigid parts and recover every part's motion.

    Args:
        volumes: ``(T, D, H, W)`` occupancy (bool / 0-1 integers) or the paper's distances (float, 0 outside),
            or a :class:`~artiseg.io.volumes.VolumeSequence`. The fit runs on the tensor's device.
        parts: R, the number of rigid parts; or ``"auto"``: as many as the motion tells apart, at most
            ``max_parts`` (:mod:`artiseg.core.partcount`; ``result.part_count`` records the counts tried). With a
            given R, parts that the data cannot tell apart are named in a warning and in ``result.confidence``, and
            with ``parts.unidentified="merge"`` folded into the part they follow and left empty.
        spacing: ``(3,)`` voxel size (default 1, or the sequence's).
        origin: ``(3,)`` world point of voxel ``(0, 0, 0)`` (default 0, or the sequence's).
        config: options (default :class:`~artiseg.config.fit.FitConfig`).
        progress: show a progress bar on stderr.
        init_labels: ``(D, H, W)`` labels 0..R of frame 0 to start EM from instead of the automatic start (a
            previous fit's ``labels``, a user's rough segmentation, the ground truth of a benchmark).
        init_poses: ``(T, R, 4, 4)`` ``frame_from_ref`` poses (world units) to start from with ``init_labels``;
            without them each part's motion is tracked from its start voxels.
        max_parts: with ``parts="auto"``: the largest count it tries (default ``parts.max_parts``).

    Returns:
        A :class:`~artiseg.core.result.FitResult`.

    Example:
        >>> from artiseg.scenes.arm import make_arm
        >>> arm = make_arm(frames=9, grid=24)
        >>> result = fit(arm.volumes, 3)
        >>> result.labels.shape, result.poses.shape
        (torch.Size([24, 24, 24]), torch.Size([9, 3, 4, 4]))
    """
    config = _check_config(config)
    volumes, spacing64, origin64 = _inputs(volumes, spacing, origin)
    occupied0 = (volumes[0] != 0) if is_occupancy(volumes) else (volumes[0] > 0)
    auto, parts = _part_count(parts, max_parts, int(occupied0.sum()), config, init_labels is not None)
    _check_memory(volumes, occupied0, parts, config)
    init_labels, init_poses = check_initial(init_labels, init_poses, occupied0, volumes.shape[0], parts)
    timings: dict[str, float] = {}
    tic = time.perf_counter()
    both = config.init.method is InitMethod.BEST and init_labels is None  # the cluster start's EM reports too
    with _progress_bar(progress, parts + config.em.iterations * (2 if both else 1) + 1) as report:
        problem, final, flat = _problems(volumes, occupied0, spacing64, config)
        timings["distance"] = time.perf_counter() - tic
        initial = None
        if init_labels is not None:
            initial = _initial_guess(init_labels, init_poses, flat, origin64)
        with torch.no_grad():
            shape = tuple(occupied0.shape)
            voxel = float(spacing64.min())
            if auto:
                settled = choose_count(problem, final, flat, shape, parts, config, voxel=voxel,  # type: ignore[arg-type]
                                       timings=timings, progress=report)  # fmt: skip
            else:
                # Only parts.unidentified="merge" runs EM again on the EM's fields: else they are freed before the
                # final refinement (0.4 GB at 128^3 x 200 frames)
                state = run_em(
                    problem, flat, shape, parts, config,  # type: ignore[arg-type]
                    voxel=voxel, progress=report, timings=timings, final_problem=final, initial=initial,
                    release_fields=config.parts.unidentified is not Unidentified.MERGE,
                )  # fmt: skip
                settled = settle_parts(state, problem, final, flat, shape, config, voxel=voxel,  # type: ignore[arg-type]
                                       timings=timings)  # fmt: skip
    timings["total"] = time.perf_counter() - tic
    release_freed()  # before the whole-grid posterior: what the stages freed (artiseg.core.memory)
    result = _result(settled.state, occupied0, flat, spacing64, origin64, config, timings, settled)
    if auto:
        result.part_count = PartCount(chosen=result.parts, tried=settled.tried, max_parts=parts, scores=settled.scores)
        log.info("parts=auto: %d parts (tried %s)", result.parts, settled.tried)
    return result


_SAMPLE_BYTES = 16  # per (EM frame, part, object voxel): the inlier responsibilities of this and the last EM
# iteration, the pose solver's packed weights (the rest of an iteration goes a chunk of frames at a time)
_CHUNK_BYTES = 4 * 4 * CHUNK_VOXELS  # the chunks of frames held at once: a float32 copy of a chunk of the final
# fields, the pose solver's batch, an EM iteration's and the final refinement's residuals
_BASE_BYTES = 300 * 2**20  # torch, the interpreter and the volumes' own copy


_EM_FIELD_BYTES = 1 << 28  # EM fields of more float32 bytes than this (256 MiB) are kept in int16 blocks


def compact_em_fields(kept_frames: int, grid_voxels: int) -> bool:
    """Whether a fit keeps its EM fields in int16 blocks (:class:`~artiseg.core.distance.BlockFields`) rather than
    float32: where ``kept_frames`` float32 fields of ``grid_voxels`` voxels would take more than 256 MiB (51 frames
    at 128^3 take 0.4 GB). Every read of them then materialises its frames, a chunk at a time; a fit under the
    bound reads the float32 fields as before."""
    return 4 * kept_frames * grid_voxels > _EM_FIELD_BYTES


def memory_estimate(
    frames: int, grid_voxels: int, object_voxels: int, parts: int, config: FitConfig | None = None, *,
    kept_voxels: int | None = None,
) -> int:  # fmt: skip
    """Bytes a fit of ``frames`` frames of ``grid_voxels`` voxels, ``object_voxels`` of them in frame 0's object,
    with ``parts`` parts needs at its peak: ``4 S V + 2 T K + 16 F R P + 256 MiB + 300 MiB`` (``2 (S + T) K + ...``
    where the EM fields are kept in blocks, :func:`compact_em_fields`), with ``S`` the frames whose EM fields are
    kept (:func:`~artiseg.core.starts.frames_read`; plus ``F`` where EM's frames are copied out
    of them), ``K`` the voxels of a frame's final field
    kept (``kept_voxels``, :func:`~artiseg.core.distance.kept_voxels`; default ``V``, the most) and ``F`` EM's
    frames (``em.frame_stride``): the EM's fields in float32, the final fields in int16 blocks, the EM's
    ``(F, R, P)`` inlier weights, the chunks of frames in flight and the interpreter. An estimate: the peaks
    measured on 3- to 30-part fits are listed in the README."""
    config = config or FitConfig()
    kept = frames_read(frames, config)
    em = select_frames(frames, config.em.frame_stride).tolist()
    block = grid_voxels if kept_voxels is None else kept_voxels
    if compact_em_fields(len(kept), grid_voxels):  # int16 blocks, a chunk of frames materialised at a time
        fields = 2 * (len(kept) + frames) * block
    else:  # EM reads its frames as one tensor: a view of the kept ones where they follow frame 0, else a copy
        em_copy = 0 if kept[1:] == em else len(em)
        fields = 4 * (len(kept) + em_copy) * grid_voxels + 2 * frames * block
    return fields + _SAMPLE_BYTES * len(em) * parts * object_voxels + _CHUNK_BYTES + _BASE_BYTES


def _check_memory(volumes: Tensor, occupied0: Tensor, parts: int, config: FitConfig) -> None:
    """Refuse, before any work, a fit that needs more memory than the device has (``occupied0``: frame 0's
    object, ``(D, H, W)`` bool)."""
    frames, grid = volumes.shape[0], volumes[0].numel()
    object_voxels = int(occupied0.sum())
    kept = kept_voxels(occupied0, config.distance.band)
    need = memory_estimate(frames, grid, object_voxels, parts, config, kept_voxels=kept)
    have = machine_memory(volumes.device)
    log.info("the fit needs about %.2f GiB (%d frames, %d voxels, %d of them object, %d parts)",
             need / 2**30, frames, grid, object_voxels, parts)  # fmt: skip
    if have is not None and need > have:
        raise InputError(
            f"the fit needs about {need / 2**30:.1f} GiB ({frames} frames of {grid:,} voxels, {object_voxels:,} of "
            f"them object, {parts} parts: artiseg.core.fit.memory_estimate), more than the "
            f"{have / 2**30:.1f} GiB of {'this GPU' if volumes.device.type == 'cuda' else 'this machine'}; use every "
            "k-th frame (volumes[::k]), a coarser grid, or fewer parts"
        )


def _part_count(
    parts: object, max_parts: object, voxels: int, config: FitConfig, started: bool
) -> tuple[bool, int]:  # fmt: skip
    """Whether the count is automatic, and the count EM starts with (``max_parts`` for ``"auto"``, capped at what
    the object's voxels hold)."""
    if isinstance(parts, str):
        if parts.strip().lower() != "auto":
            raise InputError(f"parts must be a whole number >= 1 or 'auto', got {parts!r}")
        if started:
            raise InputError("parts='auto' chooses its own start; with init_labels give the count (parts=R)")
        top = config.parts.max_parts if max_parts is None else max_parts
        top = check_parts(top)
        cap = max(voxels // 8, 1)  # the 8 voxels a part needs at the least (check_parts)
        if top > cap:
            log.info("max_parts=%d: the object's %d voxels hold at most %d parts", top, voxels, cap)
        return True, check_parts(min(top, cap), voxels)
    if max_parts is not None:
        raise InputError(f"max_parts is the ceiling of parts='auto', but parts={parts!r} is given; drop max_parts")
    return False, check_parts(parts, voxels)


def _inputs(
    volumes: Tensor | VolumeSequence, spacing: Tensor | Sequence[float] | float | None,
    origin: Tensor | Sequence[float] | float | None,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The checked volumes ``(T, D, H, W)`` and float64 ``spacing`` and ``origin`` ``(3,)`` (a sequence's own where
    not given); warns of float volumes that hold only 0 and 1."""
    if isinstance(volumes, VolumeSequence):
        spacing = volumes.spacing if spacing is None else spacing
        origin = volumes.origin if origin is None else origin
        volumes = volumes.volumes
    volumes = check_volumes(volumes)
    if volumes.is_floating_point() and bool(((volumes == 0) | (volumes == 1)).all()):
        warnings.warn(
            "float volumes are read as distances to the hull surface, and these hold only 0 and 1: if they are "
            "occupancy, pass volumes.bool(), or store them as bool or integers in a file (a mask read as distances "
            "fits worse)",
            stacklevel=_outside_stacklevel(),  # the caller's line: past the decorator, the module's forward, torch
        )
    spacing64 = check_vector3(1.0 if spacing is None else spacing, "spacing", positive=True)
    origin64 = check_vector3(0.0 if origin is None else origin, "origin")
    return volumes, spacing64, origin64


def _problems(
    volumes: Tensor, occupied0: Tensor, spacing64: Tensor, config: FitConfig
) -> tuple[PoseProblem, PoseProblem, Tensor]:
    """The EM's pose problem (fields smoothed to ``distance.smooth``), the final one (``distance.final_smooth``),
    and the flat indices ``(P,)`` of frame 0's object voxels, in the fit's internal frame (origin 0,
    :mod:`artiseg.core.grid`) on the volumes' device."""
    device = volumes.device
    opts = config.distance
    # The EM fields (the final ones smoothed further, to a total of `smooth` voxels) of the frames the start and EM
    # read, and the final fields of every frame in int16 blocks (artiseg.core.distance.BlockFields).
    keep = frames_read(volumes.shape[0], config)
    fields, final_fields = fit_fields(
        volumes, spacing64, band=opts.band, smooth=opts.smooth, final_smooth=opts.final_smooth,
        keep=keep, compact_em=compact_em_fields(len(keep), volumes[0].numel()), checked=True,  # by _inputs
    )  # fmt: skip
    spacing32 = spacing64.to(device=device, dtype=torch.float32)
    zero = torch.zeros(3, dtype=torch.float32, device=device)
    points, flat = voxel_centres(occupied0.to(device), spacing32, zero)
    problem = PoseProblem(fields, points, fields.frames(0).dense()[0].flatten()[flat], spacing32, zero)
    final = PoseProblem(final_fields, points, final_fields.frames(0).dense()[0].flatten()[flat], spacing32, zero)
    return problem, final, flat


def _initial_guess(labels: Tensor, poses: Tensor | None, flat: Tensor, origin64: Tensor) -> InitialGuess:
    """The checked ``init_labels`` ``(D, H, W)`` and world ``init_poses`` ``(T, R, 4, 4)`` as EM's start: the
    labels of the object voxels ``flat``, the poses in the fit's internal frame (float32, on ``flat``'s device)."""
    device = flat.device
    start = labels.to(device).flatten()[flat]
    if poses is None:
        return InitialGuess(start)
    rot = poses[..., :3, :3]
    trans = recentre(rot, poses[..., :3, 3], origin64)
    return InitialGuess(start, rot.to(device=device, dtype=torch.float32), trans.to(device=device, dtype=torch.float32))


@contextlib.contextmanager
def _progress_bar(show: bool, steps: int) -> Iterator[Callable[[str], None]]:
    """A reporter of the fit's stages: to the log, and to a progress bar of ``steps`` steps on stderr if ``show``
    (a guess: EM that converges early takes fewer, ``parts="auto"`` more); the bar is closed however the fit ends."""
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, desc="artiseg fit", unit="step", leave=False)

    def report(message: str) -> None:
        log.info(message)
        if bar is not None:
            if bar.n >= bar.total - 1:
                bar.total += 1
            bar.set_postfix_str(message)
            bar.update(1)

    try:
        yield report
        if bar is not None:
            bar.update(bar.total - bar.n)
    finally:
        if bar is not None:
            bar.close()


def _result(
    state: EMState, occupied0: Tensor, flat: Tensor, spacing64: Tensor, origin64: Tensor, config: FitConfig,
    timings: dict[str, float], settled: Settled,
) -> FitResult:  # fmt: skip
    """The final state as a :class:`~artiseg.core.result.FitResult` on the whole grid, in world coordinates; warns
    of parts that ended with no voxels and of parts the motion does not tell apart."""
    parts = state.posterior.shape[0] - 1
    lam = state.posterior.float()
    grid = lam.new_zeros(parts + 1, occupied0.numel())
    grid[0] = 1.0
    grid[:, flat] = lam
    posterior = grid.reshape(parts + 1, *occupied0.shape)
    labels = posterior.argmax(0)
    sizes = torch.bincount(labels.flatten(), minlength=parts + 1)[1:].tolist()
    empty = [i + 1 for i, n in enumerate(sizes) if n == 0 and not settled.folded.get(i + 1)]
    if not settled.scores:  # a given count (parts="auto" chose its count by its own test: nothing to warn of)
        _warn_unidentified(settled, parts)
    if empty:
        log.warning(
            "part(s) %s ended with no voxels: the fit found %d parts that the data tell apart, not %d; fit fewer "
            "parts, or start from labels you have (init_labels, artiseg fit --start)", empty, parts - len(empty), parts,
        )  # fmt: skip
    rot = nearest_rotations(state.rotation.double())  # exact to float64
    trans = recentre(rot, state.translation.double(), -origin64.to(rot.device))  # back to world coordinates
    info = state.frame_info
    assert info is not None and state.loglik is not None  # set by EM's last stage, not user input
    diagnostics = FrameDiagnostics(
        loglik=state.loglik.double(),
        sigma=state.sigma.double(),
        iterations=info.iterations.amax(1),
        converged=info.converged.all(1),
    )
    return FitResult(
        labels=labels,
        posterior=posterior,
        poses=to_matrix(rot, trans),
        spacing=spacing64,
        origin=origin64,
        diagnostics=diagnostics,
        alpha=state.alpha.double(),
        beta=float(state.beta),
        history=state.history,
        converged=state.converged,
        timings=timings,
        config=config,
        confidence=_confidence(settled.evidence, flat, occupied0, config),
    )


def _confidence(evidence: PartEvidence, flat: Tensor, occupied0: Tensor, config: FitConfig) -> Confidence:
    """The evidence of the parts on the whole grid (margins NaN off the object)."""
    margin = torch.full((occupied0.numel(),), float("nan"), dtype=torch.float32, device=flat.device)
    margin[flat] = evidence.margin.float()
    return Confidence(
        margin=margin.reshape(occupied0.shape), decided=evidence.decided.double().cpu(),
        merge_cost=evidence.merge_cost.double().cpu(), separation=evidence.separation.double().cpu(), closest=evidence.closest.long().cpu(),
        identified=evidence.identified.bool().cpu(), decided_margin=config.parts.decided_margin,
    )  # fmt: skip


def _warn_unidentified(settled: Settled, parts: int) -> None:
    """Name the parts of a given count that the motion does not tell apart (the folded ones, or with
    ``parts.unidentified="keep"`` those EM left), and what was done with them."""
    folded = {p: q for p, q in settled.folded.items() if q}
    named = folded or {p: q for p, q in settled.evidence.unidentified().items() if q}
    if not named:
        return
    told = ", ".join(f"{p} from {q}" for p, q in sorted(named.items()))
    if folded:
        text = (
            f"the motion tells {parts - len(folded)} parts apart, not {parts}: part {told} could not be told "
            "apart, so each was folded into that part and is left empty (result.confidence names them"
        )
    else:
        text = (
            f"parts the motion does not tell apart: part {told} (one rigid motion explains each with that part "
            "nearly as well as their own motions do; result.confidence names them"
        )
    warnings.warn(text + "; fit parts='auto' chooses the count)", stacklevel=_outside_stacklevel())  # fmt: skip


class ArticulatedSegmenter(nn.Module):
    """:func:`fit` as a module, for torch workflows: it holds the options; ``forward`` fits a sequence.

    A fit is an optimisation per sequence, not learned weights, so the module has no parameters; its state (the
    number of parts and the options) travels in ``state_dict()`` as extra state, so a saved module loads back
    with the same options.

    Args:
        parts: R.
        config: options.

    Shape:
        - Input: ``(T, D, H, W)`` volumes (occupancy or distances), on any device.
        - Output: a :class:`~artiseg.core.result.FitResult` whose ``labels`` is ``(D, H, W)`` and ``poses``
          ``(T, R, 4, 4)``.
    """

    def __init__(self, parts: int, *, config: FitConfig | None = None) -> None:
        super().__init__()
        self.parts = check_parts(parts)
        self.config = _check_config(config)

    def forward(
        self, volumes: Tensor | VolumeSequence, spacing: Tensor | Sequence[float] | float | None = None,
        origin: Tensor | Sequence[float] | float | None = None, *, init_labels: Tensor | None = None,
        init_poses: Tensor | None = None, progress: bool = False,
    ) -> FitResult:  # fmt: skip
        return fit(
            volumes, self.parts, spacing=spacing, origin=origin, config=self.config, progress=progress,
            init_labels=init_labels, init_poses=init_poses,
        )  # fmt: skip

    def extra_repr(self) -> str:
        default = config_to_dict(FitConfig())
        changed = [
            f"{section}.{key}={value!r}"
            for section, values in config_to_dict(self.config).items()
            for key, value in values.items()
            if default[section][key] != value
        ]
        return ", ".join([f"parts={self.parts}", *changed])

    def get_extra_state(self) -> dict[str, Any]:
        return {"parts": self.parts, "config": config_to_dict(self.config)}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        parts, config = check_parts(state["parts"]), config_from_dict(state["config"])  # both checked, then set
        self.parts, self.config = parts, config

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:  # type: ignore[override]
        super()._load_from_state_dict(state_dict, prefix, *args)
        missing = args[2]  # args: local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        if prefix + "_extra_state" in missing:  # a checkpoint from before the state travelled: keep this module's
            missing.remove(prefix + "_extra_state")


def _outside_stacklevel() -> int:
    """The ``stacklevel`` of :func:`warnings.warn`, called right here, that names the first frame outside artiseg
    and torch: the user's line, whether they called :func:`fit` or an :class:`ArticulatedSegmenter`."""
    inside = (str(Path(__file__).parents[1]) + os.sep, str(Path(torch.__file__).parent) + os.sep)  # not torchvision's
    frame, level = sys._getframe(1), 1  # the frame that calls warnings.warn
    while frame is not None and frame.f_code.co_filename.startswith(inside):
        frame, level = frame.f_back, level + 1
    return level


def _check_config(config: object) -> FitConfig:
    if config is None:
        return FitConfig()
    if not isinstance(config, FitConfig):
        raise InputTypeError(
            f"config must be a FitConfig (artiseg.FitConfig(), load_config(path) or config_from_dict(d)), "
            f"got {type(config).__name__}"
        )
    return config
