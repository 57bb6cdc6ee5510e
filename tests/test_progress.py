"""Progress bars: shown on a terminal, hidden in pipes and logs and with ``--quiet``."""

from __future__ import annotations

import io

import pytest

from flowdepth import progress
from flowdepth.cli import build_parser, main


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def stderr(monkeypatch):
    def use(stream):
        monkeypatch.setattr("sys.stderr", stream)
        return stream

    monkeypatch.setattr(progress, "_enabled", True)
    return use


def test_bar_shows_on_a_terminal_only(stderr):
    terminal = stderr(Terminal())
    assert list(progress.progress_bar(range(3), "frames")) == [0, 1, 2]
    assert "frames:" in terminal.getvalue() and "0/3" in terminal.getvalue()
    pipe = stderr(io.StringIO())
    assert list(progress.progress_bar(range(3), "frames")) == [0, 1, 2]
    assert pipe.getvalue() == ""


def test_quiet_hides_every_bar(stderr):
    terminal = stderr(Terminal())
    progress.set_progress(False)
    assert list(progress.progress_bar(range(3), "frames")) == [0, 1, 2]
    assert terminal.getvalue() == ""


@pytest.mark.parametrize(
    "argv", [["--quiet", "check-data", "X"], ["check-data", "X", "--quiet"], ["check-data", "X"]]
)
def test_quiet_is_taken_before_or_after_the_subcommand(argv):
    args = build_parser().parse_args(argv)
    assert args.quiet is ("--quiet" in argv)


def test_quiet_command_runs_without_a_bar(tmp_path, stderr, capsys):
    terminal = stderr(Terminal())
    (tmp_path / "frame.png").write_bytes(b"not a png")
    with pytest.raises(SystemExit):  # check-data exits 1: the file is bad
        main(["--quiet", "check-data", str(tmp_path)])
    assert "files:" not in terminal.getvalue()
    assert not progress.progress_enabled()
    with pytest.raises(SystemExit):
        main(["check-data", str(tmp_path)])
    assert "files:" in terminal.getvalue()  # the same command draws its bar on a terminal


def test_quiet_reaches_the_training_runs_of_demo_and_ablation(tmp_path, stderr):
    from flowdepth.train.demo_recipe import DemoSettings, train_config

    assert train_config(DemoSettings(), tmp_path, tmp_path / "run", None).progress
    progress.set_progress(False)
    assert not train_config(DemoSettings(), tmp_path, tmp_path / "run", None).progress
