"""Paired comparison of evaluations: how far a candidate is ahead of a base, design by design.

    python -m policy.compare shipped=base.json candidate=cand.json [more=other.json ...] [--bar 0.001] [--by-legs]

Each file is the output of ``robotd eval --designs ... --json`` (or an ``eval.csv`` it wrote); a file
that holds several policies (``robotd eval --also``) is read as ``FILE#LABEL``. The first is the
base. Every candidate must have run the same goals (names and, where the files say, velocities) on the
same designs as the base, or it is refused by name: a paired figure over different goals means nothing.

For each candidate it prints, over all designs, the training and the transfer designs: both means,
the paired difference (candidate - base, mean over designs) with its standard error, and on how many
designs the candidate is higher and lower; then the hexapod, the car and the flipped runs. With
``--by-legs`` the difference per number of legs on the design; with ``--bar B`` whether the
difference over all designs reaches B (the form of every rule in ``docs/selection_log.md``).
``--json`` prints the same figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modules_hw.design import Design, training_designs
from policy.eval_report import from_csv
from policy.evaluate import DesignResult

__all__ = ["Evaluation", "PairedFigure", "load_evaluation", "paired", "by_legs", "compare", "to_text", "main"]

VELOCITY_TOLERANCE = 1e-5
"""Goal velocities that differ by more than this are different goals (``robotd eval`` writes 6 decimals)."""


@dataclass(frozen=True)
class Evaluation:
    """One policy's saved evaluation: per design, the mean metric and the flipped runs."""

    label: str
    means: dict[str, float]
    flipped: dict[str, int]
    goals: tuple[str, ...]
    goal_velocities: tuple[tuple[float, ...], ...] | None = None
    """The goals' velocities where the file gives them (``robotd eval --json``; not an ``eval.csv``)."""

    @classmethod
    def from_results(cls, label: str, results: Sequence[DesignResult],
                     goal_velocities: Sequence[Sequence[float]] | None = None) -> Evaluation:
        goals = {r.goals for r in results}
        if len(goals) != 1:
            raise ValueError(f"{label}: results of {len(goals)} different goal sets")
        velocities = None if goal_velocities is None else tuple(tuple(float(v) for v in g) for g in goal_velocities)
        return cls(label, {r.design: r.mean for r in results}, {r.design: r.flipped for r in results},
                   goals.pop(), velocities)


def _from_json(label: str, doc: Any, source: str) -> Evaluation:
    if not isinstance(doc, dict) or not isinstance(doc.get("designs"), dict) or not isinstance(doc.get("goals"), list):
        raise ValueError(f"{source}: not the output of robotd eval --json (no 'designs' and 'goals')")
    means, flipped = {}, {}
    for name, entry in doc["designs"].items():
        mean = entry.get("mean") if isinstance(entry, dict) else None
        if not isinstance(mean, (int, float)) or not math.isfinite(mean):
            raise ValueError(f"{source}: design {name!r} has no finite 'mean'")
        means[name], flipped[name] = float(mean), int(entry.get("flipped", 0))
    if not means:
        raise ValueError(f"{source}: no designs")
    velocities = doc.get("goal_velocities")
    if velocities is not None:
        if len(velocities) != len(doc["goals"]):
            raise ValueError(f"{source}: {len(velocities)} goal velocities for {len(doc['goals'])} goals")
        velocities = tuple(tuple(float(v) for v in g) for g in velocities)
    return Evaluation(label, means, flipped, tuple(doc["goals"]), velocities)


def load_evaluation(spec: str) -> Evaluation:
    """``[LABEL=]FILE[#KEY]``: a ``robotd eval --json`` output (``#KEY`` picks one policy of a file that
    holds several) or an ``eval.csv``; the label defaults to the file's name."""
    label, sep, rest = spec.partition("=")
    if not sep:
        label, rest = "", spec
    file, _, key = rest.partition("#")
    path = Path(file)
    label = label or (f"{path.stem}#{key}" if key else path.stem)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    text = path.read_text()
    if path.suffix == ".csv":
        if key:
            raise ValueError(f"{spec}: an eval.csv holds one policy; leave out #{key}")
        return Evaluation.from_results(label, from_csv(text, str(path)))
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from None
    several = (isinstance(doc, dict) and "designs" not in doc and bool(doc)
               and all(isinstance(v, dict) and "designs" in v for v in doc.values()))
    if several:  # robotd eval --also: one entry per policy
        if not key:
            raise ValueError(f"{path} holds the policies {', '.join(doc)}: name one as {file}#LABEL")
        if key not in doc:
            raise ValueError(f"{path}: no policy {key!r} (it holds {', '.join(doc)})")
        doc = doc[key]
    elif key:
        raise ValueError(f"{path} holds one policy; leave out #{key}")
    return _from_json(label, doc, str(path))


