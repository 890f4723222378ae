"""`companion formation shape|show|validate|set` through the command line (click's runner)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner, Result

from companion.cli import main
from companion.scenario import parse_scenario

SHAPES = ("v", "line", "column", "diamond", "ring", "grid")
CASES = [(shape, n) for shape in SHAPES for n in range(1, 13)] + [("grid", 50), ("line", 50)]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run(*args: object) -> Result:
    return CliRunner().invoke(main, ["formation", *map(str, args)])


def shape(tmp_path: Path, name: str, count: int, spacing: float, *extra: object) -> Path:
    out = tmp_path / f"{name}{count}.yaml"
    result = run("shape", name, "--count", count, "--spacing", spacing, "--out", out, *extra)
    assert result.exit_code == 0, result.output
    return out


def write(tmp_path: Path, data: object, name: str = "f.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def v5(tmp_path: Path) -> dict:
    return yaml.safe_load(shape(tmp_path, "v", 5, 2.0, "--tree", "chain").read_text())


def refused(result: Result, path: Path) -> list[str]:
    """The problem lines of a refusal (exit 1), each naming the file."""
    assert result.exit_code == 1, result.output
    lines = result.stderr.splitlines()
    assert lines and all(line.startswith(f"{path}: ") for line in lines)
    return lines


@pytest.mark.parametrize(("name", "count"), CASES)
def test_every_shape_validates_at_2m_and_not_at_half_a_metre(tmp_path: Path, name: str, count: int) -> None:
    good = run("validate", shape(tmp_path, name, count, 2.0))
    assert good.exit_code == 0, good.output
    assert good.stdout.splitlines()[0] == "ok"
    assert f"{count} vehicles" in good.stdout.splitlines()[1]
    if count == 1:
        return  # one vehicle has no pair to be too close to
    tight = shape(tmp_path, name, count, 0.5)
    lines = refused(run("validate", tight), tight)
    pairs = [re.search(r"vehicles (\d+) and (\d+) are [\d.]+ m apart", line) for line in lines[:-1]]
    assert all(pairs), lines
    assert ("1", "2") in [p.groups() for p in pairs]  # vehicle 2 is always a nearest neighbour of vehicle 1
    assert lines[-1] == f"{tight}: invalid: {len(lines) - 1} problem{'s' if len(lines) > 2 else ''}"


def test_shape_warns_but_writes_a_tight_formation(tmp_path: Path) -> None:
    out = tmp_path / "tight.yaml"
    result = run("shape", "line", "--count", 3, "--spacing", 0.9, "--out", out)
    assert result.exit_code == 0 and out.is_file()
    assert "warning" in result.stderr and "vehicles 1 and 2 are 0.90 m apart" in result.stderr


def test_shape_file_format(tmp_path: Path) -> None:
    path = shape(tmp_path, "diamond", 4, 2.0, "--up", 0.5)
    text = path.read_text()
    assert text.startswith("# companion formation shape diamond --count 4 --spacing 2 --tree wing --up 0.5\n")
    assert "- {id: 4, leader: 2, forward: -2.0, right: 2.0, up: 0.5, heading_deg: 0.0}" in text
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left behind


def test_generated_v_is_a_scenario_formation(tmp_path: Path, configs: Path) -> None:
    data = yaml.safe_load((configs / "paper_v5.yaml").read_text())
    data["formation"] = yaml.safe_load(shape(tmp_path, "v", 5, 2.0).read_text())["formation"]
    sc = parse_scenario(data, "paper_v5 with a generated V")  # the paper's start already has ids 1..5
    assert sc.vehicles == [1, 2, 3, 4, 5]
    assert [sc.formation.leader_of(v) for v in sc.vehicles] == [0, 1, 1, 2, 3]  # the wing tree


@pytest.mark.parametrize("name", SHAPES)
def test_show_prints_every_vehicle_and_draws(tmp_path: Path, name: str) -> None:
    path = shape(tmp_path, name, 7, 2.0, "--up", 0.5)
    png = tmp_path / f"{name}.png"
    result = run("show", path, "--png", png)
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert out.startswith("V0 (virtual leader)")
    for v in range(1, 8):
        assert re.search(rf"│\s+V{v} │", out), f"V{v} has no table row"  # and in the tree:
        assert re.search(rf"\bV{v}\b", out.split("offset to the leader")[0])
    assert "7 vehicles, leader tree depth" in out
    data = png.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 20_000  # two panels with dots, arrows and labels; a blank canvas is a few kB


def test_show_table_numbers(tmp_path: Path) -> None:
    out = run("show", shape(tmp_path, "v", 5, 2.0, "--tree", "chain")).stdout
    # V5 follows V4 at 8 m to the right, and sits 4 m behind and 4 m right of V0
    assert re.search(r"V5 │\s+V4 │\s+0\.00 │\s+8\.00 │\s+0\.00 │\s+0\.00 │\s+-4\.00 │\s+4\.00 │", out), out
    assert "V1 -> V2 -> V3 -> V4 -> V5" in out


def test_show_refuses_a_broken_tree(tmp_path: Path) -> None:
    data = v5(tmp_path)
    data["formation"]["vehicles"][1]["leader"] = 3
    path = write(tmp_path, data)
    assert "cycle 2 -> 3 -> 2" in refused(run("show", path), path)[0]


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda vs: vs[1].update(leader=3), "vehicles [2, 3]: the leader tree has a cycle 2 -> 3 -> 2"),
        (lambda vs: vs[2].update(leader=0), "vehicles [1, 3] all follow V0: a formation has one main leader"),
        (lambda vs: vs[4].update(leader=9), "vehicle 5: leader 9 is not in the formation"),
        (lambda vs: vs[3].update(id=2), "vehicle ids [2] appear more than once"),
        (lambda vs: vs[0].update(sideways=1.0), "formation.vehicles.0.sideways: unknown key"),
        (lambda vs: vs[2].update(up="high"), "formation.vehicles.2.up: Input should be a valid number"),
        (lambda vs: vs[1].update(leader=2), "vehicle 2: follows itself"),
        (lambda vs: vs[1].update(right=-0.5, forward=0.0), "vehicles 1 and 2 are 0.50 m apart"),
    ],
)
def test_validate_names_the_problem(tmp_path: Path, change, expected: str) -> None:
    data = v5(tmp_path)
    change(data["formation"]["vehicles"])
    path = write(tmp_path, data)
    lines = refused(run("validate", path), path)
    assert any(expected in line for line in lines), lines


def test_validate_names_a_too_close_pair(tmp_path: Path) -> None:
    data = v5(tmp_path)
    data["formation"]["vehicles"][1].update(forward=-0.6, right=-0.6)  # vehicle 2 at 0.85 m from vehicle 1
    path = write(tmp_path, data)
    lines = refused(run("validate", path), path)
    assert lines[0] == (
        f"{path}: formation.vehicles: vehicles 1 and 2 are 0.85 m apart (horizontally), less than 1.35 m "
        "(safe distance 0.75 m plus the controller's margins 0.60 m)"
    )


def test_validate_names_every_problem_at_once(tmp_path: Path) -> None:
    data = {
        "formation": {
            "vehicles": [
                {"id": 1, "leader": 0},
                {"id": 2, "leader": 3, "right": 2},
                {"id": 3, "leader": 2, "right": 4},
                {"id": 4, "leader": 0, "right": 3},
                {"id": 5, "leader": 9},
                {"id": 6, "leader": 1, "forward": -0.5},
                {"id": 7, "leader": 1, "forward": -400},
            ]
        }
    }
    path = write(tmp_path, data)
    text = "\n".join(refused(run("validate", path), path))
    for expected in (
        "vehicle 5: leader 9 is not in the formation",
        "vehicles [1, 4] all follow V0",
        "cycle 2 -> 3 -> 2",
        "vehicles [2, 3, 4, 5] not placed",
        "vehicles 1 and 6 are 0.50 m apart",
        "vehicle 7 is 400.0 m from V0, outside the geofence radius 300 m",
        "invalid: 6 problems",
    ):
        assert expected in text, text


def test_validate_against_a_scenario(tmp_path: Path, configs: Path) -> None:
    tight = shape(tmp_path, "line", 4, 1.2)
    assert run("validate", tight).exit_code == 1  # 1.35 m at Ts = 1 s
    fast = run("validate", tight, "--scenario", configs / "paper_v5_10hz.yaml")
    assert fast.exit_code == 0, fast.output  # 0.75 m + 1.41 m/s^2 * (0.1 s)^2 + 0.25 m to give way
    assert "needs 1.01 m" in fast.stdout
    wide = run("validate", shape(tmp_path, "v", 5, 2.0), "--safe-distance", 3)
    assert wide.exit_code == 1 and "less than 3.60 m (safe distance 3 m" in wide.stderr
    stacked = shape(tmp_path, "column", 5, 2.0, "--up", -1)  # V0 flies at 3 m: vehicle 5 at -1 m
    low = run("validate", stacked, "--scenario", configs / "paper_v5.yaml")
    assert low.exit_code == 1
    assert "vehicle 5 flies at -1.0 m when V0 is lowest (3 m), below the geofence floor 0.5 m" in low.stderr
    assert "vehicle 4 flies at 0.0 m" in low.stderr and "vehicle 3 flies" not in low.stderr


def test_validate_unreadable_or_bad_usage(tmp_path: Path, configs: Path) -> None:
    missing = run("validate", tmp_path / "missing.yaml")
    assert missing.exit_code == 2 and "cannot read" in missing.stderr
    (tmp_path / "broken.yaml").write_text("formation: [\n")
    broken = run("validate", tmp_path / "broken.yaml")
    assert broken.exit_code == 2 and "not valid YAML" in broken.stderr
    bad_scenario = run("validate", shape(tmp_path, "v", 3, 2.0), "--scenario", tmp_path / "broken.yaml")
    assert bad_scenario.exit_code == 2 and "scenario refused" in bad_scenario.stderr
    assert run("shape", "v", "--count", 0, "--spacing", 2, "--out", tmp_path / "x.yaml").exit_code == 2
    assert run("shape", "v", "--count", 51, "--spacing", 2, "--out", tmp_path / "x.yaml").exit_code == 2
    assert run("shape", "hexagon", "--count", 3, "--spacing", 2, "--out", tmp_path / "x.yaml").exit_code == 2
    assert run("validate").exit_code == 2
    (tmp_path / "list.yaml").write_text("- 1\n")
    not_mapping = run("validate", tmp_path / "list.yaml")
    assert not_mapping.exit_code == 1 and "expected a mapping at the top level" in not_mapping.stderr


def test_set_refuses_an_invalid_change_and_leaves_the_file(tmp_path: Path) -> None:
    path = shape(tmp_path, "v", 5, 2.0, "--tree", "chain")
    before = path.read_bytes()
    close = run("set", path, 3, "--right", 0.5)  # vehicle 3 to 0.5 m right of vehicle 2
    lines = refused(close, path)
    assert "vehicles 2 and 3 are 0.50 m apart" in lines[0]
    assert lines[-1] == f"{path}: vehicle 3 not set, file unchanged: 1 problem"
    cycle = run("set", path, 2, "--leader", 5)
    assert "cycle 2 -> 5 -> 4 -> 3 -> 2" in "\n".join(refused(cycle, path))
    assert run("set", path, 9, "--forward", -2).exit_code == 2  # not in the file and no --leader
    assert run("set", path, 3).exit_code == 2  # nothing to set
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_set_accepts_a_valid_change(tmp_path: Path) -> None:
    path = shape(tmp_path, "v", 5, 2.0, "--tree", "chain")
    path.chmod(0o640)
    before = yaml.safe_load(path.read_text())["formation"]["vehicles"]
    result = run("set", path, 3, "--right", 5, "--up", 1)
    assert result.exit_code == 0, result.output
    assert "vehicle 3 set: leader 2, forward 0, right 5, up 1, heading 0 deg" in result.stdout
    after = yaml.safe_load(path.read_text())["formation"]["vehicles"]
    assert after[2] == {**before[2], "right": 5.0, "up": 1.0}  # forward, leader, heading kept
    assert after[:2] + after[3:] == before[:2] + before[3:]
    assert path.stat().st_mode & 0o777 == 0o640
    assert run("validate", path).exit_code == 0


def test_set_adds_a_vehicle_with_a_leader(tmp_path: Path) -> None:
    path = shape(tmp_path, "v", 5, 2.0)
    result = run("set", path, 6, "--leader", 4, "--forward", -2, "--right", -2)
    assert result.exit_code == 0, result.output
    assert "vehicle 6 added: leader 4" in result.stdout
    vehicles = yaml.safe_load(path.read_text())["formation"]["vehicles"]
    assert vehicles[-1] == {"id": 6, "leader": 4, "forward": -2.0, "right": -2.0, "up": 0.0, "heading_deg": 0.0}
    assert run("validate", path).exit_code == 0


def test_set_can_repair_a_file(tmp_path: Path) -> None:
    data = v5(tmp_path)
    data["formation"]["vehicles"][2]["leader"] = 0  # two roots
    path = write(tmp_path, data)
    assert run("validate", path).exit_code == 1
    assert run("set", path, 3, "--leader", 2).exit_code == 0
    assert run("validate", path).exit_code == 0
