"""rt_core must not pull in scipy, cvxpy, python-control, synthesis or hil (a rig process starts fast).

numba itself runs ``import scipy`` at import time, for a version check only, and carries on
when scipy is absent. So the test (1) imports every rt_core module with scipy made
unimportable and requires that none of the forbidden packages is loaded, and (2) without
the block, requires that rt_core loads no scipy module beyond what ``import numba`` alone loads.
"""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import rt_core

FORBIDDEN = ("scipy", "cvxpy", "control", "synthesis", "hil")

_BLOCKER = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {blocked!r}:
            raise ImportError('blocked by test: ' + name)
        return None
sys.meta_path.insert(0, _Block())
"""


def _modules() -> list[str]:
    mods = sorted(f"rt_core.{m.name}" for m in pkgutil.iter_modules(rt_core.__path__))
    assert {"rt_core.artifact", "rt_core.kernel", "rt_core.controller", "rt_core.protocol", "rt_core.loop",
            "rt_core.rt_hygiene", "rt_core.status"} <= set(mods)
    return mods


def _run(code: str) -> None:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_rt_core_imports_and_works_without_forbidden_packages():
    code = (_BLOCKER.format(blocked=FORBIDDEN) + f"import {', '.join(_modules())}\n"
            "import rt_core.artifact as A, rt_core.controller as C\n"
            "c = C.Controller(A.random_artifact(4)); c.step([0.1, 0.2], 2500.0)\n"
            f"bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\nassert not bad, bad\n")
    _run(code)


def test_rt_core_loads_no_scipy_beyond_numbas_version_check():
    code = ("import sys, numba\n"
            "before = {m for m in sys.modules if m.split('.')[0] in " + repr(FORBIDDEN) + "}\n"
            f"import {', '.join(_modules())}\n"
            "after = {m for m in sys.modules if m.split('.')[0] in " + repr(FORBIDDEN) + "}\n"
            "assert after == before, sorted(after - before)\n")
    _run(code)
