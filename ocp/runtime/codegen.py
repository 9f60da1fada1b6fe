"""Generated C for CasADi functions: compile once, cache by hash, call from Python or time in C.

:func:`compile_function` writes the C code of a CasADi ``Function`` with
``casadi.CodeGenerator``, compiles it with ``gcc -O3`` (no machine-specific
flags, no fused multiply-add contraction: the same trajectories on any x86-64
machine) into a shared library and caches it under ``ocp.runtime.stored.cache_dir()/codegen/``
(private to the user), keyed by a hash of the generated code (which holds every
constant, e.g. the weights of a network), the code of this module, the compiler
flags, the libraries and the machine. The SHA-256 of each library is recorded
when it is built and checked before it is loaded: a library that does not match
(planted, tampered with, truncated) is refused with a one-line note and rebuilt.
It returns ``None``, with a one-line note on stderr, when no C compiler works
or the cache folder cannot be written; callers then keep the CasADi (Python)
path.

Two ways to call the library:

- :func:`external`: ``casadi.external``, a ``Function`` like any other (DM
  arguments; about 15 us per call of overhead on the development machine);
- :class:`CFunction`: ``ctypes`` on preallocated numpy buffers (about 3 us),
  for the per-step calls of a closed-loop simulation.

:func:`time_in_c` generates, compiles and runs a small C program that calls
the function on recorded inputs, carrying chosen outputs into the next call's
inputs, and times each call with ``clock_gettime``: the per-step time without
Python in the loop.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from .atomic import atomic_write
from .stored import cache_dir, code_digest, file_digest, note, private_folder, read_record, write_record

__all__ = ["CFLAGS", "compiler", "compile_function", "external", "CFunction", "time_in_c"]

#: flags of every compilation: no -march=native and no FMA contraction, so that a result computed in
#: generated C is the same bit for bit on every machine of the architecture (issue 20)
CFLAGS = ("-O3", "-ffp-contract=off", "-fPIC")


@lru_cache(maxsize=1)
def compiler() -> str | None:
    """Path of the C compiler (``$CC``, else ``gcc``, else ``cc``) when it compiles a small program, else
    None (with a one-line note on stderr when one was found but does not work, e.g. ``CC=/bin/false``)."""
    name = next((n for n in (os.environ.get("CC"), "gcc", "cc") if n and shutil.which(n)), None)
    if name is None:
        return None
    cc = shutil.which(name)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "probe.c"
        src.write_text("int main(void) { return 0; }\n")
        try:
            _run([cc, str(src), "-o", str(Path(tmp) / "probe")], f"the C compiler {cc}")
        except (OSError, BuildError) as exc:  # a compiler that cannot run, or fails
            why = (exc.headline if isinstance(exc, BuildError)
                   else f"the C compiler {cc} cannot run: {exc.strerror or exc}")
            note(f"{why}; using the Python path instead of generated C")
            return None
    return cc


def _casadi_dirs() -> tuple[str, str]:
    """(include folder, library folder) of the installed CasADi (its QP solvers' headers and libraries)."""
    return ca.GlobalOptions.getCasadiIncludePath(), ca.GlobalOptions.getCasadiPath()


class BuildError(RuntimeError):
    """A compiler or generated program failed: ``headline`` (one line) and its messages."""

    def __init__(self, headline: str, output: str) -> None:
        super().__init__(f"{headline}:\n{output}" if output else headline)
        self.headline = headline


def _run(cmd: list[str], what: str) -> None:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise BuildError(f"{what} failed (exit {res.returncode}: {' '.join(cmd[:3])} ...)", res.stderr[-2000:])


def _verified(target: Path) -> bool:
    """Whether ``target`` is the file built there: its SHA-256 is the one recorded when it was built
    (``<target>.json``). A mismatch is named in a one-line note."""
    if not target.exists():
        return False
    record = read_record(target.with_name(target.name + ".json"), ("sha256_of_file",))
    try:
        good = record is not None and file_digest(target) == record["sha256_of_file"]
    except OSError:
        good = False
    if not good:
        print(f"warning: {target} is not the file built there (its SHA-256 is not the one recorded when it "
              "was built); refusing to load it, rebuilding it", file=sys.stderr)
    return good


def _build(code: str, name: str, kind: str, libs: Sequence[str], link: Sequence[str]) -> Path | None:
    """Compile ``code`` into ``cache_dir()/codegen/<name>_<hash>/`` (a shared library or a program).

    A file already there is used only when its SHA-256 is the one recorded when it was built; else it is
    rebuilt. None, with a one-line note, without a working compiler, when the folder cannot be used
    (read-only, another user's) or the compilation fails.
    """
    cc = compiler()
    if cc is None:
        return None
    inc, libdir = _casadi_dirs()
    flags = list(CFLAGS) + (["-shared"] if kind == "so" else [])
    key_text = "\n".join([code, code_digest(["ocp/runtime/codegen.py"]), cc, *flags, *libs, *link, platform.machine(),
                          platform.node(), ca.__version__])
    key = hashlib.sha256(key_text.encode()).hexdigest()[:16]
    folder = cache_dir() / "codegen" / f"{name}_{key}"
    target = folder / (f"lib{name}.so" if kind == "so" else name)
    try:
        private_folder(folder.parent)
        private_folder(folder)
        if _verified(target):
            return target
        src = atomic_write(folder / f"{name}.c", lambda p: p.write_text(code))  # not torn by a concurrent build
        fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=".build-")
        os.close(fd)
    except OSError as exc:
        note(f"cannot use the cache folder {folder.parent} for generated C ({exc.strerror or exc}); "
             "using the Python path")
        return None
    tmp = Path(tmp_name)
    cmd = [cc, *flags, f"-I{inc}", str(src), *link, "-o", str(tmp)]
    if libs:
        cmd += [f"-L{libdir}", f"-Wl,-rpath,{libdir}", *[f"-l{lib}" for lib in libs]]
    cmd += ["-lm"]
    try:
        _run(cmd, f"compiling {src}")
        # the digest before the file: a process that finds the new file finds its digest too
        write_record(target.with_name(target.name + ".json"),
                     {"file": target.name, "sha256_of_file": file_digest(tmp)})
        tmp.replace(target)  # atomic: a concurrent build of the same key writes the same file
    except (OSError, BuildError) as exc:
        why = exc.headline if isinstance(exc, BuildError) else f"cannot write {exc.filename}: {exc.strerror or exc}"
        note(f"{why}; using the Python path for {name}")
        return None
    finally:
        tmp.unlink(missing_ok=True)
    return target


