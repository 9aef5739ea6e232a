"""Compiled CasADi functions: C code generated once, compiled with the machine's C compiler,
cached by a hash of the code, loaded at start-up.

An NLP solver evaluates its oracle functions (cost and constraints, their Jacobians, the
Hessian) through CasADi's SX virtual machine unless told otherwise; compiled C does the same
arithmetic several times faster. ``compiled_library`` writes the functions of a built solver
into one C file; the file's SHA-256 (with the CasADi version) names the shared library in the
cache directory, so the same problem compiles once per machine and every later start only
generates the code (a fraction of a second) and loads the library. Without a compiler, or if
compiling fails, it returns None and says why (log): the caller keeps the interpreted path.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

CACHE_ENV = "AGILE_COMPANION_CACHE"


def cache_dir() -> Path:
    """``$AGILE_COMPANION_CACHE``, else ``$XDG_CACHE_HOME/agile-companion``, else
    ``~/.cache/agile-companion``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "agile-companion"


def c_compiler() -> str | None:
    """Path of ``$CC`` (default ``cc``, then ``gcc``, ``clang``), None if there is none."""
    for name in ([os.environ["CC"]] if os.environ.get("CC") else []) + ["cc", "gcc", "clang"]:
        path = shutil.which(name)
        if path:
            return path
    return None


def solver_source(solver: ca.Function, name: str) -> str:
    """C source of ``solver``'s problem function and every oracle function it calls."""
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(solver.oracle())
        for fname in solver.get_function():
            cg.add(solver.get_function(fname))
        cg.generate(tmp + os.sep)
        return (Path(tmp) / f"{name}.c").read_text()


def compiled_library(solver: ca.Function, name: str, directory: Path | None = None,
                     flags: tuple[str, ...] = ("-O1",), timeout_s: float = 600.0) -> Path | None:
    """Shared library with ``solver``'s problem functions (built if not cached), or None
    when no C compiler is present or compilation fails (logged)."""
    cc = c_compiler()
    if cc is None:
        log.warning("no C compiler found ($CC, cc, gcc, clang): the MPC runs interpreted (slower)")
        return None
    source = solver_source(solver, name)
    digest = hashlib.sha256(f"{ca.__version__}\n{' '.join(flags)}\n{source}".encode()).hexdigest()[:20]
    directory = cache_dir() / "casadi" if directory is None else directory
    library = directory / f"{name}-{digest}.so"
    if library.is_file():
        log.info("MPC: compiled functions from %s", library)
        return library
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            c_file, out = Path(tmp) / f"{name}.c", Path(tmp) / library.name
            c_file.write_text(source)
            log.info("MPC: compiling %s with %s (once per problem; cached in %s)", name, cc, directory)
            subprocess.run([cc, *flags, "-fPIC", "-shared", str(c_file), "-o", str(out)],
                           check=True, capture_output=True, timeout=timeout_s)
            # Atomic: a concurrent start sees either no library or a complete one.
            os.replace(out, library)
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", b"") or b""
        log.warning("MPC: compiling failed (%s%s): the MPC runs interpreted (slower)", e,
                    f": {detail.decode(errors='replace')[-300:]}" if detail else "")
        return None
    return library
