"""Logging of uwbench's local Dask workers: imported by each worker process as it starts (it imports
distributed, which every worker has loaded by then; bench.runtime.executor, imported by the client before it
needs a cluster, does not).

A worker whose cluster is closing can log "Failed to communicate with scheduler during heartbeat"
with a traceback (a heartbeat that was under way when the worker closed its connections; Dask's
GitHub issue dask/distributed#7105; seen here on 2 of some 60 closes, both while `uwbench bench sweep` ran): an error
printed after a sweep that succeeded. A failed heartbeat of a worker that is still running is left
as it is: that one means the scheduler went away.
"""

from __future__ import annotations

import logging

from distributed.core import Status
from distributed.diagnostics.plugin import WorkerPlugin

HEARTBEAT_FAILED = "Failed to communicate with scheduler during heartbeat"
CLOSING = frozenset({Status.closing, Status.closing_gracefully, Status.closed})


class ClosingHeartbeatFilter(logging.Filter):
    """Drops the failed-heartbeat record of ``worker`` once it is closing; every other record passes."""

    def __init__(self, worker):
        super().__init__()
        self.worker = worker

    def filter(self, record: logging.LogRecord) -> bool:
        return not (record.getMessage().startswith(HEARTBEAT_FAILED) and self.worker.status in CLOSING)


class QuietClose(WorkerPlugin):
    """Installs ClosingHeartbeatFilter on the worker's logger. It is not removed at teardown: Dask
    tears plugins down at the start of a worker's close, before that heartbeat fails."""

    name = "uwbench-quiet-close"

    def setup(self, worker):
        logging.getLogger("distributed.worker").addFilter(ClosingHeartbeatFilter(worker))
