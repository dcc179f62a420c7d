"""Command-line entry points behind the thin `bin/` scripts."""