def check_comparable(base: Evaluation, other: Evaluation) -> None:
    """Refuse, by name, a pair that did not run the same goals on the same designs."""
    if base.goals != other.goals:
        raise ValueError(f"{other.label} ran the goals {', '.join(other.goals)}, {base.label} "
                         f"{', '.join(base.goals)}: not the same goal set")
    if base.goal_velocities is not None and other.goal_velocities is not None:
        gap = float(np.max(np.abs(np.subtract(base.goal_velocities, other.goal_velocities))))
        if gap > VELOCITY_TOLERANCE:
            raise ValueError(f"{other.label} and {base.label} share goal names but not their velocities "
                             f"(differ by up to {gap:.3g}): other --goal-seed or --goal-scale")
    missing, extra = sorted(set(base.means) - set(other.means)), sorted(set(other.means) - set(base.means))
    if missing or extra:
        why = [f"lacks {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}" if missing else "",
               f"has {', '.join(extra[:6])}{' ...' if len(extra) > 6 else ''} besides" if extra else ""]
        raise ValueError(f"{other.label} {' and '.join(w for w in why if w)} the designs of {base.label}")


@dataclass(frozen=True)
class PairedFigure:
    """Candidate against base over one set of designs."""

    designs: int
    base: float
    candidate: float
    diff: float
    """Mean over the designs of candidate - base."""
    stderr: float
    """Its standard error (the designs' differences' sample std / sqrt(n); 0 for one design)."""
    higher: int
    lower: int

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def paired(base: Evaluation, cand: Evaluation, names: Sequence[str]) -> PairedFigure:
    """:class:`PairedFigure` of ``cand`` against ``base`` over ``names``."""
    a = np.array([base.means[n] for n in names])
    b = np.array([cand.means[n] for n in names])
    d = b - a
    se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else 0.0
    return PairedFigure(len(d), float(a.mean()), float(b.mean()), float(d.mean()), se,
                        int((d > 0).sum()), int((d < 0).sum()))


def by_legs(base: Evaluation, cand: Evaluation) -> dict[int, PairedFigure]:
    """:func:`paired` per number of ``leg`` modules on the design."""
    groups: dict[int, list[str]] = {}
    for name in base.means:
        groups.setdefault(Design.from_name(name).count("leg"), []).append(name)
    return {k: paired(base, cand, groups[k]) for k in sorted(groups)}


def compare(base: Evaluation, cand: Evaluation, bar: float | None = None, legs: bool = False) -> dict[str, Any]:
    """Every figure of ``cand`` against ``base`` (see the module's docstring)."""
    check_comparable(base, cand)
    train = set(training_designs())
    names = sorted(base.means)
    sets = {"all": names, "train": [n for n in names if n in train], "transfer": [n for n in names if n not in train]}
    out: dict[str, Any] = {"base": base.label, "candidate": cand.label,
                           "sets": {k: paired(base, cand, v).as_dict() for k, v in sets.items() if v},
                           "designs": {n: {"base": base.means[n], "candidate": cand.means[n]}
                                       for n in ("llllll", "wnwwnw") if n in base.means},
                           "flipped": {"base": sum(base.flipped.values()), "candidate": sum(cand.flipped.values())}}
    if legs:
        out["by_legs"] = {k: v.as_dict() for k, v in by_legs(base, cand).items()}
    if bar is not None:
        out["bar"] = bar
        out["clears_bar"] = bool(out["sets"]["all"]["diff"] >= bar)
    return out


def to_text(result: dict[str, Any]) -> str:
    """The figures of :func:`compare` as a markdown table and a few lines."""
    base, cand = result["base"], result["candidate"]
    lines = [f"{cand} against {base}", "",
             f"| designs | n | {base} | {cand} | difference (paired) | higher | lower |",
             "| --- | ---: | ---: | ---: | ---: | ---: | ---: |"]

    def row(name: str, f: dict[str, Any]) -> str:
        return (f"| {name} | {f['designs']} | {f['base']:.4f} | {f['candidate']:.4f} | "
                f"{f['diff']:+.4f} ± {f['stderr']:.4f} | {f['higher']} | {f['lower']} |")

    lines += [row(k, f) for k, f in result["sets"].items()]
    lines += [row(f"{k} leg{'' if int(k) == 1 else 's'}", f) for k, f in result.get("by_legs", {}).items()]
    lines.append("")
    for name, v in result["designs"].items():
        lines.append(f"{name}: {v['base']:.3f} -> {v['candidate']:.3f}")
    lines.append(f"flipped runs: {result['flipped']['base']} -> {result['flipped']['candidate']}")
    if "bar" in result:
        d = result["sets"]["all"]["diff"]
        verdict = "reaches" if result["clears_bar"] else "does not reach"
        lines.append(f"all designs: {d:+.4f} {verdict} the bar of {result['bar']:+.4f}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy.compare", description=__doc__.splitlines()[0])
    p.add_argument("evals", nargs="+", metavar="[LABEL=]FILE[#KEY]",
                   help="the base, then each candidate: robotd eval --json outputs or eval.csv files")
    p.add_argument("--bar", type=float, default=None, help="say whether each candidate's paired difference over "
                                                           "all designs reaches this")
    p.add_argument("--by-legs", action="store_true", help="the difference per number of legs too")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    args = p.parse_args(argv)
    if len(args.evals) < 2:
        p.error("give a base and at least one candidate")
    if args.bar is not None and not math.isfinite(args.bar):
        p.error(f"--bar must be finite, got {args.bar}")
    try:
        base, *cands = [load_evaluation(s) for s in args.evals]
        results = [compare(base, c, args.bar, args.by_legs) for c in cands]
    except ValueError as e:
        p.error(str(e))
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results, indent=1))
    else:
        print("\n".join(to_text(r) for r in results), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
