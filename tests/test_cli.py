import subprocess
import sys

from momentba_plugin.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    try:
        main(["--help"])
    except SystemExit as e:
        assert e.code == 0
    out = capsys.readouterr().out
    for name, _ in COMMANDS:
        assert name in out


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "momentba_plugin.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "momentba" in r.stdout
