"""Export a policy checkpoint with inference settings, evaluated as it will run.

    python -m policy.export --policy runs/runs48G9/policy --out robotd/assets/policy --mirror-average \\
        --designs all --workers 1 --report runs/runs48G9/final_mirror

    python -m policy.export --policy runs/search/round5h --out robotd/assets/policy --heading-hold 4 \
        --heading-turn-cap 0.85 --heading-turn-cap-min-legs 4 --mirror-average-asymmetric

Copies the weights, sets the manifest's ``inference`` settings (read by
``policy.runtime.PolicyRunner``: ``mirror_average`` averages each action with
the mirror image of the action for the mirrored situation; ``heading_hold``
is the gain of the heading hold the controllers put around the policy,
``policy.heading``), evaluates the result on ``--designs`` with the
velocity-matching metric and stores that evaluation in the manifest, with
the ``robotd eval`` command that reproduces it. With a heading hold the
policy alone is evaluated too (``evaluation_policy_alone``: its set means and
command), the figure the paper's protocol gives. ``--report`` also writes
eval.csv / eval.md / eval.png there.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from modules_hw.design import design_set
from policy import eval_report
from policy.checkpoint import load_checkpoint, save_checkpoint
from policy.evaluate import EvalSettings, default_workers, evaluate_designs
from policy.mbrl import CheckpointPolicy
from policy.mbrl_config import sim_of_manifest
from policy.runtime import ASYMMETRIC, PolicyRunner
from policy.torch_setup import configure_torch


def export(src: Path, out: Path, mirror_average: bool | str, designs: str = "all", workers: int = 0,
           report: Path | None = None, progress: bool = True, heading_hold: float = 0.0,
           heading_turn_cap: float | None = None, heading_turn_cap_min_legs: int = 0) -> dict[str, float]:
    """Write ``src`` to ``out`` with the inference settings and its evaluation; the set means."""
    net, manifest = load_checkpoint(src, kind="policy")
    inference = {**manifest.get("inference", {}), "mirror_average": mirror_average, "heading_hold": heading_hold}
    inference.pop("heading_turn_cap", None)
    inference.pop("heading_turn_cap_min_legs", None)
    if heading_turn_cap is not None:
        inference["heading_turn_cap"] = heading_turn_cap
    if heading_turn_cap_min_legs:
        inference["heading_turn_cap_min_legs"] = heading_turn_cap_min_legs
    manifest["inference"] = inference
    PolicyRunner(net, manifest)  # refuses bad settings before any simulation
    settings = EvalSettings(sim=sim_of_manifest(manifest))  # the world the policy was trained in
    names, workers = design_set(designs), default_workers(workers)
    with tempfile.TemporaryDirectory(prefix="robotd-export-") as tmp:  # evaluated exactly as written
        staged = Path(tmp) / "policy"
        save_checkpoint(staged, net, manifest)
        results = evaluate_designs(names, CheckpointPolicy(staged), settings, workers, progress)
        alone = (evaluate_designs(names, CheckpointPolicy(staged, heading_hold=0.0), settings, workers, progress)
                 if heading_hold > 0 else None)
    manifest["evaluation"] = {
        **eval_report.to_json(results), "designs_spec": designs, "windows": settings.windows,
        "world": settings.world().describe(),
        "command": f"robotd eval --policy {out} --designs {designs}",
    }
    manifest.pop("evaluation_policy_alone", None)
    if alone is not None:
        manifest["evaluation_policy_alone"] = {
            "means": eval_report.set_means(alone), "min_transfer": eval_report.to_json(alone).get("min_transfer"),
            "command": f"robotd eval --policy {out} --designs {designs} --heading-hold 0",
        }
    manifest["exported_from"] = str(src)
    save_checkpoint(out, net, manifest)
    if report is not None:
        eval_report.write_all(results, report)
    return eval_report.set_means(results)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, required=True, help="policy checkpoint to export")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint directory to write (replaced)")
    ap.add_argument("--mirror-average", action=argparse.BooleanOptionalAction, default=False,
                    help="set inference.mirror_average (default: off)")
    ap.add_argument("--mirror-average-asymmetric", action="store_true",
                    help="set inference.mirror_average = \"asymmetric\": mirror-average only on designs that are not "
                         "their own mirror image (on one that is it keeps gaits that alternate sides from starting)")
    ap.add_argument("--heading-hold", type=float, default=0.0, metavar="K",
                    help="set inference.heading_hold, the heading-hold gain [1/s] (default 0: off)")
    ap.add_argument("--heading-turn-cap", type=float, default=None, metavar="RAD_S",
                    help="set inference.heading_turn_cap: the heading hold never asks for a turn faster than "
                         "max(|goal yaw rate|, this) (default: no cap below the goal limit)")
    ap.add_argument("--heading-turn-cap-min-legs", type=int, default=0, metavar="N",
                    help="set inference.heading_turn_cap_min_legs: the turn cap applies on designs with N or more "
                         "legs only (default 0: on every design)")
    ap.add_argument("--designs", default="all", help="designs to evaluate (default all)")
    ap.add_argument("--workers", type=int, default=0, help="evaluation processes (default: all cores)")
    ap.add_argument("--report", type=Path, default=None, help="also write eval.csv/.md/.png here")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.mirror_average_asymmetric and args.mirror_average:
        ap.error("give --mirror-average or --mirror-average-asymmetric, not both")
    mirror = ASYMMETRIC if args.mirror_average_asymmetric else args.mirror_average
    configure_torch(1)
    means = export(args.policy, args.out, mirror, args.designs, args.workers, args.report,
                   not args.quiet, args.heading_hold, args.heading_turn_cap, args.heading_turn_cap_min_legs)
    print(json.dumps({"out": str(args.out), "mirror_average": mirror,
                      "heading_hold": args.heading_hold, "heading_turn_cap": args.heading_turn_cap,
                      "heading_turn_cap_min_legs": args.heading_turn_cap_min_legs, **means}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
