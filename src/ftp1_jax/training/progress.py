"""A small progress bar with ETA on stderr (no tqdm): redraws in place on a terminal, else prints lines."""

from __future__ import annotations

import sys
import time
from typing import TextIO


def format_seconds(seconds: float) -> str:
    """12345.6 -> '3:25:45'."""
    seconds = max(int(seconds), 0)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class ProgressBar:
    """`update(step, text)` shows `[####....] step/total  elapsed<eta  text`."""

    def __init__(self, start: int, total: int, stream: TextIO | None = None, width: int = 24):
        self.start, self.total, self.width = start, total, width
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def render(self, step: int, text: str = "") -> str:
        done = (step - self.start) / max(self.total - self.start, 1)
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / done * (1 - done) if done > 0 else float("nan")
        filled = round(self.width * (step / max(self.total, 1)))
        bar = "#" * filled + "." * (self.width - filled)
        eta_text = format_seconds(eta) if eta == eta else "?"
        return f"[{bar}] {step}/{self.total} {format_seconds(elapsed)}<{eta_text} {text}".rstrip()

    def update(self, step: int, text: str = "") -> None:
        line = self.render(step, text)
        if self.tty:
            self.stream.write("\r\033[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
