"""Behaviour cloning again on a finished run's MPC data, with another budget or a warm start.

    python -m policy.bc_rerun --run runs/cpu4 --iteration 1 --steps 8000 --max-seconds 660 \\
        [--init CKPT] [--mirror] --out runs/cpu4/bc_warm/policy

Trains the run's policy network (``[bc]`` of the run's config, with
``--steps`` and ``--max-seconds`` instead of its own) on the MPC
trajectories of ``--iteration``, exactly as the run's ``bc`` stage does,
fresh or from the weights of ``--init`` (a policy checkpoint of the same
sizes, as later MBRL iterations warm-start from the previous one).
``--hidden``, ``--internal``, ``--message`` and ``--lstm-hidden`` clone a
policy of other widths (fresh; the manifest records them).
The DAgger labels the loop made for those iterations (``[dagger]``) come along,
as in the run's bc stage; ``--dagger DIR`` (repeatable) adds those of ``python -m policy.dagger``
(``--dagger-repeat K``: each pair K times; the held-out pairs are drawn from the
merged set, copies included); ``--dagger-only`` clones those labels alone, without
the MPC runs (``[bc] mpc_runs = false``).
``--iteration 1,2,3`` clones the runs of those iterations together (the
paper clones only the latest; with a few hundred runs per iteration the
students overfit it). Writes the checkpoint to ``--out`` and prints its
metric on the training designs.
The run directory itself is not changed. The shipped policy was made this way
(its command: docs/policy_report.md, "What ships").
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import Design
from policy import eval_report
from policy.bc import train_bc
from policy.checkpoint import load_checkpoint, save_checkpoint
from policy.dagger import labels_only_pairs, with_dagger_pairs
from policy.mbrl import Loop, _evaluate
from policy.mbrl_config import load_config
from policy.policy_net import build_policy
from policy.rundir import RunDir
from policy.torch_setup import configure_torch

WIDTHS = ("hidden", "internal", "message", "lstm_hidden")
"""The ``[bc]`` network widths ``--hidden`` ... ``--lstm-hidden`` may override."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True, help="a run directory of robotd train")
    ap.add_argument("--iteration", type=parse_iterations, default=(1,),
                    help="whose MPC trajectories to clone (a comma list merges iterations)")
    ap.add_argument("--steps", type=int, required=True)
    ap.add_argument("--max-seconds", type=float, default=0.0, help="wall-time cap (0: none)")
    ap.add_argument("--lr", type=float, default=None, help="learning rate (default: the run's [bc] setting)")
    ap.add_argument("--lr-final-factor", type=float, default=None,
                    help="anneal the learning rate to lr x this (default: the run's [bc] setting)")
    ap.add_argument("--nll-beta", type=float, default=None,
                    help="beta-NLL exponent of the cloning loss in [0, 1] (default: the run's [bc] setting)")
    ap.add_argument("--mirror", action="store_true",
                    help="also clone every training pair's left/right mirror image (bc.mirror)")
    for width in WIDTHS:
        ap.add_argument(f"--{width.replace('_', '-')}", type=int, default=None,
                        help=f"the policy's {width.replace('_', ' ')} width (default: the run's [bc] setting)")
    ap.add_argument("--init", type=Path, default=None, help="policy checkpoint to start from (default: fresh)")
    ap.add_argument("--seed", type=int, default=None,
                    help="seed of the initialisation, batches and noise (default: the run's seed + the last iteration, "
                         "as the run's own bc stage); another seed shows how much a cloning moves by chance")
    ap.add_argument("--dagger", type=Path, action="append", default=[],
                    help="also clone the DAgger labels of this directory (python -m policy.dagger; repeatable)")
    ap.add_argument("--dagger-repeat", type=int, default=1,
                    help="append each DAgger pair this many times (oversampling; default 1)")
    ap.add_argument("--dagger-only", action="store_true",
                    help="clone the DAgger labels alone, not the MPC runs ([bc] mpc_runs = false)")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint directory to write")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.dagger_repeat < 1:
        ap.error(f"--dagger-repeat must be at least 1, got {args.dagger_repeat}")
    if args.lr is not None and not args.lr > 0:
        ap.error(f"--lr must be above 0, got {args.lr}")
    if args.nll_beta is not None and not 0.0 <= args.nll_beta <= 1.0:
        ap.error(f"--nll-beta must lie in [0, 1], got {args.nll_beta}")
    cfg = load_config(args.run / "config.toml")
    bc = replace(cfg.bc, steps=args.steps, max_seconds=args.max_seconds)
    if args.lr is not None:
        bc = replace(bc, lr=args.lr)
    if args.lr_final_factor is not None:
        bc = replace(bc, lr_final_factor=args.lr_final_factor)
    if args.nll_beta is not None:
        bc = replace(bc, nll_beta=args.nll_beta)
    if args.mirror:
        bc = replace(bc, mirror=True)
    widths = {k: getattr(args, k) for k in WIDTHS}
    if any(v is not None and v < 1 for v in widths.values()):
        ap.error(f"widths must be at least 1, got {widths}")
    bc = replace(bc, **{k: v for k, v in widths.items() if v is not None})
    cfg = replace(cfg, bc=bc)
    configure_torch(cfg.threads)
    loop = Loop(cfg, RunDir(args.run), progress=not args.quiet)
    its = args.iteration
    if not args.dagger_only:
        data = loop.cloning_pairs(its)
        if args.dagger:
            data = with_dagger_pairs(data, args.dagger, cfg.bc, args.dagger_repeat)
    else:
        dirs = loop.dagger_dirs(its) + list(args.dagger)
        if not dirs:
            ap.error("--dagger-only needs DAgger labels: give --dagger DIR or iterations with a dagger stage")
        data = labels_only_pairs([Design.from_name(n) for n in loop.names], dirs, cfg.bc)
    seed = cfg.seed + its[-1] if args.seed is None else args.seed
    torch.manual_seed(seed)
    net = build_policy(DEFAULT_CATALOG, cfg.bc.gnn())
    if args.init is not None:
        start, _ = load_checkpoint(args.init, kind="policy")
        net.load_state_dict(start.state_dict())  # refuses weights of other sizes
    result = train_bc(net, data, cfg.bc, seed=seed, progress=not args.quiet)
    cloned = (f"the DAgger labels of {', '.join(map(str, dirs))} alone (no MPC runs)" if args.dagger_only
              else f"{args.run} iteration {','.join(map(str, its))}")
    note = (f"behaviour cloning on {cloned}, {result.steps} steps"
            + (", with mirror pairs" if cfg.bc.mirror else "")
            + (f", warm-started from {args.init}" if args.init else "")
            + (f", seed {seed}" if args.seed is not None else "")
            + (f", lr {bc.lr:g}" if args.lr is not None else "")
            + (f", with the DAgger labels of {', '.join(map(str, args.dagger))} x{args.dagger_repeat}"
               if args.dagger and not args.dagger_only else ""))
    save_checkpoint(args.out, net, loop.policy_manifest(its[-1], note=note, cloned_iterations=list(its)))
    results = _evaluate(args.out, loop.names, cfg, not args.quiet)
    means = eval_report.set_means(results)
    print(json.dumps({"bc_train_loss": result.train_loss, "bc_val_loss": result.val_loss,
                      "bc_steps": result.steps, "pairs": result.pairs, "metric_train": means.get("train")}))
    return 0


def parse_iterations(text: str) -> tuple[int, ...]:
    """``"3"`` or ``"1,2,3"`` -> the iterations (argparse type; raises ArgumentTypeError)."""
    try:
        its = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give an iteration or a comma list, e.g. 1,2,3") from None
    if not its or min(its) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: iterations count from 1")
    return its


if __name__ == "__main__":
    raise SystemExit(main())
