"""``--can-log FILE`` on ``robotd run`` and ``robotd demo``: passed to the can backend, refused for others."""

from __future__ import annotations

from pathlib import Path

import pytest

from robotd.cli import main
from robotd.commands.run import backend_options
from robotd.errors import ConfigError


def test_run_refuses_can_log_without_the_can_backend(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "fake.toml"
    config.write_text('robot = "r1"\n[backend]\nname = "fake"\n')
    assert main(["run", "--config", str(config), "--can-log", str(tmp_path / "bus.log")]) == 2
    assert "--can-log needs the can backend" in capsys.readouterr().err
    assert not (tmp_path / "bus.log").exists()


def test_demo_refuses_can_log_without_the_can_backend(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--backend", "sim", "--no-rerun-save", "--can-log", str(tmp_path / "bus.log")]) == 2
    assert "add --backend can" in capsys.readouterr().err


def test_can_log_reaches_the_can_backend_options(tmp_path: Path) -> None:
    from robotd.backends.can import CanBackend

    options = backend_options("can", {"interface": "virtual", "channel": "x"}, tmp_path / "bus.log")
    assert options == {"interface": "virtual", "channel": "x", "can_log": str(tmp_path / "bus.log")}
    assert CanBackend(**options).config.can_log == str(tmp_path / "bus.log")
    assert backend_options("fake", {"tau": 0.1}, None) == {"tau": 0.1}
    with pytest.raises(ConfigError, match="needs the can backend"):
        backend_options("sim", {}, tmp_path / "bus.log")
