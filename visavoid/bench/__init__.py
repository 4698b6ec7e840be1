"""``visavoid bench PART``: benchmarks of the avoidance stack's parts."""
