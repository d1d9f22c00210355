"""``robotd eval``: the velocity-matching metric of a policy checkpoint, per design, in PyBullet.

::

    robotd eval --policy robotd/assets/policy --designs train
    robotd eval --policy runs/cpu/policy --designs all --workers 2 --out runs/cpu/eval --json
    robotd eval --policy runs/cpu/policy --designs train --also hc-mlp=runs/cpu/hc_mlp/policy
    robotd eval --policy robotd/assets/policy --designs train --no-mirror-average
    robotd eval --policy robotd/assets/policy --designs train --contact-stiffness 30000
    robotd eval --policy runs/a/policy --designs train --goals validation --goal-count 24 --json
    robotd eval --policy robotd/assets/policy --designs all --gain-jitter 0.25 --seed 0
    robotd eval --policy robotd/assets/policy --designs transfer --heading-hold 0
    robotd eval --policy robotd/assets/policy --designs all --heading-turn-cap-min-legs 0

Each design runs the six test goals (+x, +y, +yaw, -x, -y, -yaw at 75% of
the checkpoint's goal limits) from rest, ``--windows`` 10-step windows each
(``--start-noise``: from perturbed rest poses, drawn from ``--seed``;
``--gain-jitter G``: on actuators each driven at a gain within 1 +- G of
its command, drawn from ``--seed``, as a robot with mismatched motors);
writes ``eval.csv``, ``eval.md`` and a box plot ``eval.png`` of the training
vs transfer designs to ``--out``, prints the markdown table (or, with
``--json``, the per-design values and set means). ``--mirror-average`` /
``--no-mirror-average`` override the checkpoint's inference setting, as
``--heading-hold K`` does its heading hold (``policy.heading``: the goal's
yaw rate corrected by the integrated gyro error; the shipped policy runs
with one, ``--heading-hold 0`` scores the policy alone, as the paper does),
and ``--heading-turn-cap C`` / ``--no-heading-turn-cap`` /
``--heading-turn-cap-min-legs N`` its turn cap and the designs it holds on.
The runs simulate the world the policy was trained in (its manifest's
``train_config.sim``: soft contacts of 30000 N/m for the shipped policy);
``--contact-stiffness N`` evaluates with soft ground contacts of N N/m
instead (0: rigid): how much does the policy depend on the contact model?
The world used is printed to stderr.

``--goals validation`` runs held-out goals instead of the test goals
(``policy.goals.validation_goal_velocities``: ``--goal-count`` seeded random
points, from ``--goal-seed``, of the sphere whose poles are the six test
goals): a figure to choose among policies by, so that the test goals'
figures stay free of the choice. ``--goals axis`` runs the test goals'
six directions at another fraction of the limits (``--goal-scale``,
default 0.5): straight runs and pure turns, which oblique validation goals
hardly hold.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim_backend.env import SimConfig

HELP = "evaluate a policy checkpoint with the velocity-matching metric on designs in PyBullet"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, type=Path, help="policy checkpoint directory (weights.pt + manifest.json)")
    p.add_argument("--designs", default="train", help="train, transfer, all or comma-separated names (default train)")
    p.add_argument("--workers", type=int, default=0, help="worker processes (default: all cores)")
    p.add_argument("--windows", type=int, default=4, help="10-step metric windows per test goal (default 4)")
    p.add_argument("--out", type=Path, default=Path("eval-results"), help="directory for eval.csv/.md/.png")
    p.add_argument("--also", action="append", default=[], metavar="LABEL=CKPT",
                   help="another policy evaluated on the same designs, drawn beside it in the box plot")
    p.add_argument("--start-noise", action="store_true",
                   help="start each run from a perturbed rest pose (joint angles +-pi/8, velocities +-10%% of "
                        "vmax) instead of the same settled one; --seed picks the draw")
    p.add_argument("--gain-jitter", type=float, default=0.0, metavar="G",
                   help="run each goal on actuators that drive every joint at a gain drawn from [1 - G, 1 + G] "
                        "times its command (one side may push harder than the other); --seed picks the draw "
                        "(default 0: the nominal robot)")
    p.add_argument("--seed", type=int, default=None,
                   help="with --start-noise or --gain-jitter: seed of the first test goal's draw (default 0)")
    from policy.goals import AXIS_SCALE, GOAL_SETS, VALIDATION_GOALS

    p.add_argument("--goals", choices=GOAL_SETS, default="test",
                   help="the paper's six test goals (default), held-out validation goals on the same scale "
                        "for choosing among policies, or axis: the test goals' directions at --goal-scale")
    p.add_argument("--goal-count", type=int, default=None,
                   help=f"with --goals validation: how many goals (default {VALIDATION_GOALS})")
    p.add_argument("--goal-seed", type=int, default=None,
                   help="with --goals validation: the seed the goals are drawn from (default 0)")
    p.add_argument("--goal-scale", type=float, default=None,
                   help=f"with --goals axis: the fraction of the goal limits the six axis goals run at "
                        f"(default {AXIS_SCALE}; not the test goals' 0.75)")
    p.add_argument("--mirror-average", action=argparse.BooleanOptionalAction, default=None,
                   help="average each action with the mirror image of the action for the mirrored situation "
                        "(policy.runtime.PolicyRunner.act); default: the checkpoint's inference.mirror_average")
    p.add_argument("--mirror-average-asymmetric", action="store_true",
                   help="mirror-average only on designs that are not their own mirror image")
    p.add_argument("--heading-hold", type=float, default=None, metavar="K",
                   help="heading-hold gain [1/s] around the policy (policy.heading: the goal's yaw rate corrected "
                        "by the integrated gyro error); 0: the policy alone; default: the checkpoint's "
                        "inference.heading_hold")
    cap = p.add_mutually_exclusive_group()
    cap.add_argument("--heading-turn-cap", type=float, default=None, metavar="RAD_S",
                     help="the heading hold never asks for a turn faster than max(|goal yaw rate|, this) [rad/s]; "
                          "default: the checkpoint's inference.heading_turn_cap")
    cap.add_argument("--no-heading-turn-cap", action="store_true",
                     help="the heading hold without a turn cap, whatever the checkpoint says")
    p.add_argument("--heading-turn-cap-min-legs", type=int, default=None, metavar="N",
                   help="the turn cap holds on designs with N or more legs only (0: every design); default: the "
                        "checkpoint's inference.heading_turn_cap_min_legs")
    p.add_argument("--contact-stiffness", type=float, default=None, metavar="N_PER_M",
                   help="evaluate with soft ground contacts of this stiffness (sim_backend SimConfig."
                        "contact_stiffness; 0: PyBullet's rigid ones) instead of the world the policy was "
                        "trained in (its manifest's train_config.sim)")
    p.add_argument("--json", action="store_true", help="print per-design values and set means as JSON (python -m "
                                                       "policy.compare pairs two such files design by design)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _designs(spec: str) -> list[str]:
    from modules_hw.design import DesignError, design_set
    from robotd.errors import ConfigError

    try:
        return design_set(spec)
    except DesignError as exc:
        raise ConfigError(f"--designs {spec!r}: {exc}") from exc


def _others(items: list[str]) -> dict[str, Path]:
    from robotd.errors import ConfigError

    out = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise ConfigError(f"--also {item!r}: give LABEL=CHECKPOINT, e.g. hc-mlp=runs/cpu/hc_mlp/policy")
        out[label] = Path(path)
    return out


def _world(manifest: dict[str, Any], stiffness: float | None) -> SimConfig:
    """The simulated world: ``--contact-stiffness`` when given (0: rigid), else the policy's training world."""
    from policy.mbrl_config import TrainConfigError, sim_of_manifest
    from robotd.errors import ConfigError
    from sim_backend.env import SimConfig, SimError

    if stiffness is None:
        try:
            return sim_of_manifest(manifest)
        except TrainConfigError as exc:
            raise ConfigError(f"--policy: {exc}") from exc
    try:
        return SimConfig().with_contacts(stiffness)
    except SimError as exc:
        raise ConfigError(f"--contact-stiffness: {exc}") from exc


