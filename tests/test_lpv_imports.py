"""synthesis.lpv is the floor the beam's synthesis stands on: it imports nothing of the beam (a fresh process
with the beam's modules made unimportable imports every module of the toolbox and runs a synthesis)."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import synthesis.lpv

#: the beam's modules and the layers above the toolbox; synthesis.lpv may use rt_core (below it) and libraries
BEAM = ("synthesis.genplant", "synthesis.gainsched", "synthesis.lmi", "synthesis.model", "synthesis.params",
        "synthesis.verify", "synthesis.export", "synthesis.integral", "synthesis.weights", "synthesis.discretize",
        "synthesis.commands", "hil", "benchmarks", "beamctl")

_BLOCKER = """
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + '.') for b in {blocked!r}):
            raise ImportError('blocked by test: ' + name)
        return None
sys.meta_path.insert(0, _Block())
"""


def test_the_lpv_toolbox_imports_and_synthesises_without_the_beam():
    mods = sorted(f"synthesis.lpv.{m.name}" for m in pkgutil.iter_modules(synthesis.lpv.__path__))
    assert {"synthesis.lpv.core", "synthesis.lpv.lmis", "synthesis.lpv.syn", "synthesis.lpv.norm",
            "synthesis.lpv.certificate", "synthesis.lpv.small_sdp", "synthesis.lpv.bisection"} <= set(mods)
    code = (_BLOCKER.format(blocked=BEAM) + f"import {', '.join(mods)}\n"
            "from synthesis.lpv import lpvsyn, wu1996\n"
            "r = lpvsyn(wu1996.plant(), quadratic=False)\n"
            "assert 0.9 < r.gamma_min < 0.91, r.gamma_min\n"
            f"bad = [m for m in sys.modules if any(m == b or m.startswith(b + '.') for b in {BEAM!r})]\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
