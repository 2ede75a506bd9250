import subprocess
import sys

from harvestcli.core.errors import BagError, GeometryError, HarvestError, InputError, ModelError, UsageError


def test_help_is_fast_and_light():
    # `harvest --help` must not pay for torch or open3d.
    code = (
        "import sys; from harvestcli.cli import main; rc = main(['--help']);"
        "heavy = [m for m in ('torch', 'open3d', 'cv2', 'rosbags', 'mcap', 'pycocotools') if m in sys.modules];"
        "print('HEAVY', heavy); sys.exit(rc)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "HEAVY []" in proc.stdout
    assert "Usage" in proc.stdout


def test_version(run_cli):
    code, out, _ = run_cli("--version")
    assert code == 0 and out.startswith("harvest ")


def test_unknown_command_is_usage_error(run_cli):
    code, _, err = run_cli("no-such-command")
    assert code == 2


def test_error_codes():
    assert InputError("x", "bad").exit_code == 3
    assert BagError("x", "bad").exit_code == 3
    assert UsageError("bad").exit_code == 2
    assert GeometryError("bad").exit_code == 4
    assert ModelError("bad").exit_code == 4
    assert issubclass(InputError, HarvestError)
    assert str(InputError("a/b.png", "corrupt")) == "a/b.png: corrupt"


def test_python_m_runs():
    proc = subprocess.run([sys.executable, "-m", "harvestcli", "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "harvest" in proc.stdout


def test_main_maps_errors(monkeypatch, capsys):
    import typer

    from harvestcli import cli

    boom = typer.Typer()

    @boom.command("boom")
    def _boom(kind: str) -> None:
        if kind == "input":
            raise InputError("some/file.bag", "not a ROS1 bag\nsecond line")
        raise RuntimeError("oops")

    monkeypatch.setattr(cli, "app", typer.Typer(pretty_exceptions_enable=False))
    cli.app.add_typer(boom)
    cli.app.command("noop")(lambda: None)
    monkeypatch.delenv("HARVEST_DEBUG", raising=False)
    assert cli.main(["boom", "input"]) == 3
    err = capsys.readouterr().err
    assert err.strip() == "harvest: error: some/file.bag: not a ROS1 bag second line"
    assert cli.main(["boom", "bug"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "RuntimeError: oops" in err and len(err.strip().splitlines()) == 1
