"""What a campaign runs on a dask.distributed worker (sim/campaign/executors.py).

- :func:`fly_flight_task`: one flight, the task the campaign submits;
- :func:`interrupt_worker_flights`, :func:`worker_flights_flying`: run on every worker by
  ``client.run`` when a campaign with its own LocalCluster is stopped, to stop the
  flights flying there as interrupted (as a local campaign's are) and to wait for them;
- :class:`CampaignStopsItsFlights`: a worker plugin for that LocalCluster, whose workers
  are the campaign's processes. A terminal's Ctrl-C or a batch system's SIGTERM reaches
  the campaign's whole process group; without the plugin it killed each worker with its
  flight, counted as a dead worker's attempt (using up the flight's retry). With it, a
  worker that gets one stops its flights as interrupted and lives on for the campaign
  to ask it when they have stopped. The worker catches the signals, it does not ignore
  them: an ignored signal would stay ignored in the ``fly``, simulator and companion
  processes it starts (an exec keeps SIG_IGN, it resets a handler), and a cancelled
  ``fly`` would then shrug off its SIGTERM until the SIGKILL 10 s later.

A ``--scheduler``'s workers are not the campaign's: neither that plugin nor the
interruption on close is used on them. Every cluster's workers get
:class:`FlightsStopWithTheirWorker`: a worker closes itself when it loses its scheduler
(distributed then waits 30 s for its running tasks, and its process exits with any
flight still flying, a dead worker's attempt that used up the flight's retry on
``--resume``). With the plugin the closing worker gives its flights CLOSE_GRACE_S to
finish and record their results, then stops the rest as interrupted.
"""

from __future__ import annotations

import asyncio
import signal
import threading
import time

from distributed.core import Status
from distributed.diagnostics.plugin import WorkerPlugin

from sim.campaign.executors import POLL_S, TERMINATE_GRACE_S, FlightSpec, fly_flight

#: what a terminal's Ctrl-C, or a batch system stopping a job, sends a process group
GROUP_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

#: how long distributed's Worker.close waits for the tasks still running (its default
#: ``timeout``, wall s); then the process exits and a flight still flying dies with it
WORKER_CLOSE_WAIT_S = 30.0
#: a closing worker's flights have this long to finish before they are stopped (wall s):
#: a stopped fly then takes up to TERMINATE_GRACE_S, and a few seconds are left for its
#: SIGKILL and the interrupted record, within WORKER_CLOSE_WAIT_S
CLOSE_GRACE_S = WORKER_CLOSE_WAIT_S - TERMINATE_GRACE_S - 5.0

#: set on this worker to stop its flights (:func:`interrupt_worker_flights`)
_cancel = threading.Event()
_flying = 0
_flying_lock = threading.Lock()


def fly_flight_task(spec: FlightSpec) -> dict | None:
    """:func:`~sim.campaign.executors.fly_flight` as a dask task: stopped (None, the
    attempt recorded as interrupted) by :func:`interrupt_worker_flights` on its worker,
    and counted while it flies (:func:`worker_flights_flying`)."""
    global _flying
    with _flying_lock:
        _flying += 1
    try:
        return fly_flight(spec, _cancel)
    finally:
        with _flying_lock:
            _flying -= 1


def interrupt_worker_flights() -> None:
    """On a worker (``client.run``): stop the flights flying here, as a Ctrl-C stops a
    local campaign's; tasks that start later return None at once."""
    _cancel.set()


def worker_flights_flying() -> int:
    """On a worker (``client.run``): how many :func:`fly_flight_task` run here now."""
    return _flying


def worker_flights_stopped() -> bool:
    """On a worker (``client.run``): whether its flights were told to stop."""
    return _cancel.is_set()


def _stop_flights_here(signum: int, _frame) -> None:
    interrupt_worker_flights()


class CampaignStopsItsFlights(WorkerPlugin):
    """On each worker of the campaign's own LocalCluster, restarted ones too: a
    GROUP_STOP_SIGNALS signal stops the flights flying here (module doc), not the
    worker. A nanny stops its worker through a queue and then SIGKILL, never SIGTERM,
    so closing the cluster is unchanged."""

    name = "visavoid-campaign-stops-its-flights"

    def setup(self, worker) -> None:
        """Runs on the worker's event loop, its main thread (where signals are set)."""
        if threading.current_thread() is threading.main_thread():
            for s in GROUP_STOP_SIGNALS:
                signal.signal(s, _stop_flights_here)


class FlightsStopWithTheirWorker(WorkerPlugin):
    """On every worker of a campaign's cluster (module doc): a worker that closes (its
    scheduler lost, or stopped by its owner) lets its flights finish within
    CLOSE_GRACE_S, then stops the rest as interrupted, so that ``--resume`` flies them
    again without counting a dead worker's attempt. A plugin of the same name registered
    again (another campaign on the same cluster) removes this one from a running worker:
    that is not a close, and its flights fly on."""

    name = "visavoid-flights-stop-with-their-worker"

    async def teardown(self, worker) -> None:
        """Runs on the worker's event loop as it closes, before its tasks are waited for."""
        if getattr(worker, "status", None) != Status.closing:
            return
        deadline = time.monotonic() + CLOSE_GRACE_S
        while worker_flights_flying() and time.monotonic() < deadline:
            await asyncio.sleep(POLL_S)
        interrupt_worker_flights()
