"""Generate C for a CasADi Function once, compile it with gcc into a cache directory, load it back.

Generic (the control law of :mod:`offboard.control` and the bridge's plant step both use it). The library is
keyed by a hash of the generated source, so a changed function builds a new library and an unchanged one is
reused across processes. Without a compiler (or when the build fails) the interpreted
Function is used instead; :func:`compile_function` says which one it returned.

The symbolic graphs themselves take tens of milliseconds each to build (the law (82): 35 ms, the lead of the
quadrotor's inner loop: 0.14 s) and a few to load: :func:`stored` keeps a builder's Function in the same directory,
in CasADi's serialization, under a hash of the project's sources (any edit builds afresh).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import ParamSpec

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


Params = ParamSpec("Params")
PACKAGES = ("offboard", "sim_bridge")  # whose sources every Function built here depends on


@functools.lru_cache(maxsize=1)
def source_key() -> str:
    """A hash of the project's Python sources (every module of :data:`PACKAGES`) and CasADi's version."""
    digest = hashlib.sha256(ca.CasadiMeta.version().encode())
    for package in PACKAGES:
        root = Path(__file__).resolve().parents[2] / package
        for path in sorted(root.rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


_STORED_TAGS: dict[int, tuple[ca.Function, str]] = {}  # a stored Function's tag by its identity (kept alive here)


def stored(build: Callable[Params, ca.Function]) -> Callable[Params, ca.Function]:
    """``build`` (a function of hashable arguments that returns a CasADi Function), its result kept in the cache
    directory by its name, its arguments and :func:`source_key`: loaded from there when it is, else built and saved
    (atomically: concurrent builders never see half a file; a file that does not load is built again)."""

    @functools.wraps(build)
    def load_or_build(*args: Params.args, **kwargs: Params.kwargs) -> ca.Function:
        call = repr((build.__module__, build.__qualname__, args, sorted(kwargs.items())))
        tag = hashlib.sha256(f"{source_key()} {call}".encode()).hexdigest()[:16]
        path = cache_dir() / f"{build.__name__}_{tag}.casadi"
        function = _load(path)
        if function is None:
            function = _build_and_save(build(*args, **kwargs), path)
        _STORED_TAGS[id(function)] = (function, tag)
        return function

    return load_or_build


def _load(path: Path) -> ca.Function | None:
    """The Function saved at path, or None (none there, or damaged: a disk that filled up)."""
    if not path.exists():
        return None
    try:
        return ca.Function.load(str(path))
    except RuntimeError:
        return None


def _build_and_save(function: ca.Function, path: Path) -> ca.Function:
    """function, saved at path where the cache can be written."""
    staged = path.with_name(f".{path.name}.{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        function.save(str(staged))
        os.replace(staged, path)
    except (OSError, RuntimeError):  # a cache that cannot be written: built in every process
        with contextlib.suppress(OSError):
            staged.unlink(missing_ok=True)
    return function


def build_library(function: ca.Function, directory: Path | None = None, tag: str | None = None) -> Path:
    """Generate C for ``function``, compile it with -O2 -shared -fPIC and return the library's path
    (reused when a library of the same source is already cached), named by a hash of the C. With a stored
    Function's ``tag`` (see :func:`stored`), a link of that name finds the library without generating the C.
    Raises CompileError."""
    cc = compiler()
    if cc is None:
        raise CompileError("no C compiler on the PATH")
    directory = directory or cache_dir()
    alias = None if tag is None else directory / f"{function.name()}_{tag}.so"
    if alias is not None and alias.exists():
        return alias
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / f"{function.name()}.c"
        generator = ca.CodeGenerator(source.name, {"with_header": False})
        generator.add(function)
        generator.generate(tmp + os.sep)
        digest = hashlib.sha256(source.read_bytes()).hexdigest()[:16]
        library = directory / f"{function.name()}_{digest}.so"
        if library.exists():
            return _linked(library, alias)
        directory.mkdir(parents=True, exist_ok=True)
        partial = Path(tmp) / library.name
        result = subprocess.run([cc, "-O2", "-shared", "-fPIC", str(source), "-o", str(partial), "-lm"],
                                capture_output=True, text=True, check=False)
        if result.returncode != 0:
            raise CompileError(f"{cc} failed: {result.stderr.strip()[:500]}")
        staged = directory / f".{library.name}.{os.getpid()}"
        shutil.copyfile(partial, staged)
        os.replace(staged, library)                 # atomic: concurrent builders never see half a file
    return _linked(library, alias)


def _linked(library: Path, alias: Path | None) -> Path:
    """library, with alias made a symbolic link to it (atomically; where links cannot be made, none is)."""
    if alias is not None:
        staged = alias.with_name(f".{alias.name}.{os.getpid()}")
        try:
            staged.unlink(missing_ok=True)
            os.symlink(library.name, staged)
            os.replace(staged, alias)
        except OSError:
            with contextlib.suppress(OSError):
                staged.unlink(missing_ok=True)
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
    stored_as = _STORED_TAGS.get(id(function))
    try:
        library = build_library(function, directory, None if stored_as is None else stored_as[1])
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
