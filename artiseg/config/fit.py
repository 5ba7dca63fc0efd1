"""Options of a fit, as frozen dataclasses (one per stage of the data flow).

The library never reads files of options: scripts and the command line load ``configs/*.toml`` with
:func:`config_from_dict` (or :func:`load_config`) and pass a :class:`FitConfig`. Unknown names are an error that
lists the valid ones, so a typo never silently falls back to a default.

Lengths are in **voxels** (multiples of the smallest spacing) unless a name says otherwise, so one
configuration works for any grid spacing.

Over 400 lines, on purpose: most of it is the documentation of every option, one dataclass per stage, and the
options of one fit read best in one place (``configs/default.toml`` mirrors it).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import numbers
import sys
import typing
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, ResultFileError
from ..io.readers import read_toml
from ..scalars import SEED_LIMIT

if sys.version_info >= (3, 11):  # pragma: no cover - depends on the interpreter
    pass
else:  # pragma: no cover
    pass

__all__ = [
    "PoseOptimizer",
    "InitMethod",
    "Unidentified",
    "DistanceOptions",
    "ModelOptions",
    "EMOptions",
    "PoseOptions",
    "PartsOptions",
    "InitOptions",
    "FitConfig",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "replace_option",
    "parse_value",
    "apply_overrides",
    "overrides_option",
]


class PoseOptimizer(str, enum.Enum):
    """How the M-step maximises over the part motions."""

    GAUSS_NEWTON = "gauss_newton"  #: batched Levenberg-Marquardt on the 6 pose parameters of each (frame, part)
    LBFGS = "lbfgs"  #: torch.optim.LBFGS on all pose parameters together
    ADAM = "adam"  #: torch.optim.Adam on all pose parameters together


class InitMethod(str, enum.Enum):
    """How the parts are started apart before EM (all parts at the identity would stay identical)."""

    STAGED = "staged"  #: add one part at a time where the current parts leave voxels unexplained
    KMEANS = "kmeans"  #: k-means split of the frame-0 voxels, then tracking of each cluster
    CLUSTERS = "clusters"  #: many small clusters tracked, touching ones merged by motion down to R
    BEST = "best"  #: STAGED and CLUSTERS, and the one whose fit decides more of the voxels


class HullFinal(str, enum.Enum):
    """The hull-consistency term of the final posterior (:class:`ModelOptions`)."""

    SAME = "same"  #: as during EM (``hull_margin``, ``hull_penalty``, ``hull_tolerance``)
    STRICT = "strict"  #: margin 0, three times ``hull_penalty``, tolerance 0.02: any step outside a later hull counts


class Unidentified(str, enum.Enum):
    """What a fit with a given part count does with parts the motion does not tell apart (:class:`PartsOptions`)."""

    MERGE = "merge"  #: fold each into the part it cannot be told from, refit, and leave it empty (flagged)
    KEEP = "keep"  #: keep the parts as EM left them (flagged all the same)


def _enum(kind: type[enum.Enum], value: Any, name: str) -> Any:
    if isinstance(value, kind):
        return value
    try:
        return kind(value)
    except ValueError:
        valid = ", ".join(repr(m.value) for m in kind)
        raise ConfigError(f"option {name}={value!r} is not valid; choose one of {valid}") from None


def _check_types(section: str, options: object) -> None:
    """Check that every ``int`` option is an integer and every ``float`` one a finite number (a TOML file or
    ``--set`` can give any type; numpy scalars are taken), and store them as Python ``int`` / ``float``."""
    hints = typing.get_type_hints(type(options))
    for field in dataclasses.fields(options):  # type: ignore[arg-type]
        value, kind = getattr(options, field.name), hints.get(field.name)
        if kind not in (int, float):
            continue
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise ConfigError(f"{section}.{field.name} must be {'an integer' if kind is int else 'a number'}, "
                              f"got {value!r}")  # fmt: skip
        if kind is int:
            if not isinstance(value, numbers.Integral):
                raise ConfigError(f"{section}.{field.name} must be an integer, got {value!r}")
            object.__setattr__(options, field.name, int(value))
            continue
        try:
            number = float(value)
        except OverflowError:
            number = math.inf
        if not math.isfinite(number):
            raise ConfigError(f"{section}.{field.name} must be a finite number, got {value!r}")
        object.__setattr__(options, field.name, number)


def _check(section: str, options: object, **rules: tuple[Callable[[Any], bool], str]) -> None:
    """Raise a :class:`ConfigError` naming the first option of ``options`` that breaks its rule."""
    for name, (ok, what) in rules.items():
        value = getattr(options, name)
        if not ok(value):
            raise ConfigError(f"{section}.{name} must be {what}, got {value!r}")


def _seed(v: Any) -> bool:
    return 0 <= v < SEED_LIMIT


def _positive(v: Any) -> bool:
    return v > 0


def _non_negative(v: Any) -> bool:
    return v >= 0


def _at_least_one(v: Any) -> bool:
    return v >= 1


MAX_ITERATIONS = 10_000  # any iteration count: far past convergence, and hours of work on a large grid
MAX_PARTS = 1000  # parts of one fit: past any object's links, and (T, R, P) work that no machine holds


def _count(v: Any) -> bool:
    return 1 <= v <= MAX_ITERATIONS


def _count0(v: Any) -> bool:
    return 0 <= v <= MAX_ITERATIONS


def _fraction(v: Any) -> bool:
    return 0 <= v < 1


def _open_fraction(v: Any) -> bool:
    return 0 < v < 1


@dataclasses.dataclass(frozen=True)
class DistanceOptions:
    """From occupancy (or the paper's unsigned distances) to signed distance fields.

    Attributes:
        band: outside the hull, distances are computed up to this many voxels and clamped beyond.
        smooth: standard deviation, in voxels, of a Gaussian applied to the signed distance during the start and
            EM (0: none). Smoothing removes the staircase of binary hulls and steadies the motion estimate.
        final_smooth: the same for the last refinement of every frame's poses and the final posterior: less
            smoothing there removes the bias that smoothing puts on thin parts' motions (at most ``smooth``).
    """

    band: float = 6.0
    smooth: float = 1.0
    final_smooth: float = 0.6

    def __post_init__(self) -> None:
        _check_types("distance", self)
        _check("distance", self, band=(_positive, "> 0 voxels"), smooth=(_non_negative, ">= 0 voxels"),
               final_smooth=(_non_negative, ">= 0 voxels"))  # fmt: skip
        if self.final_smooth > self.smooth:
            raise ConfigError(
                f"distance.final_smooth ({self.final_smooth}) must not exceed distance.smooth ({self.smooth})"
            )


@dataclasses.dataclass(frozen=True)
class ModelOptions:
    """The probabilistic model: likelihoods and the MRF prior.

    Attributes:
        outlier_width: label 0 ("no part") has a uniform likelihood over a range of this many voxels of
            distance: a voxel whose residual under every part stays above roughly
            ``sigma * sqrt(2 log(outlier_width / (sigma sqrt(2 pi))))`` goes to label 0.
        frame_outlier: fraction epsilon of (voxel, frame) pairs that may misfit their part in the final EM (joint
            regions, where the hull is not a rigid copy of frame 0's); 0 is the paper's plain Gaussian. The staged
            start always uses the plain Gaussian, so that a part's wrong motion shows.
        sigma_min: floor of every part's noise level, in voxels.
        evidence_frames: the evidence of all frames is summed and rescaled to weigh as this many independent
            frames (consecutive frames are strongly correlated, so their raw sum would swamp the prior). 0 means
            no rescaling.
        beta_max: upper bound of the MRF coupling beta (estimated in the M-step).
        mrf_sweeps: mean-field sweeps of the E-step (prior recomputed from the new posterior each sweep).
        hull_penalty: nats a part loses for each frame in which its motion carries a voxel outside that frame's
            hull (a hull contains the object, so phantom voxels of frame 0 leave the later hulls as the part
            turns); 0 (default) turns the term off, :meth:`FitConfig.for_hulls` turns it on (1), as ``artiseg fit``
            does for silhouettes. Only for visual hulls: on volumes whose surface is noisy frame to frame (0.5 voxel)
            it pushes true surface voxels to label 0 (arm accuracy 0.977 -> 0.881).
        hull_margin: how far outside (voxels) a moved voxel must land to count, for the hulls' discretisation.
        hull_tolerance: fraction of the frames in which a voxel may leave the hull for free (aliasing of the
            hulls, silhouette noise, pose error): object voxels leave it in a frame or two, phantom voxels in many.
        hull_final: the term for the final posterior, when it is on (``hull_penalty > 0``): ``same`` (default) as
            during EM, or ``strict`` (:class:`HullFinal`). By then every frame's poses are refined, and on the 64^3
            benchmark the strict test gives label 0 most of the phantom volume: carved arm 0.867 -> 0.904 accuracy
            (16 % -> 65 % of the phantom to label 0, 3 % of the object's voxels lost), carved xarm6 0.624 -> 0.652,
            panda 0.563 -> 0.607. On a coarser grid it carves the object instead (carved 32^3 arm 0.871 -> 0.775:
            there even the true motions carry 30 % of the object's voxels outside some later binary hull, against
            6.5 % at 64^3), hence not the default. During EM the poses still move and a strict term would carve
            true voxels and break the starts of robots.
    """

    outlier_width: float = 24.0
    frame_outlier: float = 0.2
    sigma_min: float = 0.05
    evidence_frames: float = 5.0
    beta_max: float = 2.0
    mrf_sweeps: int = 2
    hull_penalty: float = 0.0
    hull_margin: float = 0.3
    hull_tolerance: float = 0.05
    hull_final: HullFinal = HullFinal.SAME

    def __post_init__(self) -> None:
        _check_types("model", self)
        _check(
            "model", self,
            outlier_width=(_positive, "> 0"), frame_outlier=(_fraction, "in [0, 1)"), sigma_min=(_positive, "> 0"),
            evidence_frames=(_non_negative, ">= 0"), beta_max=(_non_negative, ">= 0"), mrf_sweeps=(_count, f"1..{MAX_ITERATIONS}"),
            hull_penalty=(_non_negative, ">= 0"), hull_margin=(_non_negative, ">= 0"),
            hull_tolerance=(_fraction, "in [0, 1)"),
        )  # fmt: skip
        object.__setattr__(self, "hull_final", _enum(HullFinal, self.hull_final, "model.hull_final"))


@dataclasses.dataclass(frozen=True)
class EMOptions:
    """The EM loop.

    Attributes:
        iterations: most EM iterations once all parts are in.
        stage_iterations: EM iterations after each round of parts the staged start adds (a round seeds every
            separate unexplained region at once, or one guess); also those after which a split-and-merge move
            that has not raised the fit's decided share is undone (:mod:`artiseg.core.moves`; 0: judged only
            after convergence).
        tol: stop when fewer than this fraction of voxels change label between iterations.
        frame_stride: EM runs on every ``frame_stride``-th frame (and the last); the poses of all frames are then
            refined with the final posterior. 1 uses every frame throughout.
    """

    iterations: int = 12
    stage_iterations: int = 4
    tol: float = 1e-4
    frame_stride: int = 4

    def __post_init__(self) -> None:
        _check_types("em", self)
        _check(
            "em", self,
            iterations=(_count, f"1..{MAX_ITERATIONS}"), frame_stride=(_at_least_one, ">= 1"),
            stage_iterations=(_count0, f"0..{MAX_ITERATIONS}"), tol=(_non_negative, ">= 0"),
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PoseOptions:
    """The M-step over the part motions.

    Attributes:
        optimizer: ``"gauss_newton"``, ``"lbfgs"`` or ``"adam"``.
        iterations: optimizer iterations per M-step.
        final_iterations: iterations of the last refinement of every frame's poses.
        lr: learning rate of Adam (rotation in radians, translation in units of the object's radius).
        damping: initial Levenberg-Marquardt damping of Gauss-Newton.
        tol: a (frame, part) has converged when its step moves no point by more than this many voxels.
        min_weight: points whose posterior for a part is below this fraction of the part's largest posterior are
            left out of that part's M-step.
    """

    optimizer: PoseOptimizer = PoseOptimizer.GAUSS_NEWTON
    iterations: int = 3
    final_iterations: int = 8
    lr: float = 0.01
    damping: float = 1e-3
    tol: float = 1e-3
    min_weight: float = 1e-3

    def __post_init__(self) -> None:
        _check_types("pose", self)
        object.__setattr__(self, "optimizer", _enum(PoseOptimizer, self.optimizer, "pose.optimizer"))
        _check(
            "pose", self,
            iterations=(_count, f"1..{MAX_ITERATIONS}"), final_iterations=(_count, f"1..{MAX_ITERATIONS}"),
            lr=(_positive, "> 0"),
            damping=(_positive, "> 0"), tol=(_positive, "> 0"), min_weight=(_fraction, "in [0, 1)"),
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class InitOptions:
    """How the parts are started apart.

    Attributes:
        method: ``"best"`` (default): ``"staged"`` and ``"clusters"``, each run to convergence; the one whose
            fit decides the larger share of the object's voxels is kept
            (:meth:`~artiseg.core.engine.EMEngine.decided_share`; the staged start on a tie). Or one of
            ``"staged"`` (half the start's time: the arm at 64^3 x 201 fits in 9.6 s instead of 14.2, the same
            labels), ``"clusters"``, ``"kmeans"``.
        track_stride: initial motions are tracked frame to frame on every ``track_stride``-th frame, each
            warm-started from the last, and interpolated in between.
        track_step: a tracked frame whose solve moves some voxel by more than this many voxels from its warm start
            is solved again through the frame halfway back to the last tracked one, and that track is kept if it
            fits the frame better (:meth:`~artiseg.core.starts.Starts.track`): a motion too fast for
            ``track_stride`` is tracked on more frames where it is fast. 4 is the pose solver's trust region (the
            most one Gauss-Newton step moves a voxel): a solve that went further took several capped steps from
            where the warm start put the part. 0: never (one solve per stride, as before 2026-12-18).
        track_iterations: Gauss-Newton iterations per tracked frame.
        robust_scale: scale, in voxels, of the Cauchy weights that let tracking lock onto the dominant motion.
        inlier_threshold: after tracking, a voxel starts in the tracked part if its RMS residual is below this many
            robust noise levels; the others start at label 0.
        seed_radius: a new part starts from the ball around the deepest voxel of the region it is seeded in, of
            this radius in multiples of that voxel's depth (compact seeds lie within one part).
        split_fraction: when no voxels are left unexplained, the worst-fitting part is split: the new part starts
            from the ball around its end farthest from the other parts, of this fraction of the part's length.
        min_part_voxels: the staged start seeds a new part in each connected region that the parts so far leave
            unexplained if that region holds at least this fraction of the object's voxels (and at least 8); when
            none does, it splits the worst-fitting part. 0.01: the legs of a 7-link hexapod at 44^3 (47 to 67 of 3065 voxels, 1.5
            to 2.2 %) and the smallest links of a 7-link quadruped at 48^3 (33 and 47 of 1819) lie under the former
            0.03, so every extra part cut the body in two instead and ``parts="auto"`` chose 1 and 5 parts (accuracy
            0.892 and 0.908); with 0.01 it chooses 4 and 8 (0.915 and 0.950), and the other cases of
            ``scripts/bench_partcount.py`` choose as before (:mod:`artiseg.core.partcount`).
        clusters_per_part: ``"clusters"`` start: this many clusters per part before merging.
        seed: k-means (the cluster and k-means starts): 0 spreads its first centres by farthest-point sampling from
            the point farthest from the centroid, which depends on the voxels' positions only (not on the grid's axis
            order); another seed starts that sampling at a voxel drawn at random.
    """

    method: InitMethod = InitMethod.BEST
    track_stride: int = 4
    track_step: float = 4.0
    track_iterations: int = 6
    robust_scale: float = 1.0
    inlier_threshold: float = 3.0
    seed_radius: float = 1.5
    split_fraction: float = 0.3
    min_part_voxels: float = 0.01
    clusters_per_part: int = 5
    seed: int = 0

    def __post_init__(self) -> None:
        _check_types("init", self)
        object.__setattr__(self, "method", _enum(InitMethod, self.method, "init.method"))
        _check(
            "init", self,
            track_stride=(_at_least_one, ">= 1"), track_step=(_non_negative, ">= 0"),
            track_iterations=(_count, f"1..{MAX_ITERATIONS}"),
            robust_scale=(_positive, "> 0"), inlier_threshold=(_positive, "> 0"), seed_radius=(_positive, "> 0"),
            split_fraction=(_open_fraction, "in (0, 1)"), min_part_voxels=(_open_fraction, "in (0, 1)"),
            clusters_per_part=(_count, f"1..{MAX_ITERATIONS}"), seed=(_seed, "a whole number in [0, 2^63)"),
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PartsOptions:
    """How many parts the motion shows (:mod:`artiseg.core.confidence`): ``fit(parts="auto")``, and the parts of a
    given count that the data cannot fill.

    Attributes:
        max_parts: the most parts ``parts="auto"`` may choose (the object may have fewer; a tree with more links needs
            ``fit(max_parts=)``).
        decided_share: ``parts="auto"`` keeps the largest count whose fit decides at least this share of every
            part's voxels, the margins weighed as the fit weighs frames (:func:`artiseg.core.confidence.decided_shares`,
            :mod:`artiseg.core.partcount`). Measured by ``scripts/bench_partcount.py --scores`` on six cases (the
            README): fits whose parts are whole links leave their least-decided part 0.47 to 0.99 decided, fits that
            cut a link in two (one part more than the truth; or too few frames to find the smallest link, so the
            count's spare part cuts another) 0 to 0.21; 0.35 lies between.
        share_z: the share a part of ``n`` voxels is scored by is the lower end of the Wilson score interval of its
            decided share, this many standard errors down (:func:`artiseg.core.confidence.share_lower_bound`): the
            share of a small part is a proportion of few voxels. 0: the share as it is. With 1 the quadruped of 7
            links at 48^3 x 21 chooses its 7 parts instead of 8 (its 8-part fit cut a 33-voxel link into 7 and 19
            voxels, 3 of the 7 decided: 0.43 passes 0.35, its bound 0.26 does not); the nine other cases of
            ``scripts/bench_partcount.py`` choose as before.
        merge_cost: voxel^2 per voxel and frame: two touching parts are told apart when one rigid motion fitted to
            both explains them worse than their own motions by at least this much, per voxel of the smaller part
            and per frame (:mod:`artiseg.core.confidence`); 0.1 is a relative motion of about 0.3 voxel RMS. It names
            the parts a given count cannot fill (``FitResult.confidence``, ``unidentified``); it does not choose the
            automatic count (no threshold on pairs tells a link cut in two from a true joint on every case measured).
        merge_ratio: 0 (default: off), or the parts must also leave, under one rigid motion, a sum of squared
            residuals at least ``1 + merge_ratio`` times what their own two motions leave (relative to the
            voxelisation's artefacts, which pieces of one link fit with motions of their own). Measured by
            ``scripts/bench_partcount.py --statistics``, 1.5 misjudges as many cut links and true joints as the
            absolute cost does, so it is not on.
        decided_margin: voxel^2: a voxel is decided when its part's motion explains it by at least this much
            better, summed over frames, than another's (the threshold of ``artiseg.metrics.evidence_margin``); it
            reports (``FitResult.confidence``) and, on the weighed margins, counts for ``decided_share``.
        unidentified: a given part count the data cannot fill: ``"keep"`` (default) leaves EM's parts, names the
            parts that cannot be told apart in a warning and flags them (``FitResult.confidence``); ``"merge"``
            folds each into the part it follows, refits, and returns it empty and flagged (the result keeps R
            parts). Not the default: on short sequences the test flags parts that the truth holds apart (a 2-link
            chain over 4 frames, where most of one link's voxels are undecided), and merging them costs accuracy.
        rounds: the most merge-and-refit rounds of ``unidentified="merge"`` (each part takes part in one merge a
            round).
        moves: the most split-and-merge moves after EM from the automatic start (:mod:`artiseg.core.moves`): the
            pair of parts the fit cannot tell apart is merged and the freed part spent on the part that two motions
            explain best, EM runs again, and the move is kept if the fit then decides more of the voxels. 0: none.
            On the 38 scenes of ``scripts/bench_starts.py`` the accuracy on decided voxels went from 0.896 to 0.905
            (the 8-link chain 0.781 to 0.937, panda 0.855 to 0.927); a fit whose parts are all told apart makes none.
    """

    max_parts: int = 16
    decided_share: float = 0.35
    share_z: float = 1.0
    merge_cost: float = 0.1
    merge_ratio: float = 0.0
    decided_margin: float = 1.0
    unidentified: Unidentified = Unidentified.KEEP
    rounds: int = 12
    moves: int = 4

    def __post_init__(self) -> None:
        _check_types("parts", self)
        object.__setattr__(self, "unidentified", _enum(Unidentified, self.unidentified, "parts.unidentified"))
        _check(
            "parts", self,
            max_parts=(lambda v: 1 <= v <= MAX_PARTS, f"1..{MAX_PARTS}"), merge_cost=(_non_negative, ">= 0"),
            decided_share=(lambda v: 0 <= v <= 1, "0..1"), share_z=(lambda v: 0 <= v <= 10, "0..10"),
            merge_ratio=(_non_negative, ">= 0"),
            decided_margin=(_non_negative, ">= 0"), rounds=(_count0, f"0..{MAX_ITERATIONS}"),
            moves=(_count0, f"0..{MAX_ITERATIONS}"),
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class FitConfig:
    """Every option of a fit, grouped by stage. ``FitConfig()`` is the tested default."""

    distance: DistanceOptions = dataclasses.field(default_factory=DistanceOptions)
    model: ModelOptions = dataclasses.field(default_factory=ModelOptions)
    em: EMOptions = dataclasses.field(default_factory=EMOptions)
    pose: PoseOptions = dataclasses.field(default_factory=PoseOptions)
    init: InitOptions = dataclasses.field(default_factory=InitOptions)
    parts: PartsOptions = dataclasses.field(default_factory=PartsOptions)

    def for_hulls(self, penalty: float = 1.0) -> FitConfig:
        """These options for visual hulls: the hull-consistency term on (``model.hull_penalty``), unless it is
        already."""
        if self.model.hull_penalty > 0:
            return self
        return dataclasses.replace(self, model=dataclasses.replace(self.model, hull_penalty=penalty))


def _section_types() -> dict[str, type]:
    return {f.name: f.default_factory for f in dataclasses.fields(FitConfig)}  # type: ignore[misc]


_RETIRED = {  # options that earlier versions had: read with a warning, so that old configs and modules still load
    ("init", "redundant"): "init.method=best judges its two starts by their fits now",
}


def config_from_dict(data: Mapping[str, Any]) -> FitConfig:
    """Build a :class:`FitConfig` from nested mappings ``{"em": {"iterations": 10}, ...}``.

    Raises:
        ConfigError: for an unknown section or option (the message lists the valid names) or a bad value.
    """
    sections = _section_types()
    kwargs: dict[str, Any] = {}
    for section, values in data.items():
        if section not in sections:
            raise ConfigError(f"unknown config section [{section}]; valid sections: {', '.join(sections)}")
        if not isinstance(values, Mapping):
            raise ConfigError(f"config section [{section}] must be a table of options, got {values!r}")
        cls = sections[section]
        valid = {f.name for f in dataclasses.fields(cls)}
        values = dict(values)
        for key in [k for k in values if (section, k) in _RETIRED]:  # a config or saved module from before
            warnings.warn(f"option {section}.{key} is no longer used ({_RETIRED[section, key]}); ignored", stacklevel=2)
            del values[key]
        for key in values:
            if key not in valid:
                raise ConfigError(
                    f"unknown option {section}.{key}; valid options of [{section}]: {', '.join(sorted(valid))}"
                )
        try:
            kwargs[section] = cls(**values)
        except TypeError as err:  # pragma: no cover - dataclass signature errors
            raise ConfigError(f"config section [{section}]: {err}") from None
    return FitConfig(**kwargs)


def config_to_dict(config: FitConfig) -> dict[str, dict[str, Any]]:
    """The inverse of :func:`config_from_dict` (enums as their string values)."""
    out: dict[str, dict[str, Any]] = {}
    for f in dataclasses.fields(config):
        section = getattr(config, f.name)
        out[f.name] = {k: (v.value if isinstance(v, enum.Enum) else v) for k, v in dataclasses.asdict(section).items()}
    return out


def load_config(path: str | Path) -> FitConfig:
    """Read a TOML file of options (see ``configs/default.toml``)."""
    try:
        data = read_toml(path, "a TOML file of options")
    except ResultFileError as err:
        raise ConfigError(f"config file {err}") from None
    return config_from_dict(data)


def parse_value(text: str) -> Any:
    """An option value given as text (``--set``): an int, a float, true/false, or the text itself."""
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text


def apply_overrides(config: FitConfig, items: list[str] | None) -> FitConfig:
    """``config`` with ``section.option=value`` items (``--set``) applied; every value checked as usual."""
    values = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise ConfigError(f"--set expects section.option=value, got {item!r}")
        values[key.strip()] = parse_value(value.strip())  # spaces around = are the shell's; a later item wins
    return _with_options(config, values)


def overrides_option(items: list[str] | None, dotted: str) -> bool:
    """Whether ``section.option=value`` items (``--set``) set the option ``dotted`` (``"model.hull_penalty"``)."""
    return any(item.partition("=")[0].strip() == dotted for item in items or [])


def replace_option(config: FitConfig, dotted: str, value: Any) -> FitConfig:
    """Return a copy of ``config`` with one option ``"section.name"`` set (checked as usual)."""
    return _with_options(config, {dotted: value})


def _with_options(config: FitConfig, values: dict[str, Any]) -> FitConfig:
    """``config`` with ``{"section.name": value}`` set, all at once, then checked as a whole."""
    data = config_to_dict(config)
    for dotted, value in values.items():
        section, _, name = dotted.partition(".")
        data.setdefault(section, {})[name] = value
    return config_from_dict(data)
