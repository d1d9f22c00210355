"""Checkpoints: a directory with ``weights.pt`` and ``manifest.json``.

``weights.pt`` is a plain state_dict read with ``torch.load(...,
weights_only=True)``: loading never executes code from the file.
``manifest.json`` says what the weights are (see :func:`make_manifest`):
format version, kind (``model`` or ``policy``), architecture, the module
catalog it was trained on (``Catalog.to_json()``), per-type input/output
widths, the GNN config, dt, goal limits, normalisation, training designs,
evaluation results, the git commit and the creation time. A checkpoint may
carry more files (e.g. ``trainer.pt``, the state to resume training).

Saving is atomic: everything is written to a temporary sibling directory
that is then renamed into place.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from modules_hw.catalog import DEFAULT_CATALOG, Catalog
from modules_hw.design import Design
from modules_hw.errors import RobotdError
from policy import layouts
from policy.gnn import GNNConfig

__all__ = [
    "FORMAT_VERSION",
    "KINDS",
    "CheckpointError",
    "make_manifest",
    "save_checkpoint",
    "load_checkpoint",
    "read_manifest",
    "check_design",
    "fresh_policy_checkpoint",
    "catalog_for",
]

FORMAT_VERSION = 1
KINDS = ("model", "policy")
WEIGHTS = "weights.pt"
MANIFEST = "manifest.json"
DEFAULT_GOAL_LIMITS = {"max_speed": 0.314, "max_yaw_rate": 1.1}


class CheckpointError(RobotdError, ValueError):
    """A checkpoint that is missing, corrupt, of the wrong kind or does not fit the design."""


def git_commit() -> str:
    """The commit of the source tree, or ``unknown``."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def make_manifest(kind: str, arch: str, catalog: Catalog, config: GNNConfig, *,
                  in_dims: Mapping[str, int] | None = None, out_dims: Mapping[str, int] | None = None,
                  dt: float = 1.0 / 12.0, goal_limits: Mapping[str, float] | None = None,
                  normalisation: Mapping[str, Any] | None = None, designs: Sequence[str] = (),
                  evaluation: Mapping[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    """A manifest; widths default to the layouts of ``kind`` (policy or model)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    ind = in_dims or (layouts.policy_in_dims(catalog) if kind == "policy" else layouts.model_in_dims(catalog))
    outd = out_dims or (layouts.policy_out_dims(catalog) if kind == "policy" else layouts.model_out_dims(catalog))
    return {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "arch": arch,
        "catalog": catalog.to_json(),
        "in_dims": dict(ind),
        "out_dims": dict(outd),
        "config": config.to_json(),
        "dt": dt,
        "goal_limits": dict(goal_limits or DEFAULT_GOAL_LIMITS),
        "normalisation": dict(normalisation or {}),
        "designs": list(designs),
        "evaluation": dict(evaluation or {}),
        "git_commit": git_commit(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **extra,
    }


def save_checkpoint(path: str | Path, module: nn.Module, manifest: Mapping[str, Any],
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write weights, manifest and optional extra torch files (name -> object) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        torch.save(module.state_dict(), tmp / WEIGHTS)
        for name, obj in (extra or {}).items():
            torch.save(obj, tmp / name)
        (tmp / MANIFEST).write_text(json.dumps(dict(manifest), indent=2, sort_keys=True) + "\n")
        old = None
        if path.exists():
            old = path.parent / f".{path.name}.old-{os.getpid()}"
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_manifest(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """The checked manifest of the checkpoint at ``path``."""
    path = Path(path)
    file = path / MANIFEST
    if not file.is_file():
        raise CheckpointError(f"{path} is not a checkpoint: {MANIFEST} is missing (a checkpoint is a directory "
                              f"with {WEIGHTS} and {MANIFEST})")
    try:
        manifest = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{file} is not valid JSON ({exc}); the checkpoint is corrupt: re-save it") from exc
    if not isinstance(manifest, dict):
        raise CheckpointError(f"{file} must hold a JSON object")
    missing = [k for k in ("format_version", "kind", "arch", "catalog", "in_dims", "out_dims", "config")
               if k not in manifest]
    if missing:
        raise CheckpointError(f"{file} lacks {', '.join(missing)}; the checkpoint is incomplete")
    if manifest["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {manifest['format_version']!r}; this code reads "
                              f"version {FORMAT_VERSION}")
    if kind is not None and manifest["kind"] != kind:
        raise CheckpointError(f"{path} holds a {manifest['kind']} checkpoint, but a {kind} checkpoint is needed")
    return manifest


def catalog_for(manifest: Mapping[str, Any], catalog: Catalog = DEFAULT_CATALOG) -> Catalog:
    """The running catalog restricted to the checkpoint's module types (layouts must agree)."""
    stored = manifest["catalog"]
    here_all = catalog.to_json()
    types = []
    for mt in catalog.types:
        if mt.name not in stored:
            continue
        here = here_all[mt.name]
        if here != stored[mt.name]:
            raise CheckpointError(f"module type {mt.name!r} differs between the checkpoint and this catalog "
                                  f"(stored {stored[mt.name]}, here {here}); retrain for this catalog")
        types.append(mt)
    unknown = sorted(set(stored) - {t.name for t in types})
    if unknown:
        raise CheckpointError(f"the checkpoint has module types {', '.join(unknown)} that this catalog lacks")
    try:
        return Catalog(tuple(types), catalog.ground_friction)
    except ValueError as exc:
        raise CheckpointError(f"the checkpoint's module types do not form a catalog: {exc}") from exc


def build_module(manifest: Mapping[str, Any], catalog: Catalog) -> nn.Module:
    """An untrained module of the checkpoint's kind, architecture and sizes."""
    from policy.model import DynamicsModel
    from policy.train_model import ARCHS, build_core

    if manifest["arch"] not in ARCHS:
        raise CheckpointError(f"unknown architecture {manifest['arch']!r}; this code knows {', '.join(ARCHS)}")
    try:
        config = GNNConfig.from_json(manifest["config"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"bad GNN config in the manifest: {exc}") from exc
    core = build_core(manifest["arch"], catalog, manifest.get("designs", []), config,
                      manifest["in_dims"], manifest["out_dims"])
    if manifest["kind"] == "model":
        return DynamicsModel(catalog, core, normalise=bool(manifest.get("normalisation", {}).get("enabled", True)))
    return core


def load_checkpoint(path: str | Path, kind: str | None = None, catalog: Catalog = DEFAULT_CATALOG
                    ) -> tuple[nn.Module, dict[str, Any]]:
    """(module in eval mode, manifest); CheckpointError for anything missing, corrupt or mismatched."""
    path = Path(path)
    manifest = read_manifest(path, kind)
    module = build_module(manifest, catalog_for(manifest, catalog))
    if not (path / WEIGHTS).is_file():
        raise CheckpointError(f"{path}: {WEIGHTS} is missing; the checkpoint is incomplete")
    try:
        state = torch.load(path / WEIGHTS, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        why = str(exc).strip().split("\n")[0].split(". ")[0][:200]
        raise CheckpointError(f"{path / WEIGHTS} cannot be read ({type(exc).__name__}: {why}); the checkpoint "
                              "is corrupt or not a plain state_dict: re-save or retrain it") from exc
    try:
        module.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, AttributeError) as exc:
        first = str(exc).strip().splitlines()
        raise CheckpointError(f"{path}: the weights do not fit the manifest's architecture "
                              f"({' '.join(first[:3])[:500]})") from exc
    return module.eval(), manifest


def check_design(manifest: Mapping[str, Any], design: Design) -> None:
    """Refuse a design with a module type that the checkpoint has no networks for."""
    known = set(manifest["catalog"])
    for m in design.modules:
        if m.type not in known:
            raise CheckpointError(
                f"the checkpoint has no networks for module type {m.type!r} (module {m.uid!r} of "
                f"{design.label()}); it knows {', '.join(sorted(known))}: train a checkpoint that includes it")
    designs = manifest.get("designs", [])
    if manifest.get("arch") == "trunk-mlp" and design.label() not in designs:
        raise CheckpointError(f"a shared-trunk MLP cannot run {design.label()}: it has layers only for "
                              f"{', '.join(designs)}")


def fresh_policy_checkpoint(path: str | Path, catalog: Catalog = DEFAULT_CATALOG,
                            config: GNNConfig | None = None, seed: int = 0) -> Path:
    """Write an untrained GNN policy (He-initialised) as a checkpoint."""
    from policy.gnn import ModularGNN
    from policy.policy_net import init_weights

    config = config or GNNConfig.policy()
    torch.manual_seed(seed)
    net = ModularGNN(catalog, layouts.policy_in_dims(catalog), layouts.policy_out_dims(catalog), config)
    init_weights(net)
    manifest = make_manifest("policy", "gnn", catalog, config, designs=[], trained=False,
                             note="freshly initialised, UNTRAINED policy")
    return save_checkpoint(path, net, manifest)
