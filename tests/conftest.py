import os

import pytest
import torch

from artiseg.scenes.arm import make_arm

# At most 2 threads (CI's cores), shared between pytest-xdist's workers (make test runs 2): threads beyond the cores
# only wait on each other.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
torch.set_num_threads(max(1, min(2, torch.get_num_threads()) // _WORKERS))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(scope="session")
def small_arm():
    """The arm on a 32^3 grid, 41 frames (about 2 s to fit)."""
    return make_arm(frames=41, grid=32)


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


def box_sequence(frames=3, size=16, lo=4, hi=12):
    occ = torch.zeros(frames, size, size, size, dtype=torch.bool)
    occ[:, lo:hi, lo:hi, lo:hi] = True
    return occ


def arm_scores(result, arm):
    """Every score of a fit against a synthetic sequence's ground truth, EPE in voxels of its grid."""
    from artiseg.metrics import evaluate

    return evaluate(result.labels.cpu(), arm.labels, poses=result.poses.cpu(), true_poses=arm.poses,
                    spacing=arm.spacing, origin=arm.origin)  # fmt: skip
