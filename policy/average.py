"""Average the weights of policy checkpoints of one lineage (a "model soup"; not the paper's).

    python -m policy.average --policy runs/search/round2 --policy runs/search/round3 \\
        --policy runs/search/round4 --out runs/search/soup234

Each search round fine-tunes the round before it for a few hundred steps at a
low learning rate, so consecutive rounds lie close together in weight space;
the mean of their weights (Wortsman et al., 2022, "Model soups") can then
score better than each of them on designs none was trained on, as it does for
the shipped policy (docs/policy_report.md). Only checkpoints that can be
averaged are: GNN policies of the same widths, catalog, dt, goal limits and
tensor shapes; anything else is refused by name. ``--weight`` (one per
``--policy``) gives a weighted mean; the weights must sum to 1. The output's
manifest is the first checkpoint's with a ``note`` naming the parts, its
``evaluation`` dropped (``python -m policy.export`` evaluates it again).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path

from policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

__all__ = ["average_checkpoints", "MUST_MATCH"]

MUST_MATCH = ("arch", "config", "catalog", "in_dims", "out_dims", "dt", "goal_limits", "normalisation")
"""Manifest fields that must be the same in every averaged checkpoint."""


def average_checkpoints(paths: Sequence[Path], out: Path, weights: Sequence[float] | None = None) -> Path:
    """Write the weighted mean of the policies at ``paths`` to ``out`` (equal weights by default)."""
    if len(paths) < 2:
        raise ValueError(f"averaging needs two checkpoints or more, got {len(paths)}")
    weights = [1.0 / len(paths)] * len(paths) if weights is None else list(weights)
    if len(weights) != len(paths) or not math.isclose(sum(weights), 1.0, abs_tol=1e-6):
        raise ValueError(f"give one weight per checkpoint, summing to 1; got {weights} for {len(paths)}")
    loaded = [load_checkpoint(p, kind="policy") for p in paths]
    first_net, manifest = loaded[0]
    for path, (_, other) in zip(paths[1:], loaded[1:], strict=True):
        differ = [k for k in MUST_MATCH if other.get(k) != manifest.get(k)]
        if differ:
            raise CheckpointError(f"{path} differs from {paths[0]} in {', '.join(differ)}: only policies of one "
                                  "architecture and layout can be averaged")
    states = [net.state_dict() for net, _ in loaded]
    mean = {}
    for key, value in states[0].items():
        shapes = {tuple(s[key].shape) for s in states}
        if len(shapes) > 1:
            raise CheckpointError(f"tensor {key} has shapes {sorted(shapes)} across the checkpoints")
        mean[key] = (sum(w * s[key] for w, s in zip(weights, states, strict=True))
                     if value.is_floating_point() else value)
    first_net.load_state_dict(mean)
    parts = ", ".join(f"{w:.3g} x {p}" for w, p in zip(weights, paths, strict=True))
    manifest = {k: v for k, v in manifest.items() if k not in ("evaluation", "exported_from", "kept")}
    manifest["note"] = f"weight average of {parts}"
    manifest["averaged"] = [{"policy": str(p), "weight": w} for p, w in zip(paths, weights, strict=True)]
    save_checkpoint(out, first_net, manifest)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", type=Path, action="append", required=True,
                    help="a policy checkpoint (repeat: two or more)")
    ap.add_argument("--weight", type=float, action="append", default=None,
                    help="its weight (one per --policy, summing to 1; default equal)")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint directory to write (replaced)")
    args = ap.parse_args(argv)
    try:
        average_checkpoints(args.policy, args.out, args.weight)
    except (ValueError, CheckpointError) as exc:
        ap.error(str(exc))
    print(json.dumps({"out": str(args.out), "parts": [str(p) for p in args.policy],
                      "weights": args.weight or [1 / len(args.policy)] * len(args.policy)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
