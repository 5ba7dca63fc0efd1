"""A fit's whole export, as ``artiseg export`` writes it: meshes, the kinematic tree (URDF, ``kinematics.json``),
the animated glTF, motion tables and pictures, in one folder written whole or not at all.

:func:`export_model` is the library function behind the command; :class:`ExportOptions` are its options, checked at
the door with the valid range of each.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from torch import Tensor

from ..config.export import MESH_FORMATS, ExportOptions
from ..config.fit import FitConfig
from ..core.result import FitResult
from ..errors import InputError, InputTypeError
from ..hull.silhouettes import load_sequence
from ..io.atomic import atomic_write, check_output_file
from ..io.staging import staged_folder
from ..kinematics import KinematicTree, check_tree_options, default_root, kinematic_tree
from ..kinematics.articulate import fit_articulated
from .figures import confidence_figure, joint_plot, motion_gif, save_png, segmentation_figure
from .gltf import write_glb
from .meshes import part_meshes, save_meshes
from .motion import joint_range, joint_units, joint_values, write_motion_csv, write_motion_npz
from .urdf import write_urdf

__all__ = [
    "MESH_FORMATS", "ExportOptions", "ExportReport", "export_model", "export_shape", "refine_volumes",
    "kinematics_summary",
]  # fmt: skip


@dataclasses.dataclass(frozen=True)
class ExportReport:
    """What :func:`export_model` wrote.

    Attributes:
        out: the folder; files: the names of the files in it.
        tree: the kinematic tree (refitted when ``refine`` was given).
        refit: the refit's record (``kinematics.json``'s ``refit``), or None.
    """

    out: Path
    files: list[str]
    tree: KinematicTree
    refit: dict[str, Any] | None


def refine_volumes(path: str | Path, result: FitResult) -> tuple[Tensor, dict[str, Any] | None]:
    """The volumes ``(T, D, H, W)`` a result was fitted on, for ``export_model(refine=)``: read from ``path``
    (volumes, or silhouettes carved with the options the result records, the defaults where it records none), and
    checked against the result's grid and frames. Also returns the carve's record for ``kinematics.json`` (None for
    volumes)."""
    seq, carved = load_sequence(path, carve=result.carve_options())
    if not result.same_grid(seq):
        raise InputError(f"{path}: its grid ({tuple(seq.volumes.shape[1:])}, spacing {seq.spacing.tolist()}, "
                         f"origin {seq.origin.tolist()}) is not the result's ({tuple(result.labels.shape)}, spacing "
                         f"{result.spacing.tolist()}, origin {result.origin.tolist()}); give the input the result was "
                         "fitted on")  # fmt: skip
    if seq.volumes.shape[0] != result.poses.shape[0]:
        raise InputError(f"{path} holds {seq.volumes.shape[0]} frames but the result {result.poses.shape[0]}; "
                         "give the input the result was fitted on")  # fmt: skip
    record = None
    if carved:
        record = {"options": result.carve_options().as_dict(),
                  "from": "the result" if result.carve is not None else "the defaults"}  # fmt: skip
    return seq.volumes, record


def export_shape(result: FitResult, options: ExportOptions | None = None) -> tuple[Tensor, Tensor]:
    """The labels ``(D, H, W)`` and posterior ``(R + 1, D, H, W)`` an export draws the parts from: the refined
    shape's where the result has one (and ``options.refined_shape``), the fitted ones otherwise."""
    if result.refinement is not None and (options is None or options.refined_shape):
        return result.refinement.labels, result.refinement.posterior(result.posterior)
    return result.labels, result.posterior


def _check_export(result: FitResult, out: str | Path, options: ExportOptions) -> int:
    """Everything :func:`export_model` can check before the work: the tree options against the result, parts with
    voxels, and an output folder that can be written (and may be replaced). Returns the tree's root."""
    labels, _ = export_shape(result, options)
    try:
        root = options.root if options.root is not None else default_root(labels, result.parts)
        check_tree_options(result.parts, root, dict(options.joints))
    except InputError as err:
        raise InputError(f"{err} (the tree's root and joints)") from None
    empty = [i for i in range(1, result.parts + 1) if int((labels == i).sum()) == 0]
    if empty:
        which = "refined shape" if labels is not result.labels else "result"
        raise InputError(f"part(s) {empty} have no voxels in the {which}; refit with fewer parts")
    folder = Path(out).resolve()
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{out} is a file; the export writes a folder: give a folder name")
    check_output_file(folder / "kinematics.json")  # a file in the way above it, or a folder this process cannot write
    if folder.is_dir() and any(folder.iterdir()) and not options.overwrite:
        raise InputError(f"{out} is a folder that is not empty; choose a new folder, or overwrite it (--overwrite)")
    return root


