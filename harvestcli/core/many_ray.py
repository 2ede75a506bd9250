"""The `ray` engine of core/many.py: the units spread over Ray actors (a local Ray, or a cluster at an address),
each actor loading the model once and running the same unit function (`many.run_unit`, handed in), so each
source's folder holds the same bytes as with `local`. An actor that dies is restarted and its unit retried by
Ray (the retry resumes the unit's folder); one that dies for good is replaced for the units after it. `ray`
itself is imported only in `import_ray`, for --engine ray. This module imports nothing of core/many.py (which
imports it)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from harvestcli.core.errors import HarvestError, UsageError
from harvestcli.core.many_windows import Collector, Task

RAY_INSTALL_HINT = "--engine ray needs Ray: pip install 'harvestcli[cluster]' (or pip install ray)"


@dataclass
class RayOptions:
    address: str | None = None
    workers: int | None = None
    threads_per_worker: int = 1


def import_ray():
    """The `ray` module, or UsageError (exit 2) saying how to install it."""
    try:
        import ray  # noqa: PLC0415 - the optional extra, only for --engine ray
    except ImportError:
        raise UsageError(RAY_INSTALL_HINT) from None
    return ray


def one_line(msg: Any) -> str:
    return " ".join(str(msg).split())


class _Worker:
    """A Ray actor: runs units with `runner` (core/many.run_unit_in_worker, which keeps the models its units
    load for the actor's whole life)."""

    def __init__(self, threads: int, runner: Callable[..., dict[str, Any]]) -> None:
        self.threads, self.runner = threads, runner
        os.environ["OMP_NUM_THREADS"] = str(threads)  # torch, when a unit imports it, starts with these
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    def run(self, job: Any, name: str, source: str, resume: bool,
            window: tuple[int, float | None, float | None] | None = None) -> dict[str, Any]:
        import sys

        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(self.threads)
        return self.runner(job, name, source, resume, window)


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """HarvestError at once for a HOST:PORT (or ray://HOST:PORT) nothing listens on: Ray itself retries for
    minutes, printing warnings. `auto` is left to Ray (it fails fast when no cluster runs here)."""
    import socket

    hostport = address.split("://", 1)[-1]
    if address == "auto" or ":" not in hostport:
        return
    host, _, port = hostport.rpartition(":")
    try:
        conn = socket.create_connection((host, int(port)), timeout=timeout_s)
    except (OSError, ValueError) as err:
        raise HarvestError(f"cannot reach Ray at {address}: {getattr(err, 'strerror', None) or err}") from None
    with conn:
        if os.environ.get("RAY_USE_TLS", "0") in ("0", "") and not _speaks_http2(conn):
            raise HarvestError(f"{address} answers, but not as a Ray cluster (no gRPC): check --ray-address "
                               "(the head's GCS port, 6379 by default, or ray://HOST:10001)")


def _speaks_http2(conn: Any, timeout_s: float = 3.0) -> bool:
    """Whether the server on `conn` answers HTTP/2's connection preface (as Ray's gRPC ports do, with a SETTINGS
    frame) rather than with something else or by closing. No answer in time counts as yes: Ray then decides."""
    conn.settimeout(timeout_s)
    try:
        conn.sendall(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0]))
        head = b""
        while len(head) < 9:
            chunk = conn.recv(9 - len(head))
            if not chunk:
                return False  # closed on us: not an HTTP/2 server
            head += chunk
    except TimeoutError:
        return True
    except OSError:
        return False
    return head[3] == 4  # the frame type of SETTINGS


def run_ray(job: Any, todo: list[Task], collect: Collector, opts: RayOptions, *,
            runner: Callable[..., dict[str, Any]]) -> None:
    """Run `todo` on Ray actors, each unit by `runner` (picklable by reference: a module-level function)."""
    import logging

    ray = import_ray()
    from harvestcli.core.cores import usable_cores

    threads = max(1, opts.threads_per_worker)
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "logging_level": logging.ERROR, "configure_logging": True}
        if opts.address:
            _check_reachable(opts.address)
            kwargs["address"] = opts.address
        else:
            kwargs["num_cpus"] = max(usable_cores(), (opts.workers or 1) * threads)
        try:
            ray.init(**kwargs)
        except Exception as err:  # noqa: BLE001 - a cluster that cannot be reached: one line
            raise HarvestError(f"cannot start or join Ray{' at ' + opts.address if opts.address else ''}: "
                               f"{one_line(err)}") from None
        started = True
    try:
        n_cpus = int(ray.cluster_resources().get("CPU", 1))
        try:
            node_cpus = [int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive")]
        except Exception:  # noqa: BLE001 - a client connection without the node table: the cluster's total
            node_cpus = []
        node_cpus = node_cpus or [n_cpus]
        if threads > max(node_cpus):  # an actor no node can hold waits for ever
            raise UsageError(f"--threads-per-worker {threads} is more than any Ray node has CPUs "
                             f"({max(node_cpus)}); give at most that")
        fit = max(1, sum(c // threads for c in node_cpus))  # actors hold their CPUs until the run ends
        n_workers = max(1, min(opts.workers or fit, fit, len(todo)))
        if not todo:
            return
        Worker = ray.remote(num_cpus=threads, max_restarts=3, max_task_retries=3)(_Worker)
        actors = [Worker.remote(threads, runner) for _ in range(n_workers)]
        spares = n_workers  # fresh actors for ones that died for good (after Ray's own restarts)
        queue = list(todo)
        running: dict[Any, tuple[Task, Any]] = {}

        def submit(actor: Any) -> None:
            while queue and not collect.wanted(queue[0]):
                queue.pop(0)  # a window of a source that already failed
            if queue:
                t = queue.pop(0)
                running[actor.run.remote(job, t.unit.name, t.unit.source, t.resume, t.window)] = (t, actor)

        for actor in actors:
            submit(actor)
        stop = False
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            ref = ready[0]
            t, actor = running.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as err:  # noqa: BLE001 - a worker lost for good: the unit failed
                first = one_line(err).split(". ")[0][:160]
                result = {"status": "failed", "reason": f"Ray worker lost: {first}", "counts": {}, "seconds": None}
                if spares > 0:  # the sources after it go to a fresh worker, not to the dead one
                    spares -= 1
                    with contextlib.suppress(Exception):
                        ray.kill(actor)
                    actors[actors.index(actor)] = actor = Worker.remote(threads, runner)
            if collect.done(t, result):
                stop = True
            if not stop:
                submit(actor)
        for actor in actors:
            ray.kill(actor)
    finally:
        if started:
            ray.shutdown()
