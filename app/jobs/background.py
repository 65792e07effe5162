"""The embedded worker: when no ``procab worker`` runs (the default with SQLite), the API process starts
one in the background to run what it queued. It is a separate process (training is CPU-heavy and must
not stall the API) that exits once the queue is empty; a second one is not started while it lives.
Several running at once would still be safe: each job is claimed exactly once."""

from __future__ import annotations

import subprocess
import sys
import threading

from app.settings import Settings

_lock = threading.Lock()
_process: subprocess.Popen[bytes] | None = None


def ensure_worker(settings: Settings, database_url: str) -> bool:
    """Start a background ``procab worker --once`` unless this process's last one still runs; True if
    one was started."""
    global _process
    with _lock:
        if _process is not None and _process.poll() is None:
            return False
        command = [
            sys.executable,
            "-c",
            "from app.cli import main; main()",
            "--data-dir",
            str(settings.data_dir),
            "--database",
            database_url,
            "worker",
            "--once",
            "--poll",
            "0.5",
        ]
        _process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return True


def stop_worker() -> None:
    """Wait for the background worker (tests, shutdown)."""
    with _lock:
        if _process is not None:
            _process.wait()
