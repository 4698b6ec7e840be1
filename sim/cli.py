"""``visavoid-sim``: one console script, one subcommand per job.

Each subcommand lives in its own module with a ``main(argv) -> int``; this file only
dispatches (:func:`mavlink_bridge.cli.dispatch`), so the import cost of one job is not
paid by another.
"""

from __future__ import annotations

import sys

from mavlink_bridge.cli import dispatch

COMMANDS = {
    "serve": ("sim.flights.serve", "run JSBSim and the PX4-style autopilot shim for a scenario"),
    "render": ("sim.camera.render_cli", "write camera frames of a scenario at given times"),
    "fly": ("sim.flights.fly", "fly a scenario end to end with the companion; write logs + report"),
    "campaign": ("sim.campaign.run", "fly scenarios x seeds; one verdict, a summary page"),
    "layouts": ("sim.scenarios.layouts", "write random obstacle layouts on a scenario's route"),
    "turn": ("sim.scenarios.turn", "write a scenario and its mission turned about the vertical"),
    "golden": ("sim.flights.golden", "compare a flight's figures with its checked-in reference"),
    "bench": ("sim.bench.cli", "benchmarks of the simulator's parts"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch ``visavoid-sim COMMAND ...``; returns the process exit code."""
    return dispatch("visavoid-sim", COMMANDS, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    sys.exit(main())
