"""The command line: record and show, and clear errors for bad options."""

import subprocess
import sys

from causal_act.cli.main import main


def test_record_and_show(tmp_path):
    out = tmp_path / "ds"
    assert main(["record", "--scene", "clean", "--episodes", "1", "--out", str(out), "--image-size", "24x32"]) == 0
    assert (out / "episode_0.hdf5").is_file()
    png = tmp_path / "scene.png"
    assert main(["show", "--scene", "distractors", "--out", str(png), "--image-size", "48x64", "--video"]) == 0
    assert png.stat().st_size > 1000 and png.with_suffix(".mp4").stat().st_size > 1000


def test_show_overview(tmp_path):
    png = tmp_path / "all.png"
    assert main(["show", "--scene", "all", "--out", str(png), "--image-size", "48x64"]) == 0
    assert png.stat().st_size > 1000


def test_bad_scene_is_a_clear_error(tmp_path, capsys):
    assert main(["record", "--scene", "nowhere", "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "Unknown scene 'nowhere'" in capsys.readouterr().err


def test_bad_option_is_a_clear_error():
    result = subprocess.run([sys.executable, "-m", "causal_act.cli.main", "record", "--image-size", "12by3"],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "HxW" in result.stderr
