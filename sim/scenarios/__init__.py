"""Scenarios: the TOML schema, the checked-in scenario files, layout generators, turning."""
