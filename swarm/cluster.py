"""Sweeps on a Dask cluster (``swarm experiment FILE --cluster ...``; an optional extra,
``pip install -e .[cluster]``).

``--cluster tcp://HOST:8786`` sends the runs to a running Dask scheduler (started with
``dask scheduler``, its workers with ``dask worker tcp://HOST:8786``, on any hosts with
the project installed); ``--cluster local[:N]`` starts a ``LocalCluster`` of N worker
processes (default: one per core) on loopback for the sweep's duration. The sweep loop is
the local pool's (:func:`swarm.experiment.run_experiment`): the cluster is reached
through Dask's ``concurrent.futures`` executor, so the progress bar, the atomic store of
each finished run on the submitting host, resume and Ctrl-C are the same code.

What a worker gets is the run's resolved scenario (the submitting host reads the
scenario and formation files), so workers need the project installed and nothing else;
a run's own processes (``--engine lockstep|realtime``) are started by the worker that
runs it, on its host. A worker that dies mid-run (``kill -9``, a lost host) is the
scheduler's business: it gives the run to another worker (``distributed.scheduler.
allowed-failures`` times, 3 by default) or the run fails, is reported, and a rerun of the
sweep completes it.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterator
from concurrent.futures import Executor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from swarm.core.errors import ConfigError

CONNECT_TIMEOUT_S = 30.0  # a scheduler that does not answer, or has no worker, within this: exit 2
_ADDRESS = re.compile(r"^(tcp|tls|ucx|ws|wss)://[^\s/]+:\d{1,5}$")


@dataclass(frozen=True)
class ClusterSpec:
    """Where a sweep runs: ``address`` of a running scheduler, or ``local`` workers on this
    machine (``address`` None)."""

    address: str | None = None
    local_workers: int = 0
    timeout_s: float = CONNECT_TIMEOUT_S
    min_workers: int = 1  # a remote scheduler: wait for this many workers before submitting

    @staticmethod
    def parse(text: str, timeout_s: float = CONNECT_TIMEOUT_S, min_workers: int = 1) -> ClusterSpec:
        """``local``, ``local:N`` or a scheduler address ``tcp://HOST:PORT``; anything else
        is a ConfigError naming ``--cluster``."""
        t = text.strip()
        if t == "local":
            return ClusterSpec(None, max(1, os.cpu_count() or 1), timeout_s)
        if t.startswith("local:"):
            n = t[6:]
            if not n.isdigit() or int(n) < 1:
                raise ConfigError("--cluster", "", f"local:N needs N >= 1 workers, got {text!r}")
            return ClusterSpec(None, int(n), timeout_s)
        if not _ADDRESS.match(t) or int(t.rsplit(":", 1)[1]) > 65535:
            raise ConfigError("--cluster", "", f"expected local, local:N or a scheduler address "
                                               f"such as tcp://HOST:8786, got {text!r}")
        return ClusterSpec(t, 0, timeout_s, min_workers)

    def describe(self) -> str:
        return f"a local Dask cluster of {self.local_workers} workers" if self.address is None \
            else f"the Dask scheduler at {self.address}"


def _distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise ConfigError("--cluster", "", "needs Dask distributed: pip install -e '.[cluster]'") from None
    return distributed


def dask_setup(worker: Any) -> None:
    """Dask's preload hook, run in each worker process of a local cluster: a terminal's
    Ctrl-C (SIGINT to the whole process group) is the submitting process's to handle;
    it stops the workers through the cluster (as the local pool's workers ignore it)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def worker_address() -> str | None:
    """The address of the Dask worker running this code (None outside a worker)."""
    try:
        from distributed import get_worker
        return str(get_worker().address)
    except (ImportError, ValueError):
        return None


@contextmanager
def executor(spec: ClusterSpec) -> Iterator[tuple[Executor, Callable[[], int]]]:
    """A ``concurrent.futures`` executor on the cluster, and a function giving its worker
    threads now (how many runs to keep in flight). The local cluster is stopped on exit,
    also on error and Ctrl-C; a remote one is only disconnected from."""
    distributed = _distributed()
    for name in ("distributed", "tornado", "asyncio"):  # their shutdown chatter: not the user's
        logging.getLogger(name).setLevel(logging.CRITICAL)
    cluster = None
    try:
        if spec.address is None:
            cluster = distributed.LocalCluster(
                n_workers=spec.local_workers, threads_per_worker=1, processes=True,
                # dashboard_address=None does not turn the dashboard off (distributed
                # 2026.11): it still tries 8787 and warns on stderr when that port is taken
                # (another sweep, a user's cluster); a free loopback port never collides
                host="127.0.0.1", dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL,
                preload=["swarm.cluster"])
            client = distributed.Client(cluster, timeout=spec.timeout_s)
        else:
            try:
                client = distributed.Client(spec.address, timeout=spec.timeout_s)
            except (OSError, TimeoutError) as e:
                reason = str(e).splitlines()[0] if str(e) else type(e).__name__
                raise ConfigError("--cluster", "", f"the scheduler at {spec.address} is unreachable "
                                                   f"({reason})") from None
        try:
            try:
                client.wait_for_workers(spec.min_workers if spec.address else spec.local_workers,
                                        timeout=spec.timeout_s)
            except TimeoutError:
                want = spec.min_workers if spec.address else spec.local_workers
                raise ConfigError("--cluster", "", f"fewer than {want} worker(s) joined "
                                                   f"{spec.describe()} within {spec.timeout_s:g} s") from None

            def threads() -> int:
                workers = client.scheduler_info(n_workers=-1).get("workers", {})
                return max(1, sum(int(w.get("nthreads", 1)) for w in workers.values()))

            yield client.get_executor(pure=False), threads
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
