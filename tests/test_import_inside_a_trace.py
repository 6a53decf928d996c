"""Every library module can be imported for the first time inside a jit trace (its imports run
there too) without leaving a tracer behind as a module-level constant."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("armdn", "envs", "hsmm", "lfd_common")

CHECK = """
import importlib, sys
import jax
names = sys.argv[1:]

@jax.jit
def traced(x):
    for name in names:
        importlib.import_module(name)
    return x

traced(1.0)
leaks = [f"{n}.{k}" for n in names for k, v in vars(sys.modules[n]).items() if isinstance(v, jax.core.Tracer)]
print("leaked tracers:", leaks)
sys.exit(1 if leaks else 0)
"""


def test_no_module_leaves_a_tracer_when_first_imported_inside_a_trace():
    names = [f"{p}.{f.stem}" if f.stem != "__init__" else p
             for p in PACKAGES for f in sorted((ROOT / p).glob("*.py"))]
    assert "envs.expert" in names and "hsmm.sequence" in names
    out = subprocess.run([sys.executable, "-c", CHECK, *names], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
