"""Third-party output: MJX-Warp's solver-limit warnings counted and filtered, Warp's info lines off."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from experiments import logs

ROOT = Path(__file__).resolve().parents[2]
SOLVER = "solver iterations limit reached - please increase iterations beyond 5"
SOLVER_HINT = ("To disable the print warning: m.opt.warn_overflow &= ~mjw.OverflowType.ITERATIONS "
               "(or = 0 for all)")
LS = "linesearch iterations limit reached - please increase ls_iterations beyond 8"
LS_HINT = ("To disable the print warning: m.opt.warn_overflow &= ~mjw.OverflowType.LS_ITERATIONS "
           "(or = 0 for all)")
NEFC = "nefc overflow - please increase njmax beyond 36"
NEFC_HINT = "To disable the print warning: m.opt.warn_overflow &= ~mjw.OverflowType.NEFC (or = 0 for all)"


def test_limit_warnings_are_counted_and_dropped_other_lines_kept():
    lines = logs.WarpLines()
    fed = [SOLVER, SOLVER_HINT, "progress 1/3", SOLVER + "\n", SOLVER_HINT, LS, LS_HINT, NEFC, NEFC_HINT, ""]
    shown = [line for line in fed if lines.feed(line)]
    assert shown == ["progress 1/3", NEFC, NEFC_HINT, ""]  # other overflows are real problems: shown
    hits = lines.take()
    assert (hits.solver, hits.linesearch, dict(hits.limits)) == (2, 1, {"solver": 5, "linesearch": 8})
    assert hits.as_dict() == {"solver_iteration_limit": 2, "linesearch_iteration_limit": 1}
    assert not lines.take()  # counting starts again


def test_show_all_keeps_every_line_and_still_counts():
    lines = logs.WarpLines(show_all=True)
    assert all(lines.feed(line) for line in (SOLVER, SOLVER_HINT, LS, LS_HINT, "x"))
    assert lines.take().solver == 1


def test_describe():
    assert logs.describe(logs.Hits()) == ""
    text = logs.describe(logs.Hits(1234, 0, (("solver", 5),)), "pick_place demos")
    assert text.startswith("pick_place demos: MJX-Warp: solver iteration limit (5) reached 1,234 times (")
    assert "line-search" not in text
    both = logs.describe(logs.Hits(2, 1, (("linesearch", 8), ("solver", 5))))
    assert both.startswith("MJX-Warp: solver iteration limit (5) reached 2 times, line-search iteration limit (8) 1 time (")
    assert "line-search iteration limit (8) reached 1 time (" in logs.describe(logs.Hits(0, 1, (("linesearch", 8),)))


CHILD = textwrap.dedent("""
    import ctypes, json, os, sys
    from experiments import logs
    libc = ctypes.CDLL(None)
    with logs.filtering(show_all={show_all}) as f:
        print("python says hi", flush=True)
        for _ in range(3):  # as the Warp kernels print: C's printf, buffered in C's stdio
            libc.printf(b"%s\\n%s\\n", {solver!r}, {hint!r})
        os.write(1, b"native line\\n")
        libc.printf(b"%s\\n", {ls!r})
        libc.printf(b"%s", {solver_head!r})  # a line not ended yet when the filter syncs
        hits = f.take()
        libc.printf(b"%s\\n", {solver_tail!r})
        late = f.take()
        print(json.dumps({{"solver": hits.solver, "ls": hits.linesearch, "late": late.solver,
                          "isatty": sys.stdout.isatty()}}))
    print("after", flush=True)
""")


@pytest.mark.parametrize("show_all", [False, True])
def test_stdout_filter_counts_native_printf_in_a_subprocess(show_all):
    code = CHILD.format(show_all=show_all, solver=SOLVER.encode(), hint=SOLVER_HINT.encode(), ls=LS.encode(),
                        solver_head=SOLVER[:20].encode(), solver_tail=SOLVER[20:].encode())
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         check=True).stdout
    lines = out.splitlines()
    report = json.loads(next(line for line in lines if line.startswith("{")))
    assert (report["solver"], report["ls"], report["late"]) == (3, 1, 1)
    assert not report["isatty"]  # the child's stdout is a pipe here, and sys.stdout says so
    assert "python says hi" in lines and "native line" in lines and lines[-1] == "after"
    assert (SOLVER in lines) == show_all and (SOLVER_HINT in lines) == show_all and (LS in lines) == show_all
    assert lines.count(SOLVER) == (4 if show_all else 0)  # the line split by a sync is whole again
    assert not any("\x00" in line for line in lines)  # the filter's sync marks stay inside


def test_verbose_flag_before_or_after_the_subcommand():
    from experiments.__main__ import build_parser

    p = build_parser()
    assert p.parse_args(["--verbose", "quickstart"]).verbose
    assert p.parse_args(["quickstart", "--verbose"]).verbose
    assert not p.parse_args(["quickstart"]).verbose


def test_a_warp_env_prints_no_banner_or_module_lines():
    """A real MJX-Warp step in a fresh process: no Warp banner, no "Module ... load" line; the same
    with LFD_SKILLS_VERBOSE=1 prints them (about 20 s on 2 cores: cached Warp kernels and a jit)."""
    code = textwrap.dedent("""
        import jax, envs
        from experiments import logs
        with logs.filtering() as f:
            env = envs.make("pick_place", impl="warp", max_batch=1, horizon=2)
            s = jax.jit(env.reset)(jax.random.key(0))
            s = jax.jit(env.step)(s, jax.numpy.concatenate([env.home_qpos[:7], jax.numpy.ones(1)]))
            s.obs["qpos"].block_until_ready()
            print("hits", f.take().solver)
    """)
    env = {k: v for k, v in os.environ.items() if k != logs.VERBOSE_ENV}
    quiet = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600,
                           check=True, env=env).stdout
    assert "Module " not in quiet and "initialized:" not in quiet
    assert any(line.startswith("hits ") for line in quiet.splitlines())
    loud = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          check=True, env={**env, logs.VERBOSE_ENV: "1"}).stdout
    assert "Module " in loud and "initialized:" in loud
