"""JSBSim model data for visavoid's simulator, shipped as package data.

``AIRCRAFT_ROOT`` is the root to hand to ``jsbsim.FGFDMExec``: it holds
``aircraft/<model>/<model>.xml`` plus ``systems/`` and ``engine/``.
"""

from pathlib import Path

AIRCRAFT_ROOT = Path(__file__).resolve().parent
