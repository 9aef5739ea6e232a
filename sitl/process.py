"""Stopping a child process the way PX4 and the service want to be stopped."""
from __future__ import annotations

import signal
import subprocess


def stop_process(proc: subprocess.Popen, grace_s: float) -> int | None:
    """SIGINT (a clean shutdown: the service lands or hands over, PX4 saves its state),
    then SIGKILL after ``grace_s``; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.returncode
