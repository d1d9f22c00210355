"""GNN throughput: vectorised per-type forward vs a per-module loop on the same weights.

Figures (same run, same weights, same thread count):

- training samples/s, forward + backward of a one-step Gaussian NLL over the
  12 training designs, at batch 500 and 32 per design (model sizes: hidden
  350), vectorised (one GraphBatch of all designs) vs the per-module loop
  (one design at a time, module by module, gradients accumulated: the
  authors' approach);
- inference latency for llllll at batch 1 (policy sizes: hidden 250):
  PolicyRunner.act vs its previous path (the stacked NumpyPlan), the
  per-type FrozenGNN path and the loop under inference_mode, with the
  runner's NumPy calls and matmul FLOPs per forward; the same for the
  shipped policy checkpoint (hidden 96). Three latencies: alternated (one
  call of each path in turn, so each call finds the caches as the others
  left them), caches evicted (64 MB read before each call) and warm (blocks
  of back-to-back calls, the usual definition of inference latency; the
  inference target is checked on it, the others are printed beside it);
- at batch 500, the matmul FLOP/s the vectorised step achieves as a
  fraction of this machine's dense matmul rate, measured in the same run.

All timings of one figure are taken in alternation (vectorised, loop,
matmul reference, repeat) and the medians reported, so that load from
other processes on a shared machine hits each alike; the load average is
printed before and after. ``--clock cpu`` times with the process's CPU
time instead of the wall clock (meaningful at ``--threads 1`` on a machine
that other processes share: time spent preempted is not counted). The
last lines compare the figures with the targets (batch 500 at least 70% of
the matmul rate, batch 32 at least 5x the loop, inference at most 0.5 ms).

Usage: .venv/bin/python bench/gnn_throughput.py [--threads N] [--repeats N] [--clock wall|cpu]
Last line: ``speedup_b32: value``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from inference_paths import DesignPlan, FrozenGNN, NumpyPlan
from torch import nn

from modules_hw.catalog import DEFAULT_CATALOG as CAT
from modules_hw.design import TRAINING_DESIGNS, Design
from policy.checkpoint import load_checkpoint, make_manifest
from policy.gnn import GNNConfig, ModularGNN, loop_forward
from policy.graph import GraphBatch
from policy.layouts import model_in_dims, model_out_dims, policy_in_dims, policy_inputs, policy_out_dims
from policy.runtime import PolicyRunner

CLOCK: Callable[[], float] = time.perf_counter


def paired(fns: list[Callable[[], object]], repeats: int, before: Callable[[], object] | None = None) -> list[float]:
    """Median time [s] of each function (on :data:`CLOCK`), timed in alternation so load changes hit all alike.

    ``before`` runs untimed before each timed call.
    """
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, ts in zip(fns, times, strict=True):
            if before is not None:
                before()
            t = CLOCK()
            fn()
            ts.append(CLOCK() - t)
    return [statistics.median(ts) for ts in times]


def nll(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (0.5 * ((target - mean) ** 2 * torch.exp(-logvar) + logvar)).sum()


def linear_flops(seq: nn.Module, rows: int) -> int:
    return sum(2 * rows * m.in_features * m.out_features for m in seq.modules() if isinstance(m, nn.Linear))


def step_flops(gnn: ModularGNN, graph: GraphBatch) -> int:
    """Matmul FLOPs of one forward + backward (backward = 2x forward) over ``graph``."""
    fwd = 0
    for t in CAT.names:
        n, net = graph.num_modules[t], gnn.net(t)
        if n == 0:
            continue
        fwd += linear_flops(net.inp, n)
        fwd += gnn.config.n_int * (linear_flops(net.msg, n) + linear_flops(net.cell, n) + linear_flops(net.update, n))
        fwd += linear_flops(net.out, n) if net.out is not None else 0
    return 3 * fwd


MATMUL_N = 2048
_A, _B = torch.randn(MATMUL_N, MATMUL_N), torch.randn(MATMUL_N, MATMUL_N)


def matmul(reps: int = 4) -> None:
    """Dense float32 matmuls (2048^3), the machine's reference rate."""
    for _ in range(reps):
        _A @ _B


