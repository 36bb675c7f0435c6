"""Command-line tools around the engine (python -m d3fields.tools ...)."""
