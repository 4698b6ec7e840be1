"""The vehicle: the Vehicle seam, the JSBSim rotorcraft (FDM adapter, trim) and the point mass."""
