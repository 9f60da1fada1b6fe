"""Infrastructure: C code generation and loading, worker processes, atomic writes, strict JSON,
checked records, lazy package exports and the cache folder.

Every name of :data:`__all__` is importable from here; a module is imported when one of its names is first
used, so that importing the package costs nothing and what a cache key hashes stays what is imported.
"""

from ocp.runtime.exports import lazy_exports

#: public name -> the module of this package that defines it
EXPORTS = {
    "atomic_write": "atomic",
    "CFLAGS": "codegen",
    "compiler": "codegen",
    "compile_function": "codegen",
    "external": "codegen",
    "CFunction": "codegen",
    "time_in_c": "codegen",
    "CONNECT_TIMEOUT": "executor",
    "WORKER_TIMEOUT": "executor",
    "ExecutorError": "executor",
    "WorkFailed": "executor",
    "Terminated": "executor",
    "Lost": "executor",
    "interrupt_guard": "executor",
    "sigterm_as_interrupt": "executor",
    "die_with_parent": "executor",
    "run_tasks": "executor",
    "lazy_exports": "exports",
    "jsonable": "jsonio",
    "dumps": "jsonio",
    "ROOT": "stored",
    "cache_dir": "stored",
    "PACKAGES": "stored",
    "CHECKSUM": "stored",
    "code_digest": "stored",
    "module_sources": "stored",
    "module_digest": "stored",
    "file_digest": "stored",
    "note": "stored",
    "damaged": "stored",
    "write_record": "stored",
    "read_record": "stored",
    "save_npz": "stored",
    "npz_problem": "stored",
    "private_folder": "stored",
}
__all__ = [*EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
