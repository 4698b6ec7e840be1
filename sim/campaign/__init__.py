"""Campaigns: many flights, one verdict; plan, executors, progress and statistics."""