def _generate(functions: Sequence[ca.Function], main: str = "") -> str:
    cg = ca.CodeGenerator("generated.c", {"with_header": False, "casadi_real": "double", "casadi_int": "long long int"})
    for f in functions:
        cg.add(f)
    if main:
        cg.add_include("time.h")
        cg.add_include("stdio.h")
        cg.add_include("stdlib.h")
    return _complete_hpipm_options(cg.dump()) + main


_HPIPM_MODE = re.compile(r"^(\s*)p\.hpipm_options\.mode = (\d+);$", re.MULTILINE)


def _complete_hpipm_options(code: str) -> str:
    """Give HPIPM's options in generated code the defaults its CasADi plugin gives them.

    CasADi's code generator for HPIPM fills ``struct d_ocp_qp_ipm_arg`` field by field in a struct on the
    stack, and the HPIPM of the CasADi 3.8 wheel has five fields it does not name (``dual_gap_max``,
    ``lam0_min``, ``t0_min``, ``t0_init``, ``update_fact_exit``): they hold whatever the stack held, and a QP
    that the plugin solves ends in generated code as failed (``tests/test_codegen.py``).
    The plugin copies a whole struct set by ``d_ocp_qp_ipm_arg_set_default(mode, ...)``; the same call,
    inserted before the generated assignments of each HPIPM block, makes both pass HPIPM the same options.
    """
    out, pos = [], 0
    for m in _HPIPM_MODE.finditer(code):
        first = code.rfind("p.hpipm_options.mu0 =", pos, m.start())
        if first < 0:
            continue
        line = code.rfind("\n", 0, first) + 1
        out += [code[pos:line], f"{m.group(1)}d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) {m.group(2)}, "
                "&p.hpipm_options);\n"]
        pos = line
    return "".join(out) + code[pos:]