def _inference_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The turn-cap options as inference settings over the checkpoint's (None removes one)."""
    out: dict[str, Any] = {}
    if args.no_heading_turn_cap:
        out["heading_turn_cap"] = out["heading_turn_cap_min_legs"] = None
    elif args.heading_turn_cap is not None:
        out["heading_turn_cap"] = args.heading_turn_cap
    if args.heading_turn_cap_min_legs is not None:
        out["heading_turn_cap_min_legs"] = args.heading_turn_cap_min_legs or None
    return out


def run(args: argparse.Namespace) -> int:
    from policy import eval_report
    from policy.checkpoint import CheckpointError, read_manifest
    from policy.evaluate import EvalSettings, default_workers, evaluate_designs
    from policy.goals import AXIS_SCALE, VALIDATION_GOALS
    from policy.heading import is_rate
    from policy.mbrl import CheckpointPolicy
    from policy.runtime import PolicyRunner
    from robotd.errors import ConfigError

    if args.windows < 1:
        raise ConfigError("--windows must be at least 1")
    if not 0.0 <= args.gain_jitter < 1.0:
        raise ConfigError(f"--gain-jitter must lie in [0, 1), got {args.gain_jitter}")
    if args.seed is not None and not args.start_noise and not args.gain_jitter:
        raise ConfigError("--seed changes nothing without --start-noise or --gain-jitter: every test run starts "
                          "from the same settled rest pose on the same robot and the simulation is deterministic")
    if args.heading_hold is not None and not is_rate(args.heading_hold):
        raise ConfigError(f"--heading-hold must be a gain >= 0 [1/s] (0: off), got {args.heading_hold}")
    if args.heading_turn_cap is not None and not is_rate(args.heading_turn_cap):
        raise ConfigError(f"--heading-turn-cap must be a yaw rate >= 0 [rad/s], got {args.heading_turn_cap}")
    if args.heading_turn_cap_min_legs is not None and args.heading_turn_cap_min_legs < 0:
        raise ConfigError(f"--heading-turn-cap-min-legs must be >= 0, got {args.heading_turn_cap_min_legs}")
    if args.no_heading_turn_cap and args.heading_turn_cap_min_legs:
        raise ConfigError("--heading-turn-cap-min-legs limits a turn cap: not with --no-heading-turn-cap")
    inference = _inference_overrides(args)
    if args.goals != "validation" and (args.goal_count is not None or args.goal_seed is not None):
        raise ConfigError("--goal-count and --goal-seed choose validation goals: give them with --goals validation")
    if args.mirror_average_asymmetric and args.mirror_average is not None:
        raise ConfigError("give --mirror-average, --no-mirror-average or --mirror-average-asymmetric, one of them")
    mirror = "asymmetric" if args.mirror_average_asymmetric else args.mirror_average
    if args.goal_scale is not None and args.goals != "axis":
        raise ConfigError("--goal-scale sets the axis goals' speed: give it with --goals axis")
    scale = AXIS_SCALE if args.goal_scale is None else args.goal_scale
    if args.goals == "axis" and not (0.0 < scale <= 1.0 and scale != 0.75):
        raise ConfigError(f"--goal-scale must lie in (0, 1] and not be the test goals' 0.75, got {scale}")
    if args.goal_count is not None and args.goal_count < 1:
        raise ConfigError(f"--goal-count must be at least 1, got {args.goal_count}")
    names = _designs(args.designs)
    policies = {"policy": args.policy, **_others(args.also)}
    manifests = {label: read_manifest(path, kind="policy")  # a clear error before any simulation starts
                 for label, path in policies.items()}
    for path in policies.values() if inference else ():  # refused before any simulation starts
        try:
            PolicyRunner.from_checkpoint(path, inference=inference)
        except CheckpointError as exc:
            raise ConfigError(f"{path} with the turn-cap options given: {exc}") from exc
    sim = _world(manifests["policy"], args.contact_stiffness)
    print(f"evaluating with {sim.describe()}"
          f"{'' if args.contact_stiffness is not None else ' (the world the policy was trained in)'}",
          file=sys.stderr)
    settings = EvalSettings(windows=args.windows, start_noise=args.start_noise, seed=args.seed or 0, sim=sim,
                            gain_jitter=args.gain_jitter,
                            goals=args.goals, goal_count=args.goal_count or VALIDATION_GOALS,
                            goal_seed=args.goal_seed or 0, goal_scale=scale)
    workers = default_workers(args.workers)
    results = {label: evaluate_designs(names, CheckpointPolicy(path, mirror, args.heading_hold, inference), settings, workers,
                                       not args.quiet)
               for label, path in policies.items()}
    main = results["policy"]
    paths = eval_report.write_all(main, args.out)
    if len(results) > 1:
        eval_report.box_plot(results, paths["png"])
    for label, res in results.items():
        if label != "policy":
            eval_report.write_all(res, args.out / label)
    if args.json:
        velocities = [[round(float(v), 6) for v in goal] for goal in settings.goal_set()[1]]
        out = {label: {**eval_report.to_json(res), "goal_velocities": velocities} for label, res in results.items()}
        json.dump(out["policy"] if len(out) == 1 else out, sys.stdout, indent=1)
        print()
    else:
        print(eval_report.to_markdown(main))
        print(f"wrote {paths['csv']}, {paths['md']}, {paths['png']}")
    return 0
