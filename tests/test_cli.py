import json

from PIL import Image
from typer.testing import CliRunner

from whydrive.cli import app

runner = CliRunner()


def test_town_show_draws_a_route(tmp_path):
    out = tmp_path / "town.png"
    res = runner.invoke(app, ["town", "show", "town02", "--route", "--seed", "1", "--out",
                              str(out)])
    assert res.exit_code == 0, res.output
    img = Image.open(out)
    assert img.width > 500 and img.height > 300


def test_town_stats_and_export(tmp_path):
    res = runner.invoke(app, ["town", "stats", "town01"])
    stats = json.loads(res.output)
    assert stats["junctions"] >= 12 and len(stats["maneuvers"]) == 5
    out = tmp_path / "t.json"
    res = runner.invoke(app, ["town", "export", "generated:3:4x3", "--out", str(out)])
    assert res.exit_code == 0
    assert json.loads(out.read_text())["format"] == "whydrive.town"
    res = runner.invoke(app, ["town", "stats", str(out)])
    assert res.exit_code == 0 and json.loads(res.output)["name"] == "generated-3-4x3"


def test_bad_town_is_one_clear_sentence(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "whydrive.town", "version": 7}))
    res = runner.invoke(app, ["town", "stats", str(bad)])
    assert res.exit_code == 2
    assert "unknown version 7" in res.output


def test_driver_eval_json():
    res = runner.invoke(app, ["driver", "eval", "--driver", "expert", "--town", "town02",
                              "--routes", "3", "--seed", "0", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert out["routes"] == 3 and out["success_rate"] == 1.0
    assert set(out) >= {"success_rate", "departure_rate", "collision_rate", "mean_speed_mps"}
