"""--engine ray (issue #26): the same bytes per source as --engine local, the manifest, and a worker killed on
its first unit (the HARVEST_TEST_RAY_DIE_ONCE hook) retried by Ray with nothing lost or written twice. One local
Ray for the whole module (starting one costs seconds); skipped where the `cluster` extra is not installed."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.commands.conftest import tree, units
from tests.conftest import as_a_ray_worker

ray = pytest.importorskip("ray")

SAMPLES = Path(__file__).resolve().parents[2] / "samples"
SOURCES = (SAMPLES / "synth", SAMPLES / "synth_ros1" / "recording.bag", SAMPLES / "synth_ros2" / "recording")
NAMES = ("synth", "recording", "recording_2")


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """--engine local's outputs, at the path the Ray runs then write to (args.yaml names it), on one thread as each
    Ray worker runs (float sums depend on the thread count: the bytes are the same for the same threads)."""
    import shutil

    base = tmp_path_factory.mktemp("many")
    assert as_a_ray_worker(["detect", *map(str, SOURCES), "--out", str(base / "o"), "--no-progress", "--limit", "2",
                            "--json"]) == 0
    shutil.move(base / "o", base / "local")
    return base


def _detect(run_cli, base, *extra):
    import shutil

    shutil.rmtree(base / "o", ignore_errors=True)
    return run_cli("detect", *SOURCES, "--out", base / "o", "--no-progress", "--limit", "2", "--engine", "ray",
                   "--ray-workers", "2", "--threads-per-worker", "1", *extra)


def test_an_address_nothing_listens_on_fails_at_once(run_cli, tmp_path):
    import socket

    with socket.socket() as s:  # a free port, closed again
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    if ray.is_initialized():
        pytest.skip("a Ray is already running in this process")
    code, _, err = run_cli("extract", *SOURCES, "--out", tmp_path / "o", "--engine", "ray", "--ray-address",
                           f"127.0.0.1:{port}")
    assert code == 4 and "cannot reach Ray" in err and len(err.strip().splitlines()) == 1


def test_an_address_that_answers_but_is_no_ray_fails_at_once(run_cli, tmp_path):
    """Ray would retry such a port for minutes, printing warnings (a web server here)."""
    import http.server
    import threading

    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        code, _, err = run_cli("extract", *SOURCES, "--out", tmp_path / "o", "--engine", "ray", "--ray-address",
                               f"127.0.0.1:{server.server_address[1]}")
    finally:
        server.shutdown()
    assert code == 4 and "not as a Ray cluster" in err and len(err.strip().splitlines()) == 1


def test_ray_gives_the_bytes_of_local(local_ray, local_run, run_cli, tmp_path):
    out, local = local_run / "o", local_run / "local"
    code, stdout, err = _detect(run_cli, local_run, "--json")
    assert code == 0, err
    assert json.loads(stdout.strip().splitlines()[-1])["engine"] == "ray"
    for name in NAMES:
        assert tree(out / name) == tree(local / name)
    assert units(out) == units(local)
    assert json.loads((out / "manifest.json").read_text())["engine"] == "ray"


def test_a_worker_killed_mid_run_is_retried_with_the_same_outputs(local_ray, local_run, run_cli, monkeypatch):
    from harvestcli.cli import main

    args = ["extract", *map(str, SOURCES), "--out", str(local_run / "x"), "--no-progress", "--limit", "2"]
    assert main(args) == 0
    local = tree(local_run / "x")
    marker = local_run / "died"
    monkeypatch.setenv("HARVEST_TEST_RAY_DIE_ONCE", str(marker))
    import shutil

    shutil.rmtree(local_run / "x")
    code, _, err = run_cli(*args, "--engine", "ray", "--ray-workers", "2")
    assert code == 0, err
    assert marker.is_file()  # a worker did die, on its first unit
    got = tree(local_run / "x")
    assert json.loads(got.pop("manifest.json"))["engine"] == "ray"
    local.pop("manifest.json")
    assert got == local
    assert [u["status"] for u in units(local_run / "x")] == ["done"] * 3


def test_more_than_the_cluster_holds_is_refused_or_capped_not_waited_for(local_ray, local_run, run_cli):
    """Actors hold their CPUs until the run ends: one bigger than every node, or more than the nodes hold, would
    wait for ever. The refused run left only pending units, so the rerun needs no --resume."""
    code, _, err = _detect(run_cli, local_run, "--threads-per-worker", "4")
    assert code == 2 and "more than any Ray node has CPUs (2)" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("detect", *SOURCES, "--out", local_run / "o", "--no-progress", "--limit", "2", "--engine",
                           "ray", "--ray-workers", "3", "--threads-per-worker", "1")
    assert code == 0, err
    for name in NAMES:
        assert tree(local_run / "o" / name) == tree(local_run / "local" / name)
