"""Process-wide torch settings for training and planning on CPU.

Subnormal floats (below about 1e-38) take the slow path on x86 CPUs, often
100x slower per operation. Training drifts into them: a GNN fit of the
12 training designs slowed from about 1 s to 4 s of CPU per step as its
Adam state and saturated gates filled with subnormals (1.2 s with them
flushed, measured on the same checkpoint and optimiser state). Flushing
them to zero changes results by less than 1e-38 per value.
"""

from __future__ import annotations

import torch

__all__ = ["configure_torch"]


def configure_torch(threads: int | None = None) -> bool:
    """Set torch's intra-op threads (when given) and flush subnormals to zero in this thread.

    Call it at the start of each process (and worker process) that trains
    or plans; returns whether flushing is supported on this CPU.
    """
    if threads is not None:
        torch.set_num_threads(max(1, threads))
    return bool(torch.set_flush_denormal(True))
