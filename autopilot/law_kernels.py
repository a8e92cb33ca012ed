"""Compiled kernels per law: a template module instantiated for a law (issue 22).

numba inlines a function it finds as a global and caches the result on disk; a function
passed as an argument is neither (measured: the kernel recompiles in every process and each
call pays ~8 µs to type the argument). So each compiled law gets its own copy of the kernel
template (:mod:`autopilot.kernels`, and the harness's compiled flight loop) with the lines
between the ``law binding`` markers pointed at it, written once into the kernel cache
directory and imported from there: same code, the law's step inlined, cached like the rest.
The file name carries a digest of the template, the binding and the law's own source
folder, so an edited law or template gets a fresh file (and a fresh compile).
"""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import os
import re
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType

from autopilot.law import Law

BEGIN = "# ---- law binding"
END = "# ---- end of the law binding"

_MODULES: dict[str, ModuleType] = {}
#: Threads of one process (a Dask worker's) instantiate one at a time: a module is visible
#: in ``sys.modules`` before its body has run.
_LOCK = threading.RLock()


def _generated_dir() -> Path:
    base = os.environ.get("NUMBA_CACHE_DIR") or tempfile.gettempdir()
    d = Path(base) / "law_kernels"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _law_source_digest(law: Law) -> str:
    """Digest of the ``*.py`` files beside the law's step (its own code and its helpers)."""
    fn = getattr(law.step, "py_func", law.step)
    try:
        folder = Path(inspect.getsourcefile(fn)).resolve().parent
    except (TypeError, OSError):
        return "nosource"
    h = hashlib.sha1()
    for f in sorted(folder.glob("*.py")):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def instantiate(template: Path, binding: str, law: Law) -> ModuleType:
    """The module of ``template`` with its law binding replaced by ``binding``, imported
    from the generated folder (written there first if absent)."""
    text = template.read_text()
    i, j = text.index(BEGIN), text.index(END)
    j = text.index("\n", j) + 1
    body = text[:i] + BEGIN + " (generated for " + law.name + ")\n" + binding + END + "\n" + text[j:]
    digest = hashlib.sha1((body + _law_source_digest(law)).encode()).hexdigest()[:16]
    stem = re.sub(r"\W", "_", law.name)[:40]
    name = f"saucer_kernels_{template.stem}_{stem}_{digest}"
    with _LOCK:
        if name not in _MODULES:
            _MODULES[name] = _write_and_import(name, body)
        return _MODULES[name]


def _write_and_import(name: str, body: str) -> ModuleType:
    path = _generated_dir() / f"{name}.py"
    if not path.exists():       # written once: numba's cache keys on the file's time stamp
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(body)
        os.replace(tmp, path)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def law_binding(law: Law) -> str:
    """The binding lines of :mod:`autopilot.kernels` for ``law``."""
    from autopilot.laws import acfb, eso, pid

    builtin = {eso.LAW.name: "eso", acfb.LAW.name: "acfb", pid.LAW.name: "pid"}
    if law.name in builtin and law is sys.modules[f"autopilot.laws.{builtin[law.name]}"].LAW:
        head = f"from autopilot.laws.{builtin[law.name]} import LAW  # noqa: E402\n"
    else:
        head = f"from autopilot.law import load as _load  # noqa: E402\n\nLAW = _load({law.name!r})\n"
    return head + ("\nlaw_step = LAW.step\nlaw_init = LAW.init\n"
                   "I_DMU, I_DQ = LAW.disturbance_slots or (-1, -1)\n")


def kernels_for(law: Law) -> ModuleType:
    """:mod:`autopilot.kernels` for ``law`` (that module itself for the paper's law; the
    same functions around a Python call for a plain-Python law, :mod:`autopilot.law_python`)."""
    from autopilot import kernels
    from autopilot.laws import eso

    if law is eso.LAW:
        return kernels
    if not law.compiled:
        from autopilot.law_python import python_kernels

        return python_kernels(law)
    return instantiate(Path(kernels.__file__), law_binding(law), law)


__all__ = ["instantiate", "kernels_for", "law_binding"]
