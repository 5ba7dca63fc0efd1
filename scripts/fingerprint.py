#!/usr/bin/env python
"""Fingerprints of a few fits, to show that a change left the fit's results bit-identical.

    python scripts/fingerprint.py --json after.json        # on the changed code
    git stash; python scripts/fingerprint.py --json before.json; git stash pop
    diff before.json after.json                               # nothing: labels, posteriors and poses bit-identical

Each case prints the first 16 hex digits of the sha256 of its result's labels, posterior and poses (through the
public API only, so the script runs on any layout of the package). Results are bit-identical from run to run on one
machine with the same torch, thread count and CPU kernel set; they differ across those.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import warnings

import torch

import artiseg


def _digest(tensor: torch.Tensor) -> str:
    return hashlib.sha256(tensor.detach().cpu().contiguous().numpy().tobytes()).hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the fingerprints here too")
    parser.add_argument("--no-robot", action="store_true", help="leave out the xarm6 case (needs artiseg[scenes])")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    out: dict[str, dict[str, str]] = {}

    def record(name: str, result: artiseg.FitResult) -> None:
        out[name] = {key: _digest(getattr(result, key)) for key in ("labels", "posterior", "poses")}
        print(name, out[name], flush=True)

    arm = artiseg.make_arm(frames=31, grid=32)
    record("arm32", artiseg.fit(arm.volumes, parts=3))
    lbfgs = artiseg.config_from_dict({"pose": {"optimizer": "lbfgs"}})
    record("arm32_lbfgs", artiseg.fit(arm.volumes, parts=3, config=lbfgs))
    record("arm32_truthstart", artiseg.fit(arm.volumes, parts=3, init_labels=arm.labels))
    from artiseg.hull import carve_synthetic

    hulls = carve_synthetic(arm, 6, image_size=96)
    record("arm32_carved", artiseg.fit(hulls, parts=3, config=artiseg.FitConfig().for_hulls()))
    if not args.no_robot:
        from artiseg.scenes import make_robot

        robot = make_robot("xarm6", frames=13, grid=32)
        record("xarm6_32", artiseg.fit(robot.volumes, parts=int(robot.poses.shape[1]), spacing=robot.spacing,
                                       origin=robot.origin))  # fmt: skip
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
