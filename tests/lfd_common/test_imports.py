"""The layering: lfd_common loads no method package; armdn and envs load no hsmm."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _loaded(code: str, names: tuple[str, ...]) -> list[str]:
    script = f"import sys; {code}; print([m for m in {names!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return eval(out.stdout.strip().splitlines()[-1])


def test_armdn_and_envs_do_not_load_hsmm():
    assert _loaded("import armdn, envs, envs.data, envs.expert", ("hsmm",)) == []


def test_lfd_common_loads_no_method_package_and_no_optax():
    code = "import lfd_common.validate, lfd_common.io, lfd_common.geometry, lfd_common.masks, lfd_common.stats"
    assert _loaded(code, ("optax", "flax", "armdn", "hsmm", "envs", "experiments")) == []
