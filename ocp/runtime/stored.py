"""Stored results: keyed by the code that made them, written with a checksum, read back verified.

Every cache and run folder of the project goes through this module:

- :func:`code_digest` hashes the source files a result depends on (the suite's run key, the
  operating point, the OCP bounds, generated C), so that a changed model never reuses a stale
  result; :func:`module_sources` lists the files of a module and of every project module it imports,
  :func:`module_digest` hashes them;
- :func:`write_record` stores a JSON record with the SHA-256 of its content and :func:`save_npz`
  an ``.npz`` whose SHA-256 it returns (to be kept in the record that points to it), both
  atomically (:mod:`ocp.runtime.atomic`);
- :func:`read_record` and :func:`npz_problem` read them back: a file that is torn, edited by hand,
  planted without its checksum or unreadable is named in a warning (:func:`damaged`) and treated
  as absent, so that the caller recomputes it.

A checksum names accidental damage and hand edits; against another user writing into the cache,
:func:`private_folder` keeps the cache folders private to the user.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import stat
import sys
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from .atomic import atomic_write
from .jsonio import dumps, jsonable

__all__ = ["ROOT", "cache_dir", "PACKAGES", "CHECKSUM", "code_digest", "module_sources", "module_digest", "file_digest", "note", "damaged", "write_record",
           "read_record", "save_npz", "npz_problem", "private_folder"]

#: the repository root: source paths are relative to it
ROOT = Path(__file__).resolve().parents[2]
#: the key of a record's checksum (SHA-256 of the record without it, :func:`_canonical`)
CHECKSUM = "sha256"
#: the project's packages: the imports :func:`module_sources` follows (installed, they sit beside others)
PACKAGES = ("afe", "compare", "ocp", "rpb")
#: the files of a folder that results depend on: code, weights and configurations (not the JSON and
#: markdown records of how a checkpoint was made)
SOURCE_SUFFIXES = (".py", ".safetensors", ".toml")


def cache_dir() -> Path:
    """Cache folder: ``$AFE_CACHE_DIR`` or ``~/.cache/afe-rpb``."""
    return Path(os.environ.get("AFE_CACHE_DIR", Path.home() / ".cache" / "afe-rpb"))


def _files(path: Path) -> Iterator[Path]:
    if path.is_dir():
        for p in sorted(path.rglob("*")):
            if p.suffix in SOURCE_SUFFIXES and "__pycache__" not in p.parts:
                yield p
    elif path.is_file():
        yield path


def code_digest(paths: Iterable[str], root: Path | None = None) -> str:
    """SHA-256 (hex) of the files at ``paths`` (relative to ``root``, default :data:`ROOT`; a folder
    stands for its ``.py``, ``.safetensors`` and ``.toml`` files), names and contents, as they are now."""
    root = ROOT if root is None else Path(root)
    h = hashlib.sha256()
    for p in (f for rel in dict.fromkeys(paths) for f in _files(root / rel)):
        h.update(str(p.relative_to(root)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


#: ``from X import Y`` (Y possibly in parentheses over several lines) and ``import X``, at any indentation
_IMPORT = re.compile(r"^[ \t]*from[ \t]+([.\w]+)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)|^[ \t]*import[ \t]+([^\n]*)", re.M)


@lru_cache(maxsize=16)
def _module_sources(root: Path, module: str) -> tuple[str, ...]:
    seen: dict[str, None] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        base = root.joinpath(*name.split("."))
        path = base / "__init__.py" if base.is_dir() else base.with_suffix(".py")
        if not path.is_file() or str(path.relative_to(root)) in seen:
            continue
        seen[str(path.relative_to(root))] = None
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        # a text scan, not ast (10 times faster): an import-like line in a docstring only adds a file
        for origin, names, plain in _IMPORT.findall(path.read_text()):
            if plain:
                todo += [n.split()[0] for n in plain.split("#")[0].split(",") if n.strip()]
                continue
            level = len(origin) - len(origin.lstrip("."))
            parts = package.split(".")
            target = ".".join(filter(None, [*(parts[:len(parts) - level + 1] if level else []), origin.lstrip(".")]))
            listed = names.split("#")[0].strip("()")
            todo += [target, *(f"{target}.{n.split()[0]}" for n in re.split(r"[,\s]*\n[\s,]*|,", listed)
                               if n.strip() and not n.strip().startswith("#"))]  # `from . import x`
        todo = [t for t in todo if t.split(".")[0] in PACKAGES]
    return tuple(sorted(seen))


def module_sources(module: str) -> tuple[str, ...]:
    """Paths (relative to :data:`ROOT`) of ``module`` (dotted name) and of every project module it
    imports, transitively (read from the source, imports inside functions included)."""
    return _module_sources(ROOT, module)


@lru_cache(maxsize=16)
def _module_digest(root: Path, module: str) -> str:
    return code_digest(_module_sources(root, module), root)


def module_digest(module: str) -> str:
    """:func:`code_digest` of :func:`module_sources` (``module``): the key of what that module computes.

    Once per process: a process runs the code it imported, whatever changes on disk later.
    """
    return _module_digest(ROOT, module)


def file_digest(path: str | Path) -> str:
    """SHA-256 (hex) of the file at ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@lru_cache(maxsize=None)
