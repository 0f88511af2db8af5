"""Every benchmark's command line, `python -m bench.NAME`, is its config dataclass: `run(config)` is
the benchmark and `main(argv)` parses argv into the config (common.options.parse_config)."""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil
import runpy
import subprocess
import sys
import typing
import warnings
from pathlib import Path

import pytest

import bench

ROOT = Path(__file__).resolve().parents[2]
# Those with a command line of their own: bench.child is the benchmarks' own child process, and
# photographs and timing are helpers.
BENCHMARKS = sorted(module.name for module in pkgutil.iter_modules(bench.__path__)
                    if module.name not in ("child", "photographs", "timing"))


def _help(module: str, monkeypatch, capsys) -> str:
    """What `python -m MODULE --help` prints, run as that runs it (in this process)."""
    monkeypatch.setattr(sys, "argv", [module, "--help"])
    with pytest.raises(SystemExit) as exit_, warnings.catch_warnings():
        # runpy warns that the module was imported before (by this test), which `python -m` would not have
        warnings.simplefilter("ignore", RuntimeWarning)
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    assert exit_.value.code == 0
    return capsys.readouterr().out


def test_every_benchmark_is_found():
    assert len(BENCHMARKS) == 13 and "__main__" in BENCHMARKS and "gpu" in BENCHMARKS and "scale" in BENCHMARKS


@pytest.mark.parametrize("name", BENCHMARKS)
def test_every_config_field_is_an_option_with_its_help(name, monkeypatch, capsys):
    module = "bench" if name == "__main__" else f"bench.{name}"
    config = typing.get_type_hints(importlib.import_module(f"bench.{name}").run)["config"]
    text = _help(module, monkeypatch, capsys)
    assert text.startswith(f"usage: python -m {module} ")
    text = "".join(text.split())  # argparse wraps lines, even at hyphens
    assert dataclasses.fields(config)
    for field in dataclasses.fields(config):
        flag = field.name if field.metadata["positional"] else "--" + field.name.replace("_", "-")
        assert flag in text, f"bench.{name}: {config.__name__}.{field.name} has no option"
        assert field.metadata["help"] and "".join(field.metadata["help"].split()) in text, f"{name} {flag}: no help"


def test_a_benchmark_runs_as_a_program():
    result = subprocess.run([sys.executable, "-m", "bench.metrics", "--help"], cwd=ROOT, capture_output=True,
                            text=True)
    assert result.returncode == 0 and result.stdout.startswith("usage: python -m bench.metrics ")


def test_a_count_below_one_is_refused_on_the_command_line_before_any_work(capsys):
    from bench import preprocess
    with pytest.raises(SystemExit) as exit_:
        preprocess.main(["--records", "0"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == ("python -m bench.preprocess: error: --records must be at "
                                                        "least 1, got 0")
