"""A training run's directory: stage markers, atomic writes, timings, metrics, log.

Layout::

    RUN/config.json          the config the run was started with
    RUN/stages/NAME.json     marker of a finished stage (seconds, summary)
    RUN/timing.csv|.md       seconds per finished stage
    RUN/metrics.csv|.png     per-iteration metrics and their curves
    RUN/train.log            progress log

A stage's outputs are written first (each atomically: temporary file, then
rename), its marker last, so an interrupted run resumes at the first stage
without a marker and never reads a half-written file.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["RunDir", "atomic_write_bytes", "atomic_write_text", "atomic_path", "PLOT_KEYS"]

PLOT_KEYS = ("model_val_error", "model_val_baseline", "mpc_metric", "dagger_student_metric", "bc_val_u_mse",
             "policy_metric_train")
"""The metrics drawn in metrics.png when present (else every numeric column)."""


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` on success."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


class RunDir:
    """The directory of one training run (see the module docstring)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "stages").mkdir(exist_ok=True)

    def sub(self, *parts: str) -> Path:
        p = self.path.joinpath(*parts)
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    # -- stages ---------------------------------------------------------------

    def marker(self, stage: str) -> Path:
        return self.path / "stages" / f"{stage}.json"

    def done(self, stage: str) -> bool:
        return self.marker(stage).exists()

    def summary(self, stage: str) -> dict[str, Any]:
        """The summary a finished stage recorded."""
        return dict(json.loads(self.marker(stage).read_text()).get("summary", {}))

    def run_stage(self, stage: str, fn: Callable[[], Mapping[str, Any]]) -> dict[str, Any]:
        """Run ``fn`` unless ``stage`` is finished; record its time and summary."""
        if self.done(stage):
            self.log(f"stage {stage}: already finished, skipped")
            return self.summary(stage)
        self.log(f"stage {stage}: started")
        t0 = time.perf_counter()
        summary = dict(fn())
        seconds = time.perf_counter() - t0
        record = {"stage": stage, "seconds": seconds, "finished": time.time(), "summary": summary}
        atomic_write_text(self.marker(stage), json.dumps(record, indent=1, default=float))
        self.log(f"stage {stage}: finished in {seconds:.1f} s {json.dumps(summary, default=float)}")
        self.write_timing()
        return summary

    def finished_stages(self) -> list[dict[str, Any]]:
        records = [json.loads(p.read_text()) for p in (self.path / "stages").glob("*.json")]
        return sorted(records, key=lambda r: float(r["finished"]))

    # -- reports --------------------------------------------------------------

    def write_timing(self) -> None:
        """timing.csv and timing.md: seconds and share per finished stage."""
        records = self.finished_stages()
        total = sum(float(r["seconds"]) for r in records) or 1.0
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["stage", "seconds", "share"])
        lines = ["| stage | seconds | share |", "| --- | ---: | ---: |"]
        for r in records:
            s = float(r["seconds"])
            w.writerow([r["stage"], f"{s:.2f}", f"{s / total:.3f}"])
            lines.append(f"| {r['stage']} | {s:.1f} | {100 * s / total:.1f}% |")
        lines.append(f"| total | {total:.1f} | 100% |")
        atomic_write_text(self.path / "timing.csv", buf.getvalue())
        atomic_write_text(self.path / "timing.md", "\n".join(lines) + "\n")

    def append_metrics(self, row: Mapping[str, Any]) -> None:
        """Add or replace the row of ``row['iteration']`` in metrics.csv and redraw metrics.png."""
        path = self.path / "metrics.csv"
        rows = list(csv.DictReader(path.open())) if path.exists() else []
        rows = [r for r in rows if r.get("iteration") != str(row["iteration"])]
        rows.append({k: str(v) for k, v in row.items()})
        rows.sort(key=lambda r: int(r["iteration"]))
        keys = list(dict.fromkeys(k for r in rows for k in r))
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)
        atomic_write_text(path, buf.getvalue())
        self._plot_metrics(rows, keys)

    def _plot_metrics(self, rows: list[dict[str, str]], keys: list[str]) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        numeric = [k for k in keys if k != "iteration" and all(_is_float(r.get(k, "")) for r in rows)]
        series = [k for k in PLOT_KEYS if k in numeric] or numeric
        if not series:
            return
        fig, axes = plt.subplots(1, len(series), figsize=(3.2 * len(series), 3.0), squeeze=False)
        its = [int(r["iteration"]) for r in rows]
        for ax, k in zip(axes[0], series, strict=True):
            ax.plot(its, [float(r[k]) for r in rows], marker="o")
            ax.set_title(k, fontsize=9)
            ax.set_xlabel("iteration")
            ax.grid(alpha=0.3)
        fig.tight_layout()
        with atomic_path(self.path / "metrics.png") as tmp:
            fig.savefig(tmp, format="png", dpi=90)
        plt.close(fig)

    def log(self, message: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}"
        with (self.path / "train.log").open("a") as f:
            f.write(line + "\n")
        print(line, flush=True)


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
