import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import cli
from tests.support.cli import run_cli
from wod_e2e.shards import find_shards
from wod_e2e.tfrecord import index_records

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("synth", "inspect", "slim", "preprocess", "train", "tune", "score", "submit", "demo", "bench")


def _main(capsys, *args) -> tuple[int, str]:
    """(exit status, stderr) of the command line, in this process (tests.support.cli.run_cli)."""
    status, _, err = run_cli(capsys, *args)
    return status, err


def test_every_command_has_help(capsys):
    for command in COMMANDS:
        with pytest.raises(SystemExit) as exit_:
            cli.main([command, "--help"])
        assert exit_.value.code == 0
        text = capsys.readouterr().out
        assert f"usage: mtrvp {command}" in text and len(text.splitlines()) > 3
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert all(command in text for command in COMMANDS)


def test_options_come_with_their_help_text(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "--blank-images" in text and "replace every embedding by the encoder" in text and "--modes" in text
    with pytest.raises(SystemExit):
        cli.main(["synth", "--help"])
    assert "--image-scale" in capsys.readouterr().out


@pytest.mark.parametrize("args", [
    ("preprocess", "--data", "/does/not/exist", "--cache", "c"),
    ("inspect", "/does/not/exist"),
    ("train", "--out", "run"),
    ("preprocess", "--data", ".", "--cache", "c", "--on-error", "sometimes"),
])
def test_a_bad_call_prints_one_line_and_exits_2(args, capsys):
    status, stderr = _main(capsys, *args)
    assert status == 2
    assert len(stderr.strip().splitlines()) == 1 and stderr.startswith("mtrvp")


def test_the_script_exits_with_the_status_and_the_one_line(tmp_path):
    # The one check through a new interpreter: `python cli.py` itself, no traceback.
    result = subprocess.run([sys.executable, str(ROOT / "cli.py"), "inspect", str(tmp_path / "nothing")],
                            check=False, capture_output=True, text=True, cwd=ROOT)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and result.stderr.startswith("mtrvp inspect")


def test_a_usage_error_from_the_packages_is_one_line(tmp_path, capsys):
    status, stderr = _main(capsys, "preprocess", "--data", tmp_path, "--cache", tmp_path / "cache",
                           "--stages", "kinematics")
    assert status == 2
    assert stderr.strip() == f"mtrvp preprocess: error: no training/val/test shards (named like " \
                             f"'training_<stamp>.tfrecord-00000-of-00263') in {tmp_path}"


def test_bad_input_names_file_record_and_field_and_exits_1(synthetic_data, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(synthetic_data, data)
    shard = find_shards(data, ("test",))[0].path
    _, offset, length = list(index_records(shard))[1]
    raw = bytearray(shard.read_bytes())
    raw[offset + 12 + length // 3] ^= 0x55
    shard.write_bytes(bytes(raw))
    status, stderr = _main(capsys, "preprocess", "--data", data, "--cache", tmp_path / "cache", "--splits", "test",
                           "--stages", "kinematics", "--workers", "0", "--quiet")
    assert status == 1
    assert stderr.strip() == (f"mtrvp preprocess: bad input: {shard}, record 1, byte {offset}: "
                              f"corrupt record: data CRC mismatch")


def test_inspect_summarises_the_synthetic_shards(synthetic_data, capsys):
    assert cli.main(["inspect", *sorted(str(s.path) for s in find_shards(synthetic_data)), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "frames of 20 sequences" in text and "problems: 0" in text and "FRONT_LEFT" in text


def test_every_config_field_is_an_option_with_its_help(capsys):
    for name, command in cli.COMMANDS.items():
        with pytest.raises(SystemExit):
            cli.main([name, "--help"])
        text = "".join(capsys.readouterr().out.split())  # argparse wraps lines, even at hyphens
        for cls in command.module().CONFIGS:
            for field in dataclasses.fields(cls):
                flag = field.name if field.metadata["positional"] else "--" + field.name.replace("_", "-")
                assert flag in text, f"{name}: {cls.__name__}.{field.name} has no option"
                assert "".join(field.metadata["help"].split()) in text, f"{name} {flag}: help text missing"


def test_a_list_option_takes_spaces_or_commas_and_checks_each_item():
    parse = cli.build_parser("preprocess").parse_args
    assert parse(["preprocess", "--data", ".", "--cache", "c", "--splits", "val,test"]).splits == ("val", "test")
    assert parse(["preprocess", "--data", ".", "--cache", "c", "--splits", "val", "test"]).splits == ("val", "test")
    assert parse(["preprocess", "--data", ".", "--cache", "c"]).splits == ("training", "val", "test")
    # Given again, the option adds its items to the first time's (`score --run A --run B`), not to the default's.
    assert parse(["preprocess", "--data", ".", "--cache", "c", "--splits", "val", "--splits", "test,training"]
                 ).splits == ("val", "test", "training")
    with pytest.raises(SystemExit) as exit_:
        parse(["preprocess", "--data", ".", "--cache", "c", "--splits", "val,tset"])
    assert exit_.value.code == 2
