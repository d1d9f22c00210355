"""Is the simulation left/right symmetric? Ground loads at rest and mirror-run errors, rigid vs soft contacts.

Every training design is its own mirror image (port k <-> 7 - k), so if the
physics were symmetric, the mirror image of a run (``policy.mirror``) would be
a run too, and ``[model] mirror`` / ``[bc] mirror`` would add valid data.
PyBullet's rigid contacts break that on designs that stand on four or more
points: the load is statically indeterminate and the solver shares it out
unevenly, and not symmetrically. This bench shows it, per design:

- ``load min / max [N]``: the smallest and largest ground load on a module's
  link after the reset and 12 control steps of zero commands, and, on a
  symmetric design (every training design is one), the largest load
  difference between a link and its mirror twin on the same robot
  (``twin |d|``);
- ``mirror error``: the mean |mirror(body state) - body state of the mirror
  run| over 20 control steps of one constant random action per trial
  (uniform in [-1, 1] per joint; 3 trials), the body's 12 entries (m, rad,
  m/s, rad/s);

first with the default rigid contacts, then with soft contacts
(``SimConfig.contact_stiffness``) for each stiffness given.

Usage: .venv/bin/python bench/mirror_symmetry.py [--designs wwwwww,wnwwnw,llllll,lwwnnl] [--stiffness 30000]
    [--damping 300]
Last line: ``mirror_error_ratio_rigid_vs_soft: value`` (mean over designs of the rigid contacts' mirror
error over the first soft setting's).
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np

from modules_hw.design import Design
from policy.mirror import joint_mirror, state_mirror
from sim_backend.env import ModularEnv, SimConfig


def mirror_port(link: str) -> str:
    """``p3.wheel`` -> ``p4.wheel`` (port k <-> 7 - k); the body's links map to themselves."""
    port, _, rest = link.partition(".")
    if port.startswith("p") and port[1:].isdigit():
        return f"p{7 - int(port[1:])}.{rest}"
    return link


def loads_at_rest(design: Design, config: SimConfig) -> dict[str, float]:
    with ModularEnv(design, config=config) as env:
        env.reset(seed=0)
        for _ in range(12):
            env.step(np.zeros(design.num_joints))
        return env.ground_loads()


def mirror_error(design: Design, config: SimConfig, trials: int = 3, steps: int = 20) -> float:
    states, joints = state_mirror(design), joint_mirror(design)
    errors = []
    for trial in range(trials):
        u = np.random.default_rng(trial).uniform(-1.0, 1.0, design.num_joints)
        with ModularEnv(design, config=config) as env, ModularEnv(design.mirror(), config=config) as twin:
            env.reset(seed=0)
            twin.reset(seed=0)
            for _ in range(steps):
                env.step(u)
                twin.step(joints(u))
                errors.append(float(np.abs(states(env.flat_state())[:12] - twin.flat_state()[:12]).mean()))
    return statistics.fmean(errors)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--designs", default="wwwwww,wnwwnw,llllll,lwwnnl")
    ap.add_argument("--stiffness", default="30000", help="soft-contact stiffnesses [N/m], a comma list")
    ap.add_argument("--damping", type=float, default=300.0, help="soft-contact damping [N s/m]")
    args = ap.parse_args()
    settings = [("rigid", SimConfig())] + [
        (f"soft {float(k):g} N/m", SimConfig(contact_stiffness=float(k), contact_damping=args.damping))
        for k in args.stiffness.split(",")
    ]
    errors: dict[str, list[float]] = {label: [] for label, _ in settings}
    print(f"{'design':8s} {'contacts':18s} {'load min / max [N]':>20s} {'twin |d| [N]':>13s} {'mirror error':>13s}")
    for name in args.designs.split(","):
        design = Design.from_name(name)
        for label, config in settings:
            loads = loads_at_rest(design, config)
            twin = "-"  # only a symmetric design's links have mirror twins on the same robot
            if design.is_symmetric():
                twin = f"{max(abs(v - loads.get(mirror_port(k), 0.0)) for k, v in loads.items()):.1f}"
            err = mirror_error(design, config)
            errors[label].append(err)
            print(f"{name:8s} {label:18s} {min(loads.values()):9.1f} / {max(loads.values()):6.1f} {twin:>13s} "
                  f"{err:13.4f}", flush=True)
    rigid, soft = errors["rigid"], errors[settings[1][0]]
    print(f"mirror_error_ratio_rigid_vs_soft: {statistics.fmean(r / s for r, s in zip(rigid, soft, strict=True)):.2f}")


if __name__ == "__main__":
    main()
