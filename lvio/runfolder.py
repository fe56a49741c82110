"""Run folders: one directory per run holding its outputs and the effective config."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from lvio.config import write_config


def make_run_dir(out: str | Path | None, prefix: str = "run", base: str | Path = "runs") -> Path:
    """``out`` if given (created), else ``runs/<prefix>-YYYYmmdd-HHMMSS`` (suffixed if it exists)."""
    if out is not None:
        path = Path(out)
    else:
        stem = Path(base) / f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}"
        path, i = stem, 1
        while path.exists():
            path, i = Path(f"{stem}-{i}"), i + 1
    path.mkdir(parents=True, exist_ok=True)
    return path


def start_run(out: str | Path | None, cfg: Any, prefix: str = "run") -> Path:
    """Create the run folder and write ``config.yaml`` into it before any work starts."""
    path = make_run_dir(out, prefix)
    write_config(cfg, path / "config.yaml")
    return path
