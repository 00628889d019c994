"""Bad robot and log-format files are refused with one line naming the file and the field (exit 2)."""

import tomllib

import pytest

from cablepose.cli import main
from cablepose.errors import RobotFileError
from cablepose.models.robot import default_robot_path, load_robot


def _robot_text():
    return default_robot_path().read_text()


def _write(tmp_path, text, name="robot.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("field", ["statics", "platform", "sensors", "workspace", "dynamics"])
def test_a_table_that_is_a_number_names_the_field(tmp_path, field):
    doc = _robot_text()
    lines = doc.splitlines()
    # drop the table's header and body, put a number in its place at the top
    out, skip = [], False
    for line in lines:
        if line.strip().startswith("["):
            skip = line.strip() == f"[{field}]"
        if not skip:
            out.append(line)
    text = f"{field} = 5\n" + "\n".join(out)
    p = _write(tmp_path, text)
    with pytest.raises(RobotFileError, match=rf"{p}: \[{field}\] must be a table, got int"):
        load_robot(p)


def test_controlled_coordinates_as_a_number_names_the_field(tmp_path):
    text = _robot_text().replace('controlled_coordinates = ["x", "y", "z", "yaw"]', "controlled_coordinates = 4")
    p = _write(tmp_path, text)
    with pytest.raises(RobotFileError, match="controlled_coordinates: expected a list of names"):
        load_robot(p)


@pytest.mark.parametrize("bad, good", [("[workspace]", "[workspce]"), ("mass_kg =", "mas_kg ="),
                                       ("radius_m =", "raduis_m ="), ("yaw_std_deg =", "yaw_sd_deg =")])
def test_misspelled_keys_are_refused_with_did_you_mean(tmp_path, bad, good):
    text = _robot_text().replace(bad, good, 1)
    tomllib.loads(text)
    p = _write(tmp_path, text)
    with pytest.raises(RobotFileError, match=rf"unknown field '{good.strip('[] =')}'; did you mean "
                                            rf"'{bad.strip('[] =')}'\?"):
        load_robot(p)


def test_the_shipped_robots_load():
    from importlib import resources

    for f in resources.files("cablepose.data").joinpath("robots").iterdir():
        if f.name.endswith(".toml"):
            load_robot(f)


def test_cli_exits_2_with_one_line_on_a_bad_robot_file(tmp_path, capsys):
    p = _write(tmp_path, "statics = 3\n" + _robot_text().replace("[statics]", "[statics_old]"))
    rc = main(["simulate", "--robot", str(p), "--duration", "1", "--out", str(tmp_path / "x.parquet"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and str(p) in err
