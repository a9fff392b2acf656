"""Generate C for a CasADi Function once, compile it with gcc into a cache directory, load it back.

Generic (the control law of :mod:`offboard.control` and the bridge's plant step both use it). The library is
keyed by a hash of the generated source, so a changed function builds a new library and an unchanged one is
reused across processes. Without a compiler (or when the build fails) the interpreted
Function is used instead; :func:`compile_function` says which one it returned.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import NDArray

CACHE_ENV = "SLUNGLOAD_CACHE_DIR"
# Options of the Functions evaluated once per step (the control sample, the law, the plant's step): common
# subexpressions merged (the same operations on the same operands, fewer of them: the law (82) has 3490
# instructions without, 2896 with, and its C runs ~20% faster; results bit for bit). The pass costs build time in
# every process (the sample's: 17 ms) and grows faster than the graph (the closed loop's Jacobian: 0.55 s), so the
# large Functions evaluated a few hundred times a run go without.
GRAPH_OPTIONS = {"cse": True}


class CompileError(RuntimeError):
    """The C compiler is missing or failed on the generated source."""


def cache_dir() -> Path:
    """Where compiled functions live: $SLUNGLOAD_CACHE_DIR, else $XDG_CACHE_HOME/slungload, else
    ~/.cache/slungload."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "slungload"


def compiler() -> str | None:
    """The C compiler to use ($CC, else gcc), or None when none is on the PATH."""
    return shutil.which(os.environ.get("CC", "gcc"))


def build_library(function: ca.Function, directory: Path | None = None) -> Path:
    """Generate C for ``function``, compile it with -O2 -shared -fPIC and return the library's path
    (reused when a library of the same source is already cached). Raises CompileError."""
    cc = compiler()
    if cc is None:
        raise CompileError("no C compiler on the PATH")
    directory = directory or cache_dir()
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / f"{function.name()}.c"
        generator = ca.CodeGenerator(source.name, {"with_header": False})
        generator.add(function)
        generator.generate(tmp + os.sep)
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:16]
        library = directory / f"{function.name()}_{digest}.so"
        if library.exists():
            return library
        directory.mkdir(parents=True, exist_ok=True)
        partial = Path(tmp) / library.name
        result = subprocess.run([cc, "-O2", "-shared", "-fPIC", str(source), "-o", str(partial), "-lm"],
                                capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise CompileError(f"{cc} failed: {result.stderr.strip()[:500]}")
        staged = directory / f".{library.name}.{os.getpid()}"
        shutil.copyfile(partial, staged)
        os.replace(staged, library)                 # atomic: concurrent builders never see half a file
    return library


# Functions already loaded in this process, by the identity of the Function and the directory: generating the C
# only to hash it takes tens of milliseconds for the law. The Function is kept, so that its identity stays its own.
_LOADED: dict[tuple[int, str], tuple[ca.Function, ca.Function]] = {}


def compile_function(function: ca.Function, directory: Path | None = None) -> tuple[ca.Function, bool]:
    """The compiled ``function`` loaded with casadi.external, or the interpreted one where no compiler
    exists or the build fails; the flag says whether it is compiled. Loaded once per process and directory."""
    key = (id(function), str(directory or cache_dir()))
    if key in _LOADED:
        return _LOADED[key][1], True
    try:
        library = build_library(function, directory)
    except (CompileError, OSError):
        return function, False
    loaded = ca.external(function.name(), str(library))
    _LOADED[key] = (function, loaded)
    return loaded, True


class BufferedFunction:
    """A CasADi Function called through its preallocated buffers: inputs are copied into fixed numpy arrays,
    outputs land in fixed numpy arrays (returned as views, overwritten by the next call). This is the fast
    call path: no argument conversion, no allocation."""

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self.outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        self._buffer, self._trigger = function.buffer()
        for i, arg in enumerate(self.inputs):
            self._buffer.set_arg(i, arg.data)  # type: ignore[call-arg]  # casadi stub: size comes from the buffer
        for i, res in enumerate(self.outputs):
            self._buffer.set_res(i, res.data)  # type: ignore[call-arg]  # casadi stub: size comes from the buffer

    def __call__(self, *args: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """Copy the first len(args) inputs in (the others keep their values), evaluate, return the outputs."""
        for target, value in zip(self.inputs, args):
            target[:] = value
        self._trigger()
        return self.outputs

    def evaluate(self) -> list[NDArray[np.float64]]:
        """Evaluate on what the input buffers hold now (written in place by the caller, e.g. with
        struct.pack_into, cheaper than a copy from a list) and return the outputs."""
        self._trigger()
        return self.outputs
