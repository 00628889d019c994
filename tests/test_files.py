"""The one TOML reader (cablepose.files.read_toml) under every file the package reads: each
caller keeps its own error type, and the message names the file and the line."""

from __future__ import annotations

import hashlib

import pytest

from cablepose.calibration.files import read_calibration
from cablepose.config import Config
from cablepose.errors import CalibrationFileError, ConfigError, ErrorConfigError, LogFormatError, RobotFileError
from cablepose.files import file_sha256, read_toml
from cablepose.io.formats import load_log_format
from cablepose.models.robot import load_robot
from cablepose.sim.errors import load_errors

BAD = "name = 1\nbroken = [1,,]\nx = 2\n"  # invalid TOML on line 2


def _loaders(robot):
    return [
        ("robot file", RobotFileError, load_robot),
        ("calibration file", CalibrationFileError, lambda p: read_calibration(p, robot)),
        ("log format", LogFormatError, load_log_format),
        ("error configuration", ErrorConfigError, lambda p: load_errors(robot, p)),
        ("--config", ConfigError, Config.from_toml),
    ]


def test_every_reader_keeps_its_error_type_and_names_file_and_line(robot, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD)
    for what, error, load in _loaders(robot):
        with pytest.raises(error, match=rf"^{what} .*bad\.toml: invalid TOML: .*line 2") as info:
            load(bad)
        assert "\n" not in str(info.value)
        folder = tmp_path / f"dir_{error.__name__}.toml"
        folder.mkdir()
        with pytest.raises(error, match="dir_.*is a folder|no such"):
            load(folder)


def test_missing_and_undecodable_files(tmp_path):
    with pytest.raises(RobotFileError, match=r"x\.toml: cannot read: no such file"):
        read_toml(tmp_path / "x.toml", f"robot file {tmp_path / 'x.toml'}", RobotFileError)
    latin = tmp_path / "latin.toml"
    latin.write_bytes(b"name = '\xe9'\n")
    with pytest.raises(CalibrationFileError, match="latin.toml: cannot read: is not a UTF-8 text file"):
        read_toml(latin, str(latin), CalibrationFileError)
    good = tmp_path / "good.toml"
    good.write_text("[a]\nb = 2\n")
    assert read_toml(good, "good") == {"a": {"b": 2}}
    assert file_sha256(good) == hashlib.sha256(b"[a]\nb = 2\n").hexdigest()
    assert file_sha256(tmp_path / "missing") is None
