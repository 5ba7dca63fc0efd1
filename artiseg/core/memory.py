"""Handing the memory a fit has freed back to the system, between the steps that hold the most.

A fit allocates and frees many tensors of 1-64 MB a chunk of frames at a time. glibc's allocator keeps what is
freed: past the first free of a large block it serves every request below 32 MiB from its heaps (one per thread
that allocates: torch's own threads among them), and a heap only shrinks from its top. The
freed holes stay resident, so the resident set of a long fit grows by hundreds of MB more than its tensors hold
(a 128^3 x 200-frame, 30-part fit held 1.36 GB of tensors in a resident set of 2.43 GB when it built its result;
``malloc_trim`` brought that to 1.74 GB). :func:`release_freed` asks the allocator to return every free page, as
dask's workers do. The fit calls it after each chunk of distance fields and of the final refinement, each tracked
motion, each EM iteration and before its result. Elsewhere than glibc it does nothing; it never touches the memory
of live tensors, nor the CUDA caching allocator's.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys
from collections.abc import Callable

__all__ = ["release_freed"]


@functools.cache
def _trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, or None where the C library has none (macOS, Windows, musl)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim  # type: ignore[no-any-return]


def release_freed() -> bool:
    """Return the pages the C allocator holds freed to the system; whether the allocator could be asked. The
    memory of live tensors and arrays is untouched, so results do not change. Measured cost: called at every
    log message of a 96^3 x 100-frame, 30-part fit, the calls took 1.0 s of its 214 s."""
    trim = _trim()
    if trim is None:
        return False
    trim(0)
    return True
