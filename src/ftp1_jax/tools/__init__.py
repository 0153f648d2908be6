"""Command-line tools (parity checks against the reference fixtures, parameter counts)."""
