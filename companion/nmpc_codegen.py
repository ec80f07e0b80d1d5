"""Generated C code for the NMPC: the one place the solver touches files and a compiler.

The NMPC's step Function is written out as C by CasADi, compiled with the system compiler
(``gcc -O2``, linking the daqp QP solver shipped inside the casadi wheel) into a per-machine
cache keyed by the code's hash, and loaded back with ``casadi.external``. Anything that goes
wrong is a :class:`CodegenError`; :class:`companion.nmpc.Nmpc` then stays interpreted.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca


class CodegenError(RuntimeError):
    """The solver could not be generated, compiled or loaded; the message says why."""


def compiler() -> str | None:
    """The C compiler on PATH (gcc, else cc), or None."""
    return shutil.which("gcc") or shutil.which("cc")


def default_cache_dir() -> Path:
    """Where compiled solvers are kept: ``$CONVOY_RELAY_CACHE/nmpc`` or ``~/.cache/...``."""
    base = os.environ.get("CONVOY_RELAY_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "convoy-relay"
    )
    return Path(base) / "nmpc"


def compile_function(fn: ca.Function, cache_dir: Path) -> ca.Function:
    """C code of ``fn`` compiled with gcc -O2 into ``cache_dir`` (keyed by the code's hash,
    so the same problem is compiled once per machine) and loaded back. Raises CodegenError
    with the compiler's message if that fails."""
    cc = compiler()
    if cc is None:
        raise CodegenError("no C compiler on PATH")
    try:
        return _compile(fn, cache_dir, cc)
    except CodegenError:
        raise
    except (OSError, RuntimeError) as exc:
        raise CodegenError(f"generating the solver failed: {exc}") from exc


def _compile(fn: ca.Function, cache_dir: Path, cc: str) -> ca.Function:
    cdir = Path(ca.__file__).resolve().parent
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        src = Path(tmp, f"{fn.name()}.c").read_bytes()
        key = hashlib.sha256(src + str(ca.CasadiMeta.version()).encode()).hexdigest()[:16]
        so = cache_dir / f"{fn.name()}_{key}.so"
        if not so.is_file():
            cache_dir.mkdir(parents=True, exist_ok=True)
            part = so.with_suffix(f".{os.getpid()}.part")
            cmd = [cc, "-O2", "-fPIC", "-shared", str(Path(tmp, f"{fn.name()}.c")),
                   f"-I{cdir / 'include'}", f"-L{cdir}", "-l:libdaqpstat.a", "-lm", "-o", str(part)]
            try:
                res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
            except (OSError, subprocess.SubprocessError) as exc:
                raise CodegenError(f"running {cc} failed: {exc}") from exc
            if res.returncode != 0:
                raise CodegenError(f"compiling the NMPC failed: {res.stderr.strip()[-400:]}")
            part.replace(so)
    try:
        return ca.external(fn.name(), str(so))
    except RuntimeError as exc:
        raise CodegenError(f"loading {so} failed: {exc}") from exc
