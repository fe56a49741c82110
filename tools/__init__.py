"""Command implementations and evaluation tools (info, bench, eval, ...)."""