def compile_function(f: ca.Function, libs: Sequence[str] = ()) -> Path | None:
    """Shared library of ``f`` (generated C, ``gcc -O3``), cached by hash; None without a C compiler.

    Parameters
    ----------
    f : the CasADi function (SX or MX; QP solvers inside it need their ``libs``)
    libs : libraries of the CasADi installation to link, e.g. ``("daqp",)``
    """
    return _build(_generate([f]), f.name(), "so", libs, ())


def external(f: ca.Function, libs: Sequence[str] = ()) -> ca.Function | None:
    """``casadi.external`` of the compiled ``f`` (same name, inputs and outputs), or None without a compiler."""
    so = compile_function(f, libs)
    return None if so is None else ca.external(f.name(), str(so))


class CFunction:
    """A compiled CasADi function called through ``ctypes`` on preallocated buffers.

    ``inputs[i]`` and ``outputs[i]`` are float64 numpy vectors of ``f.nnz_in(i)`` /
    ``f.nnz_out(i)`` entries (dense inputs only): write the inputs in place, call, read
    the outputs.
    """

    def __init__(self, f: ca.Function, so: Path):
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"input {f.name_in(i)!r} of {f.name()!r} is sparse; CFunction needs dense inputs")
        self.name = f.name()
        self._lib = ctypes.CDLL(str(so))
        fn = getattr(self._lib, self.name)
        fn.restype = ctypes.c_int
        sz = [ctypes.c_longlong() for _ in range(4)]
        getattr(self._lib, f"{self.name}_work")(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sz)
        for hook in ("incref", "checkout"):
            getattr(self._lib, f"{self.name}_{hook}").restype = ctypes.c_int
        getattr(self._lib, f"{self.name}_incref")()
        self._mem = ctypes.c_int(getattr(self._lib, f"{self.name}_checkout")())
        self.inputs = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.outputs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._arg = (ctypes.c_void_p * n_arg)()
        self._res = (ctypes.c_void_p * n_res)()
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        for i, a in enumerate(self.inputs):  # the buffers stay put: the pointers are set once
            self._arg[i] = a.ctypes.data
        for i, r in enumerate(self.outputs):
            self._res[i] = r.ctypes.data
        self._fn = fn
        self._call_args = (self._arg, self._res, self._iw.ctypes.data_as(ctypes.c_void_p),
                           self._w.ctypes.data_as(ctypes.c_void_p), self._mem)

    def __call__(self) -> int:
        """Evaluate on the current input buffers; the C function's return code (0: success)."""
        return self._fn(*self._call_args)


