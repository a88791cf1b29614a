"""The command line: record and show, --help everywhere, and clear errors for bad options."""

import argparse
import subprocess
import sys

import pytest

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


def _subcommands():
    from causal_act.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(sub.choices)


def test_help_works_for_the_top_level_and_every_subcommand(capsys):
    commands = _subcommands()
    assert {"record", "train", "eval", "search", "reproduce"} <= set(commands)
    for argv in [[]] + [[c] for c in commands]:
        with pytest.raises(SystemExit) as exit_:
            main(argv + ["--help"])
        out = capsys.readouterr().out
        assert exit_.value.code == 0, argv
        assert out.startswith("usage: causal-act"), argv
    # The top level lists every subcommand with its help text, '%' included.
    main_help = subprocess.run([sys.executable, "-m", "causal_act.cli.main", "--help"], capture_output=True, text=True)
    assert main_help.returncode == 0, main_help.stderr
    assert all(c in main_help.stdout for c in commands) and "95% intervals" in " ".join(main_help.stdout.split())


def test_record_preset_records_what_the_preset_trains_on(tmp_path, monkeypatch, capsys):
    from causal_act.data import record
    from causal_act.policies.factory import policy_config

    class Recorded(Exception):
        """Stops the command once it has built its RecordConfig: nothing is rendered."""

    seen = []

    def fake_record(cfg):
        seen.append(cfg)
        raise Recorded

    monkeypatch.setattr(record, "record_dataset", fake_record)
    for preset in ("cpu", "paper"):
        with pytest.raises(Recorded):
            main(["record", "--scene", "distractors", "--episodes", "1", "--out", str(tmp_path), "--preset", preset])
        size = tuple(policy_config("act", preset).image_size)
        cfg = seen[-1]
        assert tuple(cfg.image_size) == size, preset
        # Rendered at the camera's 480 x 640 and area-downsampled by an integer factor, as the study records.
        factor = 480 // size[0]
        assert tuple(cfg.render_size) == (size[0] * factor, size[1] * factor) == (480, 640), preset
    with pytest.raises(Recorded):  # without --preset: the paper's camera size, rendered as stored
        main(["record", "--scene", "clean", "--episodes", "1", "--out", str(tmp_path)])
    assert tuple(seen[-1].image_size) == (480, 640) and seen[-1].render_size is None
    assert main(["record", "--scene", "clean", "--episodes", "1", "--out", str(tmp_path), "--preset", "cpu",
                 "--image-size", "24x32"]) == 2
    assert "not both" in capsys.readouterr().err
