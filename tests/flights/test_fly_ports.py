"""fly picks free ports, but another flight may take one before its processes bind it.

Seen once in a 1,000-flight campaign with three campaigns on the machine: the simulator
could not bind its offboard port ("Address already in use") and the flight was scored a
failure with no metrics. Now both processes are stopped and started again on new ports.
The test hands fly a port held by a socket of its own for the simulator's first start.
"""

from __future__ import annotations

import json
import socket

import sim.flights.fly as fly


def test_a_taken_port_starts_the_flight_again_on_new_ones(tmp_path, monkeypatch, capsys):
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    held.bind(("127.0.0.1", 0))
    taken = held.getsockname()[1]
    picks = {"n": 0}
    real = fly.free_udp_port

    def pick() -> int:
        picks["n"] += 1
        return taken if picks["n"] == 1 else real()  # the first pick is the simulator's port

    monkeypatch.setattr(fly, "free_udp_port", pick)
    out = tmp_path / "run"
    try:
        rc = fly.main(["paper", "--vehicle-model", "point_mass", "--no-report", "--out", str(out)])
    finally:
        held.close()
    said = capsys.readouterr().out
    assert "a port was taken; starting again (2)" in said, said[-2000:]
    assert picks["n"] == 6  # three ports, twice
    m = json.loads((out / "metrics.json").read_text())
    assert m["mission_completed"] is True and rc in (0, 1), m.get("criteria")
    assert min(m["min_separation_m"]) > 0.0
