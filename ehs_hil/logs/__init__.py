"""CAN logs: recording (`recording`), reading and decoding (`decode`), replay of a log's
inputs into today's controller (`replay`). Imports physics, control, protocol, scenarios,
session; never the report or the command line."""
