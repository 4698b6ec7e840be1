"""The companion-computer process: link, loop, mission runner, setpoints, log."""