def kinematics_summary(tree: KinematicTree, refit: dict[str, Any] | None) -> dict[str, Any]:
    """``kinematics.json``: the root, the refit's record, and every joint (parent, child, type, residuals in voxels,
    point and axis in world units, contact voxels, observed range)."""
    return {
        "root": tree.root,
        "refit": refit,
        "joints": [
            {"parent": j.parent, "child": j.child, "type": j.type.value, "residuals_voxel": j.residuals,
             "point": j.point.tolist(), "axis": j.axis.tolist(), "contact_voxels": j.contact, "range": joint_range(j)}
            for j in tree.joints
        ],
    }  # fmt: skip


def export_model(
    result: FitResult,
    out: str | Path,
    options: ExportOptions | None = None,
    *,
    refine: tuple[Tensor, dict[str, Any] | None, str] | None = None,
) -> ExportReport:
    """Write a fit's whole export into the folder ``out``, whole or not at all (:mod:`artiseg.io.staging`).

    The parts are the refined shape's where the result has one (:func:`export_shape`). Files: ``part_<i>.<format>`` meshes, ``robot.urdf`` (with ``joint_values.csv`` and ``root_poses.csv``),
    ``motion.glb``, ``motion.csv``, ``motion.npz``, ``kinematics.json``, ``segmentation.png``, ``confidence.png`` (where the result has its
    confidence), ``joints.png``,
    ``motion.gif``.

    Args:
        result: the fit.
        out: the output folder; a folder that is not empty is replaced only with ``options.overwrite``.
        options: :class:`ExportOptions`.
        refine: refit the joints and the root's motion to these volumes ``(T, D, H, W)`` (from
            :func:`refine_volumes`, with its carve record and the input's name): the motion written is then the
            tree's forward kinematics (:func:`artiseg.kinematics.fit_articulated`).

    Returns:
        An :class:`ExportReport`.
    """
    options = options or ExportOptions()
    if not isinstance(options, ExportOptions):
        raise InputTypeError(f"options must be an ExportOptions, got {type(options).__name__}")
    root = _check_export(result, out, options)
    labels, posterior = export_shape(result, options)
    with staged_folder(out, replace="all", label="export") as stage:
        meshes = part_meshes(posterior, result.spacing, result.origin, smooth=options.smooth,
                             keep=options.decimate)  # fmt: skip
        for fmt in options.mesh_formats:
            save_meshes(meshes, stage, file_type=fmt)
        tree = kinematic_tree(result.poses, labels, result.spacing, result.origin, tolerance=options.tolerance,
                              root=root, prefer=dict(options.joints))  # fmt: skip
        poses, refit = result.poses, None
        if refine is not None:
            volumes, carve_record, name = refine
            tree, poses, refit = _refit(tree, result, posterior, volumes, carve_record, name)
        write_urdf(stage, tree, meshes)
        write_glb(stage / "motion.glb", meshes, poses, fps=options.fps)
        write_motion_csv(stage / "motion.csv", poses)
        write_motion_npz(stage / "motion.npz", poses, tree)
        with atomic_write(stage / "kinematics.json", "w") as fh:
            json.dump(kinematics_summary(tree, refit), fh, indent=2)
        save_png(segmentation_figure(labels, poses, result.spacing, result.origin), stage / "segmentation.png")
        c = result.confidence
        if c is not None:  # results from before artiseg measured it have none
            figure = confidence_figure(labels, c.margin, c.decided_margin, result.spacing, identified=c.identified)
            save_png(figure, stage / "confidence.png")
        save_png(joint_plot(joint_values(tree), units=joint_units(tree)), stage / "joints.png")
        motion_gif(labels, poses, result.spacing, result.origin, stage / "motion.gif", fps=options.fps)
        names = sorted(p.name for p in stage.iterdir())
    return ExportReport(Path(out).resolve(), names, tree, refit)


def _refit(
    tree: KinematicTree,
    result: FitResult,
    posterior: Tensor,
    volumes: Tensor,
    carve_record: dict[str, Any] | None,
    name: str,
) -> tuple[KinematicTree, Tensor, dict[str, Any]]:
    """The tree refitted to the volumes, its forward-kinematics poses, and the refit's record."""
    # the distance fields as the fit's final step made them (the defaults for a result that records none)
    distance = (result.config or FitConfig()).distance
    art = fit_articulated(tree, volumes, posterior, result.spacing, result.origin, free_poses=result.poses,
                          smooth=distance.final_smooth, band=distance.band)  # fmt: skip
    refit = {"input": str(name), "data_term_voxel2": {
        "free_poses": art.loss_free, "tree_as_fitted": art.loss_start, "refitted": art.loss},
        "residuals_voxel": "of the joint fits to the free poses, before the refit",
        "distance": {"smooth": distance.final_smooth, "band": distance.band,
                     "from": "the result" if result.config is not None else "the defaults"},
        "carve": carve_record}  # fmt: skip
    return art.tree, art.poses, refit