class Workload:
    """Random per-module inputs and targets of the 12 training designs at one batch size."""

    def __init__(self, gnn: ModularGNN, batch: int) -> None:
        self.gnn = gnn
        self.designs = [Design.from_name(n) for n in TRAINING_DESIGNS]
        self.graph = GraphBatch.from_designs(self.designs, [batch] * len(self.designs))
        ind, outd = model_in_dims(CAT), model_out_dims(CAT)
        gen = torch.Generator().manual_seed(0)
        self.per_design = [([torch.randn(batch, ind[m.type], generator=gen) for m in d.modules],
                            [torch.randn(batch, outd[m.type], generator=gen) for m in d.modules])
                           for d in self.designs]
        flat_in = [torch.cat(x, dim=-1) for x, _ in self.per_design]
        flat_tg = [torch.cat(y, dim=-1) for _, y in self.per_design]
        self.inputs = self.graph.pack(flat_in, ind)
        self.targets = self.graph.pack(flat_tg, outd)

    def vectorised(self) -> None:
        self.gnn.zero_grad(set_to_none=True)
        out = self.gnn(self.graph, self.inputs)
        loss = sum(nll(out[t][0], out[t][1], self.targets[t]) for t in CAT.names)
        loss.backward()  # type: ignore[union-attr]

    def loop(self) -> None:
        self.gnn.zero_grad(set_to_none=True)
        for design, (xs, ys) in zip(self.designs, self.per_design, strict=True):
            outs = loop_forward(self.gnn, design, xs)
            loss = sum(nll(m, lv, y) for (m, lv), y in zip(outs, ys, strict=True))
            loss.backward()  # type: ignore[union-attr]


def check_same(work: Workload) -> float:
    """Largest difference between the two implementations' outputs (same weights)."""
    with torch.no_grad():
        out = work.gnn(work.graph, work.inputs)
        flat = work.graph.unpack({t: out[t][0] for t in CAT.names}, model_out_dims(CAT))
        diff = 0.0
        for design, (xs, _), f in zip(work.designs, work.per_design, flat, strict=True):
            ref = torch.cat([m for m, _ in loop_forward(work.gnn, design, xs)], dim=-1)
            diff = max(diff, float((ref - f).abs().max()))
    return diff


