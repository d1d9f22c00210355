"""MLP policy baselines through the same pipeline: BC on a run's TrajOpt data, then evaluation.

- ``hc-mlp``: the hardware-conditioned MLP (per-port slots, one-hot module
  types) runs any design on the standard body, so it is evaluated on the
  training and the transfer designs;
- ``trunk-mlp``: the shared-trunk MLP has an input and an output layer per
  training design and cannot transfer; it is evaluated on the training
  designs only.

Both are cloned from the same pairs as the GNN policy of that iteration
(the same ``[bc]`` settings, widths included) and saved as policy
checkpoints under ``RUN/baselines/<arch>``::

    python -m policy.baselines --config configs/cpu.toml --run runs/cpu --iteration 2
    python -m policy.baselines --config configs/cpu_beta_runs48_gait_long8.toml --run runs/runs48G9 --iteration 8,9
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from modules_hw.catalog import DEFAULT_CATALOG
from modules_hw.design import design_set
from policy import eval_report, layouts
from policy.bc import bc_pairs, train_bc
from policy.bc_rerun import parse_iterations
from policy.checkpoint import make_manifest, save_checkpoint
from policy.evaluate import EvalSettings, default_workers, evaluate_designs
from policy.goals import DEFAULT_LIMITS
from policy.mbrl_config import MBRLConfig, TrainConfigError, config_from_dict, config_to_dict, load_config
from policy.rundir import atomic_write_text
from policy.torch_setup import configure_torch
from policy.train_model import build_core
from policy.trajdata import TrajData, load_trajdata

__all__ = ["BASELINES", "train_baseline", "evaluate_baseline", "main"]

BASELINES: dict[str, str] = {"hc-mlp": "all", "trunk-mlp": "train"}
"""Architecture -> the design set it can be evaluated on."""


def train_baseline(cfg: MBRLConfig, run_dir: Path, arch: str, iteration: int | Sequence[int],
                   progress: bool = True) -> Path:
    """Clone an MLP policy from the TrajOpt data of ``iteration`` (or of several, merged as
    ``policy.bc_rerun --iteration 8,9`` merges them); return its checkpoint."""
    its = (iteration,) if isinstance(iteration, int) else tuple(iteration)
    names = list(cfg.designs)
    data = [bc_pairs(TrajData.concat([load_trajdata(run_dir / f"iter{i}" / "trajopt" / f"{n}.npz") for i in its]),
                     cfg.bc) for n in names]
    last = its[-1]  # seeds and the manifest's iteration, as for one iteration
    torch.manual_seed(cfg.seed + 100 + last)
    net = build_core(arch, DEFAULT_CATALOG, names, cfg.bc.gnn(),
                     layouts.policy_in_dims(DEFAULT_CATALOG), layouts.policy_out_dims(DEFAULT_CATALOG))
    result = train_bc(net, data, cfg.bc, seed=cfg.seed + last, progress=progress)  # type: ignore[arg-type]
    manifest = make_manifest(
        "policy", arch, DEFAULT_CATALOG, cfg.bc.gnn(), dt=DEFAULT_LIMITS.dt,
        goal_limits={"max_speed": DEFAULT_LIMITS.max_speed, "max_yaw_rate": DEFAULT_LIMITS.max_yaw_rate},
        designs=names, trained=True, iteration=last, cloned_iterations=list(its), train_config=config_to_dict(cfg),
        bc={"train_loss": result.train_loss, "val_loss": result.val_loss, "val_u_mse": result.val_u_mse,
            "pairs": result.pairs, "steps": result.steps},
    )
    return save_checkpoint(run_dir / "baselines" / arch, net, manifest)


def evaluate_baseline(cfg: MBRLConfig, ckpt: Path, arch: str, designs: str | None = None,
                      progress: bool = True) -> dict[str, Any]:
    """Evaluate a baseline checkpoint on the designs it can run; write its reports beside it."""
    from policy.mbrl import CheckpointPolicy

    spec = designs or BASELINES[arch]
    names = design_set(spec)
    if arch == "trunk-mlp":
        names = [n for n in names if n in cfg.designs]
    settings = EvalSettings(windows=cfg.eval.windows, seed=cfg.seed, sim=cfg.sim.world())
    results = evaluate_designs(names, CheckpointPolicy(ckpt), settings, default_workers(cfg.eval.workers), progress)
    eval_report.write_all(results, ckpt.parent / f"{arch}-eval", label=arch)
    return eval_report.to_json(results)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="train and evaluate the MLP policy baselines of a run")
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--iteration", type=parse_iterations, required=True,
                   help="whose TrajOpt data to clone (a comma list merges iterations, e.g. 8,9)")
    p.add_argument("--arch", choices=sorted(BASELINES), action="append", help="default: both")
    p.add_argument("--designs", default=None, help="override the evaluated designs (e.g. a transfer subset)")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    stored = args.run / "config.json"
    if stored.is_file():  # the baselines clone the run's MPC runs and are evaluated in the run's world
        ran = config_from_dict(json.loads(stored.read_text()), str(stored)).sim
        if ran != cfg.sim:
            raise TrainConfigError(f"{args.config}: [sim] {ran.world().describe()} in {args.run}, but "
                                   f"{cfg.sim.world().describe()} here; give the run's config")
    configure_torch(cfg.threads)
    summary = {}
    for arch in args.arch or sorted(BASELINES):
        ckpt = train_baseline(cfg, args.run, arch, args.iteration)
        summary[arch] = evaluate_baseline(cfg, ckpt, arch, args.designs)["means"]
        print(arch, json.dumps(summary[arch]), flush=True)
    atomic_write_text(args.run / "baselines" / "summary.json", json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
