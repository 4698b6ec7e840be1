"""``visavoid-sim bench PART``: benchmarks of the simulator and of whole flights."""