def inference(net: ModularGNN, repeats: int) -> dict[str, float]:
    """Latency [s] of llllll at batch 1 with ``net``'s weights, timed in alternation.

    ``runner``: PolicyRunner.act (its CompiledPlan); ``previous``: the
    runner's previous path (the stacked, zero-padded NumpyPlan) with the
    same copies in and out, for a ratio measured in the same run; ``frozen``:
    the older per-type FrozenGNN path; ``loop``: the per-module loop under
    inference_mode. Also ``ops`` and ``flops``: NumPy calls and matmul
    FLOPs of one CompiledPlan forward.
    """
    design = Design.from_name("llllll")
    runner = PolicyRunner.from_checkpoint((net, make_manifest("policy", "gnn", CAT, net.config)), design)
    rng = np.random.default_rng(0)
    inputs = policy_inputs(design, [rng.normal(size=CAT[m.type].state_dim) for m in design.modules], np.zeros(3))
    per_module = [torch.from_numpy(x.astype(np.float32))[None] for x in inputs]

    def loop() -> None:
        with torch.inference_mode():
            outs = loop_forward(net, design, per_module)
            [m.numpy().copy() for m, _ in outs]

    frozen, graph = FrozenGNN(net), GraphBatch.repeat(design, 1)
    rank = graph.templates[0].rank
    typed = {t: torch.zeros(graph.num_modules[t], d) for t, d in policy_in_dims(CAT).items()}

    def per_type() -> None:
        for i, (m, x) in enumerate(zip(design.modules, inputs, strict=True)):
            typed[m.type].numpy()[rank[i]] = x
        with torch.inference_mode():
            means = {t: v.numpy() for t, v in frozen(graph, typed).items()}
        [means[m.type][rank[i]].copy() for i, m in enumerate(design.modules)]

    stacked = DesignPlan(net, graph)
    old = NumpyPlan(stacked)
    slots = [old.inputs[stacked.types.index(m.type), rank[i], : x.shape[0]] for i, (m, x) in
             enumerate(zip(design.modules, inputs, strict=True))]
    out_at = [(stacked.out_types.index(m.type), rank[i]) if m.type in stacked.out_types else None
              for i, m in enumerate(design.modules)]

    def previous() -> None:
        for view, x in zip(slots, inputs, strict=True):
            view[...] = x
        means = old()
        assert means is not None
        result = [np.zeros(0, np.float32) if at is None else means[at[0], at[1]].copy() for at in out_at]
        bool(np.isfinite(np.concatenate(result)).all())

    def act() -> None:
        runner.act(inputs)

    fns: list[Callable[[], object]] = [act, previous, per_type, loop]
    for _ in range(50):
        for fn in fns:
            fn()
    tr, tp, tf, tl = paired(fns, max(repeats * 200, 400))
    cold_r, cold_p = paired([act, previous], max(repeats * 40, 100), before=_evict)
    warm_r, warm_l = paired([_calls(act, WARM_CALLS), _calls(loop, WARM_CALLS // 10)], max(repeats * 10, 20))
    plan = runner._plan
    assert plan is not None
    return {"runner": tr, "previous": tp, "frozen": tf, "loop": tl, "cold_runner": cold_r,
            "cold_previous": cold_p, "warm_runner": warm_r / WARM_CALLS, "warm_loop": warm_l / (WARM_CALLS // 10),
            "ops": plan.num_ops, "flops": plan.matmul_flops}


WARM_CALLS = 50
"""Back-to-back calls per timed block of the warm latency (the loop: a tenth as many)."""


def _calls(fn: Callable[[], object], n: int) -> Callable[[], None]:
    """``fn`` called ``n`` times back to back: the warm latency (weights and code in cache)."""
    def calls() -> None:
        for _ in range(n):
            fn()

    return calls


_EVICT = np.ones(16 << 20, dtype=np.float32)


def _evict() -> None:
    """Read 64 MB (more than the L3 cache), as a control tick's other work does between two forwards."""
    _EVICT.sum()


def shipped_policy() -> ModularGNN | None:
    """The shipped policy checkpoint's network (hidden 96), None where it cannot be loaded."""
    try:
        net, _ = load_checkpoint(Path(__file__).resolve().parents[1] / "robotd" / "assets" / "policy", kind="policy")
    except (OSError, ValueError):
        return None
    return net if isinstance(net, ModularGNN) else None


def _load() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats per training figure")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall clock (default) or the process's CPU time")
    args = parser.parse_args()
    global CLOCK
    CLOCK = time.perf_counter if args.clock == "wall" else time.process_time
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    gnn = ModularGNN(CAT, model_in_dims(CAT), model_out_dims(CAT), GNNConfig())
    print(f"threads {args.threads}; clock {args.clock}; load average {_load()}; "
          f"model GNN {gnn.num_parameters():,} parameters (hidden 350)")
    speedups, fraction = {}, 0.0
    for batch in (500, 32):
        work = Workload(gnn, batch)
        diff = check_same(work)
        samples = batch * len(work.designs)
        repeats = args.repeats if batch == 500 else 4 * args.repeats
        tv, tl, tm = paired([work.vectorised, work.loop, matmul], repeats)
        rate = 4 * 2 * MATMUL_N**3 / tm
        print(f"dense matmul ({MATMUL_N}^3 float32, timed between the runs): {rate / 1e9:.1f} GFLOP/s")
        speedups[batch] = tl / tv
        print(f"batch {batch} x 12 designs: vectorised {tv * 1e3:.1f} ms/step = {samples / tv:,.0f} samples/s; "
              f"loop {tl * 1e3:.1f} ms/step = {samples / tl:,.0f} samples/s; speedup {tl / tv:.2f}x "
              f"(max output difference {diff:.1e})")
        if batch == 500:
            flops = step_flops(gnn, work.graph)
            fraction = flops / tv / rate
            print(f"batch 500: {flops / 1e9:.1f} GFLOP per step (matmuls, fwd + bwd); vectorised "
                  f"{flops / tv / 1e9:.1f} GFLOP/s = {flops / tv / rate:.0%} of the matmul rate; "
                  f"loop {flops / tl / 1e9:.1f} GFLOP/s = {flops / tl / rate:.0%}")
    torch.manual_seed(0)
    policy = ModularGNN(CAT, policy_in_dims(CAT), policy_out_dims(CAT), GNNConfig.policy()).eval()
    inf = inference(policy, args.repeats)
    tr = inf["runner"]
    print(f"inference llllll batch 1 (policy, hidden 250): runner {tr * 1e3:.3f} ms, loop {inf['loop'] * 1e3:.3f} ms, "
          f"speedup {inf['loop'] / tr:.2f}x; previous runner path (stacked NumpyPlan) {inf['previous'] * 1e3:.3f} ms "
          f"(runner / that {tr / inf['previous']:.2f}); per-type FrozenGNN path {inf['frozen'] * 1e3:.3f} ms "
          f"(runner / that {tr / inf['frozen']:.2f})")
    print(f"inference llllll batch 1: {inf['ops']:.0f} NumPy calls, {inf['flops'] / 1e6:.2f} MFLOP of matmuls per "
          f"forward = {inf['flops'] / tr / 1e9:.1f} GFLOP/s ({inf['flops'] / tr / rate:.0%} of the dense matmul rate); "
          f"caches evicted before each call: runner {inf['cold_runner'] * 1e3:.3f} ms, previous path "
          f"{inf['cold_previous'] * 1e3:.3f} ms (runner / that {inf['cold_runner'] / inf['cold_previous']:.2f})")
    warm = inf["warm_runner"]
    print(f"inference llllll batch 1, warm ({WARM_CALLS} calls back to back, blocks in alternation): runner "
          f"{warm * 1e3:.3f} ms, loop {inf['warm_loop'] * 1e3:.3f} ms, speedup {inf['warm_loop'] / warm:.1f}x")
    shipped = shipped_policy()
    if shipped is not None:
        sh = inference(shipped, args.repeats)
        print(f"inference llllll batch 1 (shipped policy, hidden {shipped.config.hidden}): runner "
              f"{sh['runner'] * 1e3:.3f} ms, previous runner path {sh['previous'] * 1e3:.3f} ms "
              f"(runner / that {sh['runner'] / sh['previous']:.2f}), loop {sh['loop'] * 1e3:.3f} ms; caches evicted: "
              f"runner {sh['cold_runner'] * 1e3:.3f} ms, previous {sh['cold_previous'] * 1e3:.3f} ms; "
              f"warm: runner {sh['warm_runner'] * 1e3:.3f} ms")
    print(f"load average {_load()}")
    print(f"targets: batch 500 {fraction:.0%} of the matmul rate (target >= 70%): {_met(fraction >= 0.7)}; "
          f"batch 32 {speedups[32]:.2f}x the loop (target >= 5x): {_met(speedups[32] >= 5)}; "
          f"inference {warm * 1e3:.3f} ms warm (target <= 0.5 ms): {_met(warm <= 0.5e-3)}, "
          f"{tr * 1e3:.3f} ms alternated with the other paths: {_met(tr <= 0.5e-3)}")
    print(f"speedup_b32: {speedups[32]:.2f}")


if __name__ == "__main__":
    main()
