"""``robotd collect``: random rollouts of designs in PyBullet, one .npz per design."""

from __future__ import annotations

import argparse
import time

HELP = "collect random-action rollouts in simulation (one <design>.npz per design)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--designs", default="train",
        help="train (12), transfer (132), all (144) or comma-separated 6-letter names (default: train)",
    )
    p.add_argument("--rollouts-per-joint", type=int, default=300, help="rollouts per actuated joint (default 300)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    p.add_argument("--seed", type=int, default=0, help="base seed; every rollout has its own derived seed")
    p.add_argument("--steps", type=int, default=100, help="control steps per rollout (default 100)")
    p.add_argument("--knot-every", default="10",
                   help="spline knot spacing in steps, or a comma list cycled over rollouts, e.g. 10,10,3 (default 10)")
    p.add_argument("--actions", choices=("spline", "periodic", "gait"), default="spline",
                   help="random action family: the paper's smooth splines (default), per-joint sines of one "
                        "frequency per rollout, or random scripted gaits on the legs (designs with legs only; "
                        "see sim_backend/rollouts.py)")
    p.add_argument("--no-start-noise", action="store_true", help="start every rollout from the nominal pose")
    p.add_argument("--contact-stiffness", type=float, default=0.0, metavar="N_PER_M",
                   help="soft ground contacts of this stiffness (a training config's [sim] contact_stiffness; "
                        "default 0: PyBullet's rigid ones); recorded in each file's meta.sim")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--out", required=True, help="output directory")


def run(args: argparse.Namespace) -> int:
    from modules_hw.design import DesignError, design_set
    from robotd.errors import ConfigError
    from sim_backend.rollouts import collect, load_rollouts

    try:
        names = design_set(args.designs)
    except DesignError as exc:
        raise ConfigError(f"--designs {args.designs!r}: {exc}") from exc
    if args.rollouts_per_joint < 1 or args.steps < 1 or (args.workers is not None and args.workers < 1):
        raise ConfigError("--rollouts-per-joint, --steps and --workers must be at least 1")
    try:
        knots = tuple(int(k) for k in str(args.knot_every).split(","))
    except ValueError:
        raise ConfigError(f"--knot-every {args.knot_every!r}: expected step counts like 10 or 10,10,3") from None
    if min(knots) < 1:
        raise ConfigError(f"--knot-every {args.knot_every!r}: spacings must be at least 1 step")
    from sim_backend.env import SimConfig, SimError

    try:
        sim = SimConfig().with_contacts(args.contact_stiffness)
    except SimError as exc:
        raise ConfigError(f"--contact-stiffness: {exc}") from exc
    if args.actions == "gait":
        from modules_hw.design import Design
        from sim_backend.gaits import has_legs

        legless = [n for n in names if not has_legs(Design.from_name(n))]
        if len(legless) == len(names):
            raise ConfigError(f"--actions gait needs designs with legs, and none of {', '.join(legless)} has any")
        if legless:
            print(f"--actions gait: skipping {len(legless)} designs without legs: {', '.join(legless)}")
        names = [n for n in names if n not in legless]
    start = time.monotonic()
    files = collect(
        names, args.rollouts_per_joint, args.out, workers=args.workers, seed=args.seed, T=args.steps,
        show_progress=not args.quiet, start_noise=not args.no_start_noise,
        knot_every=knots, actions=args.actions, sim=sim,
    )
    elapsed = time.monotonic() - start
    total = 0
    for path in files:
        data = load_rollouts(path)
        total += len(data)
        upright = float(data.valid.mean())
        print(f"{path}  {len(data)} rollouts x {data.actions.shape[1]} steps  upright steps {upright:.1%}")
    print(f"collected {total} rollouts of {len(files)} designs in {elapsed:.1f} s -> {args.out}")
    return 0
