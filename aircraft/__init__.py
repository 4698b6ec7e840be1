"""JSBSim model data for visavoid's simulator, shipped as package data.

``AIRCRAFT_ROOT`` is the root to hand to ``jsbsim.FGFDMExec``: it holds
``<model>/<model>.xml`` (``gtmax/gtmax.xml``), so the adapter (``sim.vehicle.fdm``) sets
JSBSim's aircraft path to ``.`` and its ``systems``/``engine`` paths below it.
"""

from pathlib import Path

AIRCRAFT_ROOT = Path(__file__).resolve().parent
