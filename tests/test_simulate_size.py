"""simulate refuses a size that would not fit in memory, before allocating it."""

import pytest

from cablepose.cli import main
from cablepose.errors import ConfigError
from cablepose.sim.simulate import check_simulation_size, simulation_bytes


def test_size_check_refuses_what_does_not_fit_and_passes_what_does(robot):
    rows = 1e6
    need = simulation_bytes(robot, rows)
    check_simulation_size(robot, rows, "x", available=2 * need)
    with pytest.raises(ConfigError, match="--rate 1 Hz x --duration 2 s: 1e\\+06 rows would need"):
        check_simulation_size(robot, rows, "--rate 1 Hz x --duration 2 s", available=need / 2)
    with pytest.raises(ConfigError, match="not a simulation size"):
        check_simulation_size(robot, float("inf"), "x")


@pytest.mark.parametrize("argv", [["--rate", "1e9", "--duration", "1"], ["--rate", "1e9", "--trajectory", "swing"],
                                  ["--rate", "1e8"]])
def test_cli_refuses_a_huge_simulation_at_once_with_exit_2(tmp_path, capsys, argv):
    out = tmp_path / "big.parquet"
    rc = main(["simulate", *argv, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "would need about" in err and "--rate" in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