_MAIN = r"""
/* timing driver: calls FN on recorded inputs, carrying outputs into inputs, times each call */
int main(int argc, char** argv) {
  long long n_arg, n_res, n_iw, n_w;
  FN_work(&n_arg, &n_res, &n_iw, &n_w);
  FILE* fi = fopen(argv[1], "rb"); FILE* fo = fopen(argv[2], "wb");
  long long steps = atoll(argv[3]);
  static const long long nnz_in[] = {NNZ_IN}, nnz_out[] = {NNZ_OUT}, carry[] = {CARRY};
  static const int n_in = N_IN, n_out = N_OUT, n_carry = N_CARRY;
  const double** arg = malloc(sizeof(double*) * (n_arg > n_in ? n_arg : n_in));
  double** res = malloc(sizeof(double*) * (n_res > n_out ? n_res : n_out));
  double* buf_in[N_IN]; double* buf_out[N_OUT];
  long long* iw = malloc(sizeof(long long) * (n_iw + 1)); double* w = malloc(sizeof(double) * (n_w + 1));
  for (int i = 0; i < n_in; ++i) { buf_in[i] = calloc(nnz_in[i] + 1, sizeof(double)); arg[i] = buf_in[i]; }
  for (int i = 0; i < n_out; ++i) { buf_out[i] = calloc(nnz_out[i] + 1, sizeof(double)); res[i] = buf_out[i]; }
  /* the initial value of every input comes first in the file, then per step the inputs not carried */
  for (int i = 0; i < n_in; ++i) if (fread(buf_in[i], sizeof(double), nnz_in[i], fi) != (size_t)nnz_in[i]) return 2;
  FN_incref(); int mem = FN_checkout();
  struct timespec t0, t1;
  for (long long t = 0; t < steps; ++t) {
    if (t > 0) for (int i = 0; i < n_in; ++i) {
      int carried = 0;
      for (int c = 0; c < n_carry; ++c) if (carry[2 * c + 1] == i) carried = 1;
      if (!carried && fread(buf_in[i], sizeof(double), nnz_in[i], fi) != (size_t)nnz_in[i]) return 3;
    }
    clock_gettime(CLOCK_MONOTONIC, &t0);
    FN(arg, res, iw, w, mem);
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double dt = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    fwrite(&dt, sizeof(double), 1, fo);
    for (int c = 0; c < n_carry; ++c) {
      int o = (int)carry[2 * c], i = (int)carry[2 * c + 1];
      for (long long k = 0; k < nnz_in[i]; ++k) buf_in[i][k] = buf_out[o][k];
    }
  }
  fclose(fi); fclose(fo);
  return 0;
}
"""


def time_in_c(f: ca.Function, initial: Sequence[np.ndarray], per_step: Sequence[Sequence[np.ndarray]],
              carry: Sequence[tuple[int, int]] = (), libs: Sequence[str] = ()) -> np.ndarray | None:
    """Seconds per call of ``f`` in a generated C program (no Python in the loop); None without a compiler.

    Parameters
    ----------
    f : the function (dense inputs)
    initial : the value of every input at the first call
    per_step : for each later call, the values of the inputs that are not carried, in input order
    carry : ``(output index, input index)`` pairs: that output becomes that input of the next call
    libs : as for :func:`compile_function`

    Returns
    -------
    (1 + len(per_step),) wall time of each call, s (``CLOCK_MONOTONIC``)
    """
    carried = {i for _, i in carry}
    flat_carry = [k for pair in carry for k in pair] or [0]
    main = (_MAIN.replace("FN", f.name())
            .replace("NNZ_IN", ", ".join(str(f.nnz_in(i)) for i in range(f.n_in())))
            .replace("NNZ_OUT", ", ".join(str(f.nnz_out(i)) for i in range(f.n_out())))
            .replace("N_CARRY", str(len(carry))).replace("CARRY", ", ".join(map(str, flat_carry)))
            .replace("N_IN", str(f.n_in())).replace("N_OUT", str(f.n_out())))
    exe = _build(_generate([f], main), f"{f.name()}_timing", "exe", libs, ())
    if exe is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        fin, fout = Path(tmp) / "in.bin", Path(tmp) / "out.bin"
        with open(fin, "wb") as fh:
            for i, a in enumerate(initial):
                np.asarray(a, dtype=np.float64).reshape(f.nnz_in(i)).tofile(fh)
            for row in per_step:
                free = [i for i in range(f.n_in()) if i not in carried]
                for i, a in zip(free, row):
                    np.asarray(a, dtype=np.float64).reshape(f.nnz_in(i)).tofile(fh)
        _run([str(exe), str(fin), str(fout), str(1 + len(per_step))], f"timing program {exe}")
        return np.fromfile(fout, dtype=np.float64)
