"""Calibration files: one readable JSON file per module uid, written atomically.

The directory is chosen by, in order: an explicit path (config or command
line), the environment variable ``ROBOTD_CALIB_DIR``, then the user's
config directory (``$XDG_CONFIG_HOME/robotd/calib``, by default
``~/.config/robotd/calib``). Nothing is merged from several places.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

from calib.record import CalibrationError, ModuleCalibration

__all__ = ["ENV_VAR", "calibration_dir", "CalibrationStore"]

ENV_VAR = "ROBOTD_CALIB_DIR"
_UID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def calibration_dir(explicit: str | os.PathLike[str] | None = None) -> Path:
    """The calibration directory: explicit, else $ROBOTD_CALIB_DIR, else the user config dir."""
    if explicit:
        return Path(explicit).expanduser()
    env = os.environ.get(ENV_VAR)
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "robotd" / "calib"


class CalibrationStore:
    """Records in one directory, ``<uid>.json`` each."""

    def __init__(self, directory: str | os.PathLike[str] | None = None) -> None:
        self.directory = calibration_dir(directory)

    def path(self, uid: str) -> Path:
        if not _UID.match(uid):
            raise CalibrationError(f"module uid {uid!r} cannot name a calibration file (letters, digits, _.-)")
        return self.directory / f"{uid}.json"

    def load(self, uid: str) -> ModuleCalibration | None:
        """The record of ``uid``, None if there is none; CalibrationError if the file is bad."""
        path = self.path(uid)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        try:
            record = ModuleCalibration.from_dict(json.loads(text))
        except (json.JSONDecodeError, CalibrationError) as exc:
            raise CalibrationError(f"{path}: {exc}; fix or delete the file and calibrate again") from exc
        if record.uid != uid:
            raise CalibrationError(f"{path} holds the record of {record.uid!r}, not {uid!r}")
        return record

    def save(self, record: ModuleCalibration) -> Path:
        """Write atomically: a temporary file in the same directory, fsync, rename."""
        path = self.path(record.uid)
        self.directory.mkdir(parents=True, exist_ok=True)
        text = json.dumps(record.to_dict(), indent=2) + "\n"
        fd, tmp = tempfile.mkstemp(prefix=f".{record.uid}.", suffix=".tmp", dir=self.directory)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    def uids(self) -> list[str]:
        """uids that have a record file here, sorted."""
        if not self.directory.is_dir():
            return []
        return sorted(p.stem for p in self.directory.glob("*.json") if _UID.match(p.stem))
