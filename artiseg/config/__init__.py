"""Options of every stage, as frozen dataclasses, and their TOML files (:mod:`artiseg.config.fit`).

The lowest layer but for checks and errors: the core, the hull carving and the exports all read their options
from here.
"""

from __future__ import annotations

from .carve import MAX_SUBSAMPLES, CarveOptions, OutsideImage, Unseen
from .fit import (
    DistanceOptions,
    EMOptions,
    FitConfig,
    InitMethod,
    InitOptions,
    ModelOptions,
    PoseOptimizer,
    PoseOptions,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    overrides_option,
    parse_value,
    replace_option,
)

__all__ = [
    "PoseOptimizer",
    "InitMethod",
    "DistanceOptions",
    "ModelOptions",
    "EMOptions",
    "PoseOptions",
    "InitOptions",
    "FitConfig",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "replace_option",
    "parse_value",
    "apply_overrides",
    "overrides_option",
    "Unseen",
    "OutsideImage",
    "CarveOptions",
    "MAX_SUBSAMPLES",
]
