"""Fusion for the GNN training step (issue 3): the current eager step against a baseline revision and torch.compile.

Same workload as ``bench/gnn_throughput.py`` (12 training designs, batch
500 and 32 per design, hidden 350, one-step Gaussian NLL, forward +
backward). In one process, on the same weights, timed in alternation:

- ``base``: the training step of ``policy/gnn.py`` at ``--base`` (a git
  revision, loaded from ``git show``), its per-module loop ``base-loop``;
- ``new``: the working tree's step (fused MLP and LSTM cell nodes), its
  per-module loop ``new-loop``;
- ``compiled`` (``--compile``): ``torch.compile(dynamic=True)`` of the
  working tree's forward + loss (plain ops, inductor's C++ backend), the
  backward through AOTAutograd; the first call's compile time is printed,
  and a step on another mix of designs checks that it does not recompile;
- ``matmul``: the dense 2048^3 reference.

Prints per batch the median step times, the matmul FLOP/s share of the
reference rate, each step's speedup over ``base-loop``, and the load
average. Gradients are checked against ``base`` first.

Usage: .venv/bin/python bench/gnn_compile.py [--base REV] [--batch 500 32] [--repeats N] [--compile] [--mallopt]
Last line: ``new_share_b500: value``.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from types import ModuleType

import torch
from torch import Tensor

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gnn_throughput as gt  # noqa: E402

from modules_hw.catalog import DEFAULT_CATALOG as CAT  # noqa: E402
from modules_hw.design import TRAINING_DESIGNS, Design  # noqa: E402
from policy.gnn import GNNConfig, ModularGNN  # noqa: E402
from policy.graph import GraphBatch  # noqa: E402
from policy.layouts import model_in_dims, model_out_dims  # noqa: E402


def load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def paired(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Median wall time of each function, timed in alternation (after one warm-up call each)."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times, strict=True):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
    return [statistics.median(ts) for ts in times]


def base_module(rev: str) -> ModuleType:
    """``policy/gnn.py`` as of git revision ``rev``, imported as a separate module."""
    src = subprocess.run(["git", "show", f"{rev}:policy/gnn.py"], check=True, capture_output=True, text=True).stdout
    path = os.path.join(tempfile.mkdtemp(), "gnn_base.py")
    with open(path, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location("gnn_base", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["gnn_base"] = mod
    spec.loader.exec_module(mod)
    return mod


def keep_freed_memory() -> None:
    """glibc: keep freed blocks in the heap (mmap threshold 32 MiB, no trimming) so big buffers are not re-faulted."""
    import ctypes

    libc = ctypes.CDLL("libc.so.6")
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
    ok = [libc.mallopt(m_mmap_threshold, 32 << 20), libc.mallopt(m_trim_threshold, 1 << 30),
          libc.mallopt(m_top_pad, 64 << 20)]
    print(f"mallopt: {ok} (1 = accepted)")


def tensor_loss(gnn: ModularGNN, src: Mapping[str, Tensor], inputs: Mapping[str, Tensor],
                targets: Mapping[str, Tensor]) -> Tensor:
    """Forward (:meth:`ModularGNN.forward_tensors`, shapes from the tensors) plus the NLL: what gets compiled."""
    out = gnn.forward_tensors(src, inputs)
    loss = torch.zeros(())
    for t in out:
        loss = loss + gt.nll(out[t][0], out[t][1], targets[t])
    return loss


def grads(gnn: torch.nn.Module) -> list[Tensor]:
    return [p.grad.clone() for p in gnn.parameters() if p.grad is not None]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="HEAD", help="git revision of the baseline policy/gnn.py (default HEAD)")
    ap.add_argument("--batch", type=int, nargs="+", default=[500, 32])
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats at batch 500 (4x that at smaller batches)")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile of the step")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--mallopt", action="store_true", help="keep freed memory in the heap (see keep_freed_memory)")
    args = ap.parse_args()
    if args.mallopt:
        keep_freed_memory()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    gnn = ModularGNN(CAT, model_in_dims(CAT), model_out_dims(CAT), GNNConfig())
    base = base_module(args.base)
    old = base.ModularGNN(CAT, model_in_dims(CAT), model_out_dims(CAT), base.GNNConfig())
    old.load_state_dict(gnn.state_dict())
    print(f"threads {args.threads}; base {args.base}; load average {load()}")
    compiled = torch.compile(tensor_loss, dynamic=True) if args.compile else None
    share_b500 = 0.0
    for batch in args.batch:
        w_new, w_old = gt.Workload(gnn, batch), gt.Workload(old, batch)
        src = w_new.graph.incoming_src

        def comp(work: gt.Workload = w_new) -> None:
            assert compiled is not None
            gnn.zero_grad(set_to_none=True)
            compiled(gnn, work.graph.incoming_src, work.inputs, work.targets).backward()

        w_old.vectorised()
        ref = grads(old)
        w_new.vectorised()
        err = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(grads(gnn), ref, strict=True))
        print(f"batch {batch}: new vs base gradients, max difference / max |base| {err:.1e}")
        fns: dict[str, Callable[[], object]] = {"base": w_old.vectorised, "new": w_new.vectorised}
        if compiled is not None:
            t0 = time.perf_counter()
            comp()
            print(f"  compiled: first call {time.perf_counter() - t0:.1f} s (load {load()})")
            err = max(float((a - b).abs().max() / b.abs().max()) for a, b in zip(grads(gnn), ref, strict=True))
            print(f"  compiled vs base gradients {err:.1e}")
            other = GraphBatch.from_designs([Design.from_name(n) for n in TRAINING_DESIGNS[:7]], [batch + 3] * 7)
            w_other = gt.Workload.__new__(gt.Workload)
            ind, outd = model_in_dims(CAT), model_out_dims(CAT)
            w_other.inputs = {t: torch.randn(other.num_modules[t], ind[t]) for t in CAT.names}
            w_other.targets = {t: torch.randn(other.num_modules[t], outd[t]) for t in CAT.names}
            w_other.graph = other
            t0 = time.perf_counter()
            comp(w_other)
            print(f"  compiled: step on 7 other-sized designs {time.perf_counter() - t0:.1f} s")
            fns["compiled"] = comp
        fns["base-loop"] = w_old.loop
        if batch <= 64:
            fns["new-loop"] = w_new.loop
        fns["matmul"] = gt.matmul
        names = list(fns)
        repeats = args.repeats if batch >= 500 else 4 * args.repeats
        ts = dict(zip(names, paired([fns[n] for n in names], repeats), strict=True))
        rate = 4 * 2 * gt.MATMUL_N**3 / ts["matmul"]
        flops = gt.step_flops(gnn, w_new.graph)
        print(f"  matmul reference {rate / 1e9:.1f} GFLOP/s; {flops / 1e9:.1f} GFLOP per step")
        for n in names[:-1]:
            print(f"  {n:>9}: {ts[n] * 1e3:8.1f} ms  {flops / ts[n] / rate:4.0%} of the matmul rate  "
                  f"{ts['base-loop'] / ts[n]:5.2f}x base-loop  {ts['base'] / ts[n]:5.2f}x base")
        if batch == 500:
            share_b500 = flops / ts["new"] / rate
        print(f"  load average {load()}")
        del src
    if compiled is not None:
        from torch._dynamo.utils import counters
        print("dynamo:", dict(counters["stats"]))
    print(f"new_share_b500: {share_b500:.2f}")


if __name__ == "__main__":
    main()
