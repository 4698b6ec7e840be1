"""visavoid-sim: JSBSim truth, PX4-style autopilot shim, renderer, scenarios, flights."""
