"""``robotd train``: the dynamics model from rollouts, or the whole MBRL loop from a config.

- ``robotd train --stage model --data DIR --designs train --out CKPT``
  trains the dynamics model (GNN or an MLP baseline) with periodic
  validation and atomic checkpoints; ``--resume`` continues from CKPT.
- ``robotd train --config FILE --run DIR`` runs the model-based RL loop
  (``policy.mbrl``) described by a TOML file into a run directory;
  ``--threads N`` overrides the config's ``threads`` (a resume may change it).
- ``robotd train --config FILE --print-config`` prints FILE's settings with
  its ``base`` chain merged in (what ``RUN/config.toml`` will hold) and exits.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = "train the dynamics model (--stage model) or run the MBRL loop (--config FILE --run DIR)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--stage", choices=["model"], help="train one stage: the dynamics model")
    p.add_argument("--data", help="directory of <design>.npz rollouts (from robotd collect)")
    p.add_argument("--designs", default="train", help="train, transfer, all or comma-separated names (default train)")
    p.add_argument("--out", help="checkpoint directory to write")
    p.add_argument("--arch", choices=["gnn", "hc-mlp", "trunk-mlp"], default="gnn", help="network (default gnn)")
    p.add_argument("--steps", type=int, default=10000, help="optimiser steps (default 10000, the paper's)")
    p.add_argument("--batch", type=int, default=500, help="windows per design per step (default 500)")
    p.add_argument("--val-every", type=int, default=500, help="steps between validations/checkpoints")
    p.add_argument("--hidden", type=int, default=350, help="hidden width (default 350, the paper's model)")
    p.add_argument("--layers", type=int, default=2, help="hidden layers per MLP (default 2)")
    p.add_argument("--internal", type=int, default=100, help="GNN internal state width (default 100)")
    p.add_argument("--message", type=int, default=50, help="GNN message width (default 50)")
    p.add_argument("--seq-every", type=int, default=1000, help="steps per +1 predicted step (default 1000)")
    p.add_argument("--designs-every", type=int, default=1500, help="steps per +1 design per step (default 1500)")
    p.add_argument("--max-episodes", type=int, default=None, help="use at most N training rollouts per design")
    p.add_argument("--no-normalise", action="store_true", help="train without input/output normalisation")
    p.add_argument("--nll-beta", type=float, default=0.0,
                   help="beta-NLL loss in [0, 1] (default 0, the paper's plain Gaussian NLL; 1: squared-error "
                        "gradients for the means)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: torch's choice; with --config: the config's threads)")
    p.add_argument("--resume", action="store_true", help="continue from --out if it holds a checkpoint")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the final validation as JSON")
    p.add_argument("--config", type=Path, help="MBRL config file (TOML); with --run")
    p.add_argument("--run", type=Path, help="MBRL run directory; with --config")
    p.add_argument("--print-config", action="store_true",
                   help="with --config: print its settings, bases merged in, and exit")


def run(args: argparse.Namespace) -> int:
    from robotd.errors import ConfigError

    if args.print_config:
        if args.config is None:
            raise ConfigError("--print-config needs --config FILE")
        return _print_config(args.config)
    if args.config is not None or args.run is not None:
        if args.config is None or args.run is None or args.stage is not None:
            raise ConfigError("the MBRL loop needs both --config FILE and --run DIR (and no --stage)")
        return _run_mbrl(args.config, args.run, args.threads)
    if args.stage != "model":
        raise ConfigError("give --stage model (with --data, --out) or --config FILE --run DIR")
    if not args.data or not args.out:
        raise ConfigError("--stage model needs --data DIR (rollouts from robotd collect) and --out CKPT")
    return _run_model(args)


def _run_mbrl(config: Path, run_dir: Path, threads: int | None = None) -> int:
    import importlib

    from robotd.errors import ConfigError

    try:
        mbrl = importlib.import_module("policy.mbrl")
    except ModuleNotFoundError as exc:
        if exc.name not in ("policy.mbrl",):
            raise
        raise ConfigError("the MBRL loop (policy.mbrl) is not part of this installation yet; "
                          "train the model alone with --stage model") from exc
    if not config.is_file():
        raise ConfigError(f"config file {config} does not exist")
    return int(mbrl.run_from_config(config, run_dir, threads=threads))


def _print_config(config: Path) -> int:
    from policy.mbrl import resolved_config_text
    from policy.mbrl_config import load_config

    load_config(config)  # validates every key first, naming the problem
    print(resolved_config_text(config), end="")
    return 0


def _run_model(args: argparse.Namespace) -> int:

    from modules_hw.design import DesignError, design_set
    from policy.gnn import GNNConfig
    from policy.torch_setup import configure_torch
    from policy.train_model import ModelRun, TrainConfig, run_model_training
    from robotd.errors import ConfigError

    configure_torch(args.threads or None)
    try:
        names = design_set(args.designs)
    except DesignError as exc:
        raise ConfigError(f"--designs {args.designs!r}: {exc}") from exc
    if min(args.steps, args.batch, args.val_every, args.hidden, args.layers) < 1:
        raise ConfigError("--steps, --batch, --val-every, --hidden and --layers must be at least 1")
    if not 0.0 <= args.nll_beta <= 1.0:
        raise ConfigError(f"--nll-beta must lie in [0, 1], got {args.nll_beta}")
    gnn = GNNConfig(internal=args.internal, message=args.message, hidden=args.hidden, mlp_layers=args.layers)
    train = TrainConfig(steps=args.steps, batch_per_design=args.batch, val_every=args.val_every,
                        seq_every=args.seq_every, designs_every=args.designs_every,
                        normalise=not args.no_normalise, nll_beta=args.nll_beta, seed=args.seed)
    run = ModelRun(args.data, tuple(names), args.out, args.arch, gnn, train, max_episodes=args.max_episodes,
                   resume=args.resume, progress=not args.quiet)
    result = run_model_training(run)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"validation error {result['error']:.4f} (constant baseline {result['baseline']:.4f}) "
              f"after {result['step']} steps -> {args.out}")
        for name, d in result["designs"].items():
            print(f"  {name}: {d['error']:.4f} (baseline {d['baseline']:.4f})")
    return 0
