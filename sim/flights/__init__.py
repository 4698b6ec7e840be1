"""Flights: the serve runtime and lockstep, fly, warm workers, metrics, report, golden, faults."""