def note(text: str) -> None:
    """Print the one-line note ``text`` on stderr, once per process (e.g. a cache that cannot be used)."""
    print(f"note: {text}", file=sys.stderr)


def damaged(path: str | Path, why: str) -> None:
    """Warn on stderr that ``path`` is damaged and is recomputed."""
    print(f"warning: {path} is damaged ({why}); recomputing it", file=sys.stderr)


def _canonical(record: dict[str, Any]) -> bytes:
    """The bytes a record's checksum is taken of: its strict JSON with sorted keys, without the checksum."""
    return json.dumps(jsonable({k: v for k, v in record.items() if k != CHECKSUM}), sort_keys=True,
                      allow_nan=False, separators=(",", ":")).encode()


def write_record(path: str | Path, record: dict[str, Any], indent: int | None = 1) -> Path:
    """Write ``record`` (a JSON object) atomically to ``path``, with the SHA-256 of its content under
    :data:`CHECKSUM`."""
    checked = {**jsonable(record), CHECKSUM: hashlib.sha256(_canonical(record)).hexdigest()}
    return atomic_write(path, lambda tmp: tmp.write_text(dumps(checked, indent=indent)))


def read_record(path: str | Path, required: tuple[str, ...] = ()) -> dict[str, Any] | None:
    """The JSON object at ``path`` written by :func:`write_record` (without its checksum); None when it
    is absent, or (with a warning naming the file) when it cannot be read, is not a JSON object, has no
    checksum or one that does not match its content, or lacks a key of ``required``."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        damaged(path, f"cannot read it: {getattr(exc, 'strerror', None) or exc}")
        return None
    try:
        record = json.loads(text)
    except ValueError as exc:
        damaged(path, f"not valid JSON: {exc}")
        return None
    if not isinstance(record, dict):
        damaged(path, "not a JSON object")
        return None
    if not isinstance(record.get(CHECKSUM), str):
        damaged(path, "it has no checksum")
        return None
    if record[CHECKSUM] != hashlib.sha256(_canonical(record)).hexdigest():
        damaged(path, "its content does not match its checksum: edited after it was written")
        return None
    missing = [k for k in required if k not in record]
    if missing:
        damaged(path, f"no {', '.join(missing)}")
        return None
    del record[CHECKSUM]
    return record


def save_npz(path: str | Path, arrays: dict[str, Any]) -> str:
    """``np.savez_compressed`` of ``arrays`` to ``path``, atomically; the SHA-256 (hex) of the file."""
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:  # a file object, or numpy appends ".npz" to a name without it
            np.savez_compressed(fh, **arrays)

    return file_digest(atomic_write(path, write))


def npz_problem(path: str | Path, keys: tuple[str, ...] = (), sha256: str | None = None) -> str | None:
    """Why the ``.npz`` at ``path`` cannot be used (missing, unreadable, not the file of checksum
    ``sha256`` when given, lacking an array of ``keys``), or None when every array in it reads back
    (decompressing checks the zip's CRCs)."""
    try:
        if sha256 is not None and file_digest(path) != sha256:
            return "its content does not match the checksum recorded with it"
        with np.load(path) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                return f"without the arrays {', '.join(missing)}"
            for k in z.files:
                z[k]
    except FileNotFoundError:
        return "missing"
    except Exception as exc:  # noqa: BLE001 - BadZipFile, zlib.error, EOFError, ValueError, OSError, ...
        return f"unreadable: {type(exc).__name__}: {exc}"
    return None


def private_folder(path: str | Path) -> Path:
    """``path`` as a folder only its owner can use: created with mode 0700 (and so are the missing
    folders above it), or, when it exists, checked to belong to this user and made 0700.

    Raises
    ------
    PermissionError
        with ``filename`` the folder and ``strerror`` the cause, when it belongs to another user (its
        files cannot be trusted) or cannot be created or restricted.
    """
    path = Path(path)
    try:
        for p in reversed([path, *path.parents]):  # mkdir(parents=True) would make the folders above 0755
            if not p.exists():
                p.mkdir(mode=0o700, exist_ok=True)
        st = path.stat()
        if hasattr(os, "getuid") and st.st_uid != os.getuid():
            raise PermissionError(errno.EPERM, f"it belongs to another user (uid {st.st_uid}): its files are not used",
                                  str(path))
        if stat.S_IMODE(st.st_mode) & 0o077:
            path.chmod(0o700)
    except OSError as exc:
        raise PermissionError(exc.errno, exc.strerror or str(exc), str(path)) from None
    return path
