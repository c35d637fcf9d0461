"""Compile CasADi functions to machine code, cached on disk.

:class:`FunctionCache` turns a ``casadi.Function`` into a compiled one: CasADi's
``CodeGenerator`` writes C (the function and, on request, its derivative functions
under the names CasADi's ``external`` looks for: ``jac_<name>``, ``fwd1_<name>``,
``adj1_<name>``), the system C compiler builds a shared library (``gcc -O2 -shared
-fPIC`` by default) and ``casadi.external`` loads it. Libraries are kept in a cache
folder (argument ``cache_dir``, else the environment variable ``LIONMPC_CACHE_DIR``,
else ``~/.cache/lionmpc/``), under a name that is a SHA-256 hash of the function's
serialization, the derivatives generated, the compiler and its flags and the CasADi
version: a second run loads the library and compiles nothing.

Integrity: every library has a metadata file with the SHA-256 of its bytes; a library
whose bytes do not match (truncated, overwritten) or that does not load is rebuilt.
Writes are atomic (a temporary file in the cache folder, then ``os.replace``), so two
processes compiling the same function at once both end with a valid library.

Without a working C compiler (checked once, up front, by compiling a one-line C file)
:meth:`FunctionCache.compile` returns the function unchanged and records why in
:attr:`FunctionCache.messages` (and the ``lionmpc.codegen`` log): everything still
runs, in CasADi's virtual machine (P2D simulations 2-6x slower, docs/codegen.md).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import casadi as ca

LOG = logging.getLogger("lionmpc.codegen")

#: Environment variable naming the cache folder.
CACHE_ENV = "LIONMPC_CACHE_DIR"
#: Derivative functions that can be generated next to a function, by CasADi's name prefix.
DERIVATIVES = ("jacobian", "forward", "reverse")
#: Default compiler flags (``-O2``: portable; other flags were not measured).
DEFAULT_FLAGS = ("-O2",)
#: Longest compilation allowed [s] before the compiler counts as failed.
COMPILE_TIMEOUT = 600.0


class CompileError(RuntimeError):
    """The C compiler failed on generated code (the message holds its output)."""


def default_cache_dir() -> Path:
    """``$LIONMPC_CACHE_DIR`` if set, else ``~/.cache/lionmpc``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "lionmpc"


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def derivative_functions(f: ca.Function, derivatives: Sequence[str]) -> list[ca.Function]:
    """``f`` and the derivative functions asked for, named as ``casadi.external`` finds
    them: ``jac_<name>`` (``f.jacobian()``), ``fwd1_<name>`` (``f.forward(1)``),
    ``adj1_<name>`` (``f.reverse(1)``)."""
    unknown = [d for d in derivatives if d not in DERIVATIVES]
    if unknown:
        raise ValueError(f"derivatives must be among {DERIVATIVES}, got {unknown}")
    funs = [f]
    if "jacobian" in derivatives:
        funs.append(f.jacobian())
    if "forward" in derivatives:
        funs.append(f.forward(1))
    if "reverse" in derivatives:
        funs.append(f.reverse(1))
    return funs


def generate_c(funs: Sequence[ca.Function], name: str, folder: Path,
               options: dict | None = None) -> Path:
    """Write ``funs`` into one C file ``folder/name.c`` (CasADi ``CodeGenerator``)."""
    cg = ca.CodeGenerator(f"{name}.c", options or {})
    for fun in funs:
        cg.add(fun)
    cg.generate(str(folder) + os.sep)
    return folder / f"{name}.c"


