"""The real PX4 SITL with its SIH quadrotor as a child process (``../shared/px4-sitl``).

PX4 wants a writable working directory (parameters, dataman, logs) and takes its read-only
``etc`` as the rootfs argument. Its start-up script runs the modules through ``px4-NAME``
client links found on ``PATH`` beside the binary; a copied build may hold those links as
plain files (``px4-param`` then fails with "Permission denied" and PX4 never starts), so
each run gets its own ``bin`` of symbolic links to the one binary inside the working
directory. Instance ``i`` (``-i``) moves every UDP port by ``i``; ``free_instance`` picks one
whose ports nobody holds, so runs can share a machine. Everything stays on 127.0.0.1
(PX4 SITL binds MAVLink to localhost by default).
"""
from __future__ import annotations

import os
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from .process import stop_process

READY_LINE = "Ready for takeoff"
"""What PX4's commander prints once its preflight checks pass (EKF2 settled)."""

MAX_INSTANCE = 9
"""From instance 10 on PX4 sends every offboard link to one port (px4-rc.mavlink)."""


class Px4NotFound(FileNotFoundError):
    """The PX4 SITL files are not where they were looked for; the message names the path."""


@dataclass(frozen=True)
class Px4Ports:
    """UDP ports of one PX4 SITL instance (etc/init.d-posix/px4-rc.mavlink)."""

    instance: int

    @property
    def offboard_local(self) -> int:
        return 14580 + self.instance

    @property
    def offboard_remote(self) -> int:
        """Where PX4 sends the onboard (companion) link: the service listens here."""
        return 14540 + self.instance

    @property
    def gcs_local(self) -> int:
        return 18570 + self.instance

    @property
    def display_local(self) -> int:
        return 19450 + self.instance

    @property
    def display_remote(self) -> int:
        """Where PX4 sends the sihsim display link (HIL_STATE_QUATERNION truth)."""
        return 19410 + self.instance

    @property
    def bound(self) -> tuple[int, ...]:
        """Ports PX4 binds itself, and the two it sends to that a run must own."""
        i = self.instance
        return (self.offboard_local, self.gcs_local, self.display_local, 14280 + i, 13030 + i,
                self.offboard_remote, self.display_remote)


def px4_files(directory: str | Path) -> tuple[Path, Path]:
    """``(binary, etc)`` of a PX4 SITL build in ``directory``; ``Px4NotFound`` naming the
    first missing path."""
    directory = Path(directory)
    binary, etc = directory / "bin" / "px4", directory / "etc"
    for path in (binary, etc / "init.d-posix" / "rcS"):
        if not path.is_file():
            raise Px4NotFound(f"PX4 SITL not found: {path} does not exist")
    if not os.access(binary, os.X_OK):
        raise Px4NotFound(f"PX4 SITL not found: {binary} is not executable")
    return binary, etc


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_instance() -> int:
    """The lowest PX4 instance whose UDP ports are all free on 127.0.0.1."""
    for i in range(MAX_INSTANCE + 1):
        if all(_udp_free(p) for p in Px4Ports(i).bound):
            return i
    raise RuntimeError(f"no PX4 SITL instance 0..{MAX_INSTANCE} has its UDP ports free")


def _link_bin(source_bin: Path, binary: Path, target: Path) -> None:
    """``target`` with ``px4`` → the binary and every ``px4-NAME`` → ``px4``."""
    if target.exists():
        return
    target.mkdir(parents=True)
    (target / "px4").symlink_to(binary.resolve())
    for entry in source_bin.iterdir():
        name = entry.name
        if name == "px4":
            continue
        # Module clients are links to px4 (or files holding that name); scripts stay themselves.
        is_client = name.startswith("px4-") and not name.endswith(".sh")
        (target / name).symlink_to("px4" if is_client else entry.resolve())


class Px4Sitl:
    """One PX4 SITL + SIH process in ``workdir`` (created, writable), output in ``log``.

    ``params``: PX4 parameters set before the flight. Some (IMU_INTEG_RATE) act only from
    the next boot, so PX4 is booted once to set and save them, then booted again."""

    def __init__(self, directory: str | Path, workdir: str | Path, instance: int | None = None,
                 params: dict[str, float] | None = None) -> None:
        self.binary, self.etc = px4_files(directory)
        self.workdir = Path(workdir)
        self.ports = Px4Ports(free_instance() if instance is None else instance)
        self.params = dict(params or {})
        self.log = self.workdir / "px4.log"
        self.proc: subprocess.Popen | None = None
        self._bin = self.workdir / "bin"

    def start(self, timeout: float = 60.0) -> None:
        """Boot PX4 (twice with ``params``); returns at once, ``wait_ready`` waits."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        _link_bin(self.binary.parent, self.binary, self._bin)
        if self.params:
            self._boot()
            self.wait_ready(timeout)
            for name, value in self.params.items():
                self.shell("param", "set", name, str(value))
            # Saved now: PX4's own autosave is deferred and a stop right after loses it.
            self.shell("param", "save")
            self.stop()
        self._boot()

    def shell(self, *command: str) -> str:
        """A PX4 shell command (``px4-param show X`` ...) against this instance; its output."""
        done = subprocess.run([str(self._bin / f"px4-{command[0]}"), "--instance", str(self.ports.instance),
                               *command[1:]], cwd=self.workdir, capture_output=True, text=True, timeout=10.0)
        if done.returncode != 0:
            raise RuntimeError(f"PX4 command {' '.join(command)!r} failed: {done.stdout.strip()} {done.stderr.strip()}")
        return done.stdout

    def _boot(self) -> None:
        env = {**os.environ, "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
               "PATH": f"{self._bin}{os.pathsep}{os.environ.get('PATH', '')}"}
        self._log_start = self.log.stat().st_size if self.log.exists() else 0
        with self.log.open("ab") as out:
            self.proc = subprocess.Popen(
                [str(self._bin / "px4"), "-i", str(self.ports.instance), "-d", str(self.etc), "-w", str(self.workdir)],
                cwd=self.workdir, env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                start_new_session=True)

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Until PX4 prints ``READY_LINE``; RuntimeError if it exits first, TimeoutError."""
        deadline = time.monotonic() + timeout
        while True:
            with self.log.open("rb") as f:
                f.seek(self._log_start)
                if READY_LINE.encode() in f.read():
                    return
            if self.proc.poll() is not None:
                raise RuntimeError(f"PX4 exited with {self.proc.returncode} before it was ready; see {self.log}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"PX4 not ready after {timeout:.0f} s; see {self.log}")
            time.sleep(0.1)

    def stop(self, grace_s: float = 2.0) -> int | None:
        """SIGINT, then SIGKILL after ``grace_s`` (PX4's own advice); its exit code."""
        return None if self.proc is None else stop_process(self.proc, grace_s)
