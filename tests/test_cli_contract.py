"""The CLI's contract: one vocabulary, help on every option, --version, clean stderr."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from converters.registry import FORMATS
from fusion import METHOD_NAMES
from kinlog.cli import app
from kinlog.cli.convert import FORMATS_HELP
from kinlog.cli.support import METHODS_HELP, chosen_method, split_methods
from kinlog.errors import KinlogError
from kinlog.simulate.motion import builtin_motion
from kinlog.simulate.writer import simulate_session

runner = CliRunner()


def commands() -> dict[str, Any]:
    """Every command by its full name ("session create"), from the click tree typer builds."""
    root = typer.main.get_command(app)
    found: dict[str, Any] = {}

    def walk(group: Any, prefix: str) -> None:
        for name, command in getattr(group, "commands", {}).items():
            if getattr(command, "commands", None):
                walk(command, f"{prefix}{name} ")
            else:
                found[prefix + name] = command

    walk(root, "")
    return found


def test_version_prints_the_package_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"kinlog {version('kinlog')}"


def test_the_help_texts_name_exactly_the_known_methods_and_formats() -> None:
    named = [m.split(" (")[0].strip() for m in METHODS_HELP.split(", ")]
    assert named == list(METHOD_NAMES)
    assert FORMATS_HELP.split(", ") == list(FORMATS)


@pytest.mark.parametrize("name", sorted(commands()))
def test_every_option_has_help_and_no_type_noise(name: str) -> None:
    command = commands()[name]
    missing = [
        p.name
        for p in command.params
        if getattr(p, "param_type_name", "") == "option"
        and not getattr(p, "hidden", False)
        and not (getattr(p, "help", "") or "").strip()
    ]
    assert not missing, f"{name}: options without help: {missing}"
    result = runner.invoke(app, [*name.split(), "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    assert "<bool>" not in result.stdout


def test_method_aliases() -> None:
    assert chosen_method(None) == "default"
    assert chosen_method("paper") == "paper"
    assert chosen_method(None, preset="centre") == "centre"
    assert chosen_method(None, smooth=True) == "smoothed"
    assert chosen_method("default", smooth=True) == "smoothed"
    with pytest.raises(KinlogError, match="--smooth smooths 'default', not 'centre'"):
        chosen_method(None, preset="centre", smooth=True)
    with pytest.raises(KinlogError, match="disagree"):
        chosen_method("paper", preset="centre")
    assert split_methods(["average,centre", "centre", " paper "]) == ["average", "centre", "paper"]


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("contract") / "punch"
    simulate_session(directory, builtin_motion("punch", 3.0, 2), seed=2)
    return directory


def test_deprecated_preset_still_runs_with_one_warning(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "f.arrow"
    result = runner.invoke(app, ["fuse", str(session), "-o", str(out), "--preset", "paper",
                                 "--no-diagnostics", "--json"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert '"method": "paper"' in result.stdout
    assert result.stderr.strip() == "kinlog: warning: --preset is deprecated; use --method"


def test_refused_combination_is_one_error_line(session: Path, tmp_path: Path) -> None:
    result = runner.invoke(app, ["fuse", str(session), "-o", str(tmp_path / "f.arrow"),
                                 "--preset", "centre", "--smooth"])  # fmt: skip
    assert result.exit_code == 1
    errors = [ln for ln in result.stderr.splitlines() if ln.startswith("kinlog: error:")]
    assert len(errors) == 1 and "--method smoothed" in errors[0]
    assert not (tmp_path / "f.arrow").exists()


def test_scripts_see_clean_stderr(session: Path, tmp_path: Path) -> None:
    """No progress bar and no stray output when stderr is not a terminal: stdout is the JSON,
    stderr empty."""
    done = subprocess.run(
        [sys.executable, "-m", "kinlog.cli", "fuse", str(session), "-o", str(tmp_path / "f.arrow"),
         "--json"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    assert done.stdout.lstrip().startswith("{")


def test_allow_truncated_from_the_command_line(tmp_path: Path) -> None:
    """A cut NTU dump is refused in one line; with --allow-truncated its complete frames are
    converted and every record is accounted for (rows plus dropped)."""
    import json

    from kinlog.simulate.samples import wave_motion, write_ntu

    whole = tmp_path / "a.skeleton"
    write_ntu(whole, wave_motion(60))
    cut = tmp_path / "cut.skeleton"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    out = tmp_path / "o.arrow"
    refused = runner.invoke(app, ["convert", str(cut), "-o", str(out)])
    assert refused.exit_code == 1 and refused.stderr.count("\n") == 1
    assert "truncated" in refused.stderr and "--allow-truncated" in refused.stderr
    assert not out.exists()
    done = runner.invoke(app, ["convert", str(cut), "-o", str(out), "--json", "--allow-truncated"])
    assert done.exit_code == 0, done.output
    report = json.loads(done.stdout)["sources"][0]["conversion"]
    assert 0 < report["rows"] < 60 and report["truncated"] == 60 - report["rows"]
    assert report["records"] == report["rows"] + sum(report["dropped"].values())


def test_the_importer_declines_with_rerun_s_own_code() -> None:
    """The importer keeps Rerun out of a declined file's start-up; its exit code must still be
    the one the viewer expects."""
    import rerun as rr

    from kinlog.record.importer import INCOMPATIBLE_EXIT_CODE

    assert rr.EXTERNAL_IMPORTER_INCOMPATIBLE_EXIT_CODE == INCOMPATIBLE_EXIT_CODE