class FunctionCache:
    """Compiled CasADi functions, cached on disk.

    Args:
        cache_dir: folder of the cached libraries (None: :func:`default_cache_dir`).
        compiler: C compiler executable (name on ``PATH`` or a path).
        flags: compiler flags (``-shared -fPIC`` and the output are added).

    Attributes:
        available: a working compiler was found (checked at construction).
        messages: what happened that a user should know (no compiler, rebuilt entries).
        compilations: libraries compiled by this object (a second run with the same
            cache folder compiles 0).
        hits: libraries loaded from the cache without compiling.
    """

    def __init__(self, cache_dir: str | os.PathLike | None = None, compiler: str = "gcc",
                 flags: Sequence[str] = DEFAULT_FLAGS) -> None:
        if not isinstance(compiler, str) or not compiler:
            raise ValueError(f"compiler must be a non-empty string, got {compiler!r}")
        if isinstance(flags, str) or not all(isinstance(f, str) for f in flags):
            raise ValueError(f"flags must be a sequence of strings, got {flags!r}")
        self.cache_dir = Path(cache_dir).expanduser() if cache_dir else default_cache_dir()
        self.compiler = compiler
        self.flags = tuple(flags)
        self.messages: list[str] = []
        self.compilations = 0
        self.hits = 0
        self._compiler_path = shutil.which(compiler)
        self.available = self._check_compiler()

    # ----- compiler -------------------------------------------------------------------------
    def _note(self, msg: str) -> None:
        self.messages.append(msg)
        LOG.warning(msg)

    def _check_compiler(self) -> bool:
        if self._compiler_path is None:
            self._note(f"no C compiler {self.compiler!r} found: CasADi functions run "
                       "uncompiled (slower, same results)")
            return False
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=self.cache_dir) as tmp:
                src = Path(tmp) / "probe.c"
                src.write_text("int lionmpc_probe(void) { return 1; }\n")
                self._run_compiler(src, Path(tmp) / "probe.so")
        except (OSError, CompileError) as err:
            self._note(f"C compiler {self.compiler!r} does not work ({err}): CasADi "
                       "functions run uncompiled (slower, same results)")
            return False
        return True

    def _run_compiler(self, src: Path, out: Path) -> None:
        cmd = [str(self._compiler_path), *self.flags, "-shared", "-fPIC", str(src),
               "-o", str(out), "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True,
                                  timeout=COMPILE_TIMEOUT, check=False)
        except subprocess.TimeoutExpired as err:
            raise CompileError(f"{' '.join(cmd)} took more than {COMPILE_TIMEOUT:g} s"
                               ) from err
        if proc.returncode != 0:
            raise CompileError(f"{' '.join(cmd)} failed ({proc.returncode}): "
                               f"{proc.stderr.strip()[-2000:]}")

    # ----- cache ------------------------------------------------------------------------------
    def key(self, f: ca.Function, derivatives: Sequence[str]) -> str:
        """SHA-256 (hex) of what determines the library: serialization, derivatives,
        compiler, flags, CasADi version."""
        h = hashlib.sha256()
        h.update(f.serialize().encode())
        h.update(json.dumps([sorted(derivatives), self.compiler, list(self.flags),
                             ca.__version__]).encode())
        return h.hexdigest()

    def paths(self, f: ca.Function, derivatives: Sequence[str] = DERIVATIVES
              ) -> tuple[Path, Path]:
        """``(library, metadata)`` paths of ``f`` in the cache."""
        stem = f"{f.name()}_{self.key(f, derivatives)[:24]}"
        return self.cache_dir / f"{stem}.so", self.cache_dir / f"{stem}.json"

    def _valid(self, lib: Path, meta: Path) -> bool:
        try:
            info = json.loads(meta.read_text())
            return bool(lib.is_file() and info.get("sha256") == _sha256(lib))
        except (OSError, ValueError):
            return False

    def _load(self, path: Path, meta: Path, what: str,
              load: Callable[[], ca.Function]) -> ca.Function | None:
        """A cache entry (``path`` with its checksum file ``meta``) loaded by ``load``, or
        None when there is none, or it is corrupted or does not load (noted: rebuilt)."""
        if not (path.exists() or meta.exists()):
            return None
        if not self._valid(path, meta):
            self._note(f"cached {what} {path.name} is corrupted (checksum mismatch or "
                       "missing metadata): rebuilt")
            return None
        try:
            fun = load()
        except RuntimeError as err:
            self._note(f"cached {what} {path.name} does not load ({err}): rebuilt")
            return None
        self.hits += 1
        return fun

    def compile(self, f: ca.Function, derivatives: Sequence[str] = DERIVATIVES
                ) -> ca.Function:
        """``f`` compiled (loaded from the cache, or compiled and stored); ``f`` itself
        when no compiler is available.

        ``derivatives``: which of :data:`DERIVATIVES` to generate in the same library
        (IDAS needs the Jacobian; forward/reverse serve sensitivities and NLPs). Higher
        derivatives of the returned function are taken by CasADi from these (e.g. the
        Jacobian of ``jac_<name>`` is not compiled).
        """
        if not isinstance(f, ca.Function):
            raise TypeError(f"f must be a casadi.Function, got {type(f).__name__}")
        derivatives = tuple(derivatives)
        if not self.available:
            return f
        lib, meta = self.paths(f, derivatives)
        ext = self._load(lib, meta, "library", lambda: ca.external(f.name(), str(lib)))
        if ext is not None:
            return ext
        self._build(f, derivatives, lib, meta)
        return ca.external(f.name(), str(lib))

    def _build(self, f: ca.Function, derivatives: Sequence[str], lib: Path, meta: Path
               ) -> None:
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.cache_dir, prefix=".build-") as tmp:
            src = generate_c(derivative_functions(f, derivatives), lib.stem, Path(tmp))
            unsupported = sorted(set(re.findall(
                r"#error Code generation not supported for (\w+)", src.read_text())))
            if unsupported:
                raise CompileError(f"{f.name()}: CasADi cannot generate C code for "
                                   f"{', '.join(unsupported)} (use e.g. fast_newton)")
            out = Path(tmp) / lib.name
            self._run_compiler(src, out)
            data = out.read_bytes()
        # metadata first (names the checksum of the bytes about to be moved in): a
        # reader in between sees a mismatch and rebuilds, never a wrong library
        info = {"function": f.name(), "sha256": hashlib.sha256(data).hexdigest(),
                "derivatives": list(derivatives), "compiler": self.compiler,
                "flags": list(self.flags), "casadi": ca.__version__,
                "size_bytes": len(data)}
        _atomic_write(meta, json.dumps(info, indent=1).encode())
        _atomic_write(lib, data)
        self.compilations += 1
        LOG.info("compiled %s (%d bytes) into %s", f.name(), len(data), lib)

    # ----- JIT-compiled functions stored serialized -------------------------------------
    def jit_options(self) -> dict:
        """CasADi options that JIT-compile a function (and the functions it derives,
        e.g. IDAS's residual and Jacobian) with this compiler and flags, embedding the
        binary in the function's serialization (``jit_serialize="embed"``)."""
        return {"jit": True, "compiler": "shell", "jit_serialize": "embed",
                "jit_options": {"compiler": str(self._compiler_path), "flags": list(self.flags),
                                "verbose": False}}

    def serialized(self, name: str, key_material: str,
                   build: Callable[[dict], ca.Function]) -> ca.Function:
        """A function built by ``build(options)`` with :meth:`jit_options` merged into
        ``options`` (``{}`` without a compiler), stored serialized with its embedded
        binary and loaded from the cache next time (no compilation).

        ``key_material``: a string that determines the function (e.g. the serialization
        of the uncompiled function and its options); the key adds the compiler, flags
        and CasADi version. Used for integrators (IDAS), whose JIT-compiled internal
        functions ``casadi.external`` cannot provide.
        """
        if not self.available:
            return build({})
        h = hashlib.sha256()
        h.update(key_material.encode())
        h.update(json.dumps([self.compiler, list(self.flags), ca.__version__]).encode())
        stem = f"{name}_{h.hexdigest()[:24]}"
        blob, meta = self.cache_dir / f"{stem}.casadi", self.cache_dir / f"{stem}.json"
        fun = self._load(blob, meta, "function",
                         lambda: ca.Function.deserialize(blob.read_text()))
        if fun is not None:
            return fun
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        try:
            fun = build(self.jit_options())
        except RuntimeError as err:  # CasADi's JIT compilation failed
            self._note(f"JIT compilation of {name} failed ({' '.join(str(err).split())[:300]})"
                       ": it runs uncompiled")
            return build({})
        data = fun.serialize().encode()
        info = {"function": name, "sha256": hashlib.sha256(data).hexdigest(),
                "compiler": self.compiler, "flags": list(self.flags), "casadi": ca.__version__,
                "size_bytes": len(data)}
        _atomic_write(meta, json.dumps(info, indent=1).encode())
        _atomic_write(blob, data)
        self.compilations += 1
        return fun
