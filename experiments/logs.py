"""Third-party output of the command line: Warp's info messages off, MJX-Warp's solver warnings counted.

Two sources drown a command's progress and results on a CPU machine:

  - Warp's info messages: a banner when it initialises and one "Module ... load on device 'cpu'
    took ... ms" line per kernel module. `envs.core.quiet_warp` turns them off (every Warp env
    calls it); `quiet_third_party` does so at the start of a command and initialises Warp then,
    dropping the one line its native library prints to stderr on machines without a CUDA driver.
  - MJX-Warp's solver warnings. The scenes limit MuJoCo's Newton solver to `iterations="5"` and
    its line search to `ls_iterations="8"` (envs/assets/sawyer.xml). Each time one world (one
    episode of a batch) ends a physics step at the solver's limit, or one line search ends at its
    limit, a Warp kernel prints, with C's printf to file descriptor 1 (not through Python):

        solver iterations limit reached - please increase iterations beyond 5
        To disable the print warning: m.opt.warn_overflow &= ~mjw.OverflowType.ITERATIONS (or = 0 for all)

    `StdoutFilter` sends file descriptor 1 through a pipe and a reader thread that counts these
    pairs of lines (`WarpLines`) and passes every other line on, while Python's own output
    (`sys.stdout`: rich's progress bars and tables) goes straight to the terminal as before. A
    command reports the counts once (`describe`, `NOTE`); the quickstart once per stage.

`python -m experiments --verbose ...` brings the banner, the module lines and each warning back
(the warnings are counted all the same).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import dataclasses
import io
import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator

VERBOSE_ENV = "LFD_SKILLS_VERBOSE"  # read by envs.core.quiet_warp

# kind -> the first line MJX-Warp prints (the limit is the number at its end), and the OverflowType
# named in the "To disable the print warning" line that follows it
LIMITS = {
    "solver": (re.compile(r"solver iterations limit reached - please increase iterations beyond (\d+)"),
               "ITERATIONS"),
    "linesearch": (re.compile(r"linesearch iterations limit reached - please increase ls_iterations beyond (\d+)"),
                   "LS_ITERATIONS"),
}
_HINT = re.compile(r"To disable the print warning: m\.opt\.warn_overflow &= ~mjw\.OverflowType\.(\w+)\b")
_HINTED = {flag: kind for kind, (_, flag) in LIMITS.items()}
NO_CUDA_DRIVER = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"

NOTE = ("the scenes limit MuJoCo's Newton constraint solver to 5 iterations and its line search to 8 "
        "(envs/assets/sawyer.xml), for speed. MJX-Warp warns each time one episode ends a physics step "
        "at the solver's limit, and each time one line search ends at its limit; the warnings are "
        "counted and reported as above (--verbose prints each one too). Such a step keeps the contact "
        "and joint-limit forces of the last iteration, short of the 1e-8 tolerance, and the next step "
        "starts from them. It happens in contact-rich steps (grasping, carrying, the block on the "
        "table): in C MuJoCo replays of pick_place episodes, 0.7-1.3% of the physics steps stop at the "
        "limit (experiments/results/studies/solver_iterations_pick_place.json). It is not an error: "
        "every demonstration, training set, evaluation and benchmark of this project is simulated with "
        "these limits, so the results are those of the scenes as defined.")


def verbose() -> bool:
    """Whether third-party output is wanted in full (LFD_SKILLS_VERBOSE, set by `--verbose`)."""
    return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


@dataclasses.dataclass(frozen=True)
class Hits:
    """How often MJX-Warp's solver and line search stopped at their iteration limits (`LIMITS`).

    Attributes:
      solver: physics steps (of one world each) that ended at the solver's iteration limit.
      linesearch: line searches that ended at their iteration limit.
      limits: kind -> the limit printed in the warning (only the kinds seen).
    """

    solver: int = 0
    linesearch: int = 0
    limits: tuple[tuple[str, int], ...] = ()

    def __bool__(self) -> bool:
        return self.solver + self.linesearch > 0

    def as_dict(self) -> dict[str, int]:
        return {"solver_iteration_limit": self.solver, "linesearch_iteration_limit": self.linesearch}


class WarpLines:
    """Counts MJX-Warp's solver-limit warnings in lines of output and says which lines to pass on.

    `feed(line)` returns True when the line is to be shown: every line that is not one of the two
    lines of a solver or line-search limit warning, and with `show_all` every line. Thread-safe.
    """

    def __init__(self, show_all: bool = False):
        self.show_all = show_all
        self._lock = threading.Lock()
        self._counts = {kind: 0 for kind in LIMITS}
        self._limits: dict[str, int] = {}

    def feed(self, line: str) -> bool:
        text = line.strip()
        for kind, (pattern, _) in LIMITS.items():
            m = pattern.match(text)
            if m:
                with self._lock:
                    self._counts[kind] += 1
                    self._limits[kind] = int(m.group(1))
                return self.show_all
        m = _HINT.match(text)
        if m and m.group(1) in _HINTED:
            return self.show_all
        return True

    def take(self) -> Hits:
        """The counts since the last `take`; they start again from zero."""
        with self._lock:
            hits = Hits(self._counts["solver"], self._counts["linesearch"], tuple(sorted(self._limits.items())))
            self._counts = {kind: 0 for kind in LIMITS}
        return hits


def describe(hits: Hits, where: str = "") -> str:
    """One line for the counts ("<where>: MJX-Warp: solver iteration limit (5) reached N times, ...");
    "" when nothing reached a limit."""
    if not hits:
        return ""
    limits = dict(hits.limits)
    times = lambda n: f"{n:,} time{'s' if n != 1 else ''}"
    parts = []
    if hits.solver:
        parts.append(f"solver iteration limit ({limits.get('solver', '?')}) reached {times(hits.solver)}")
    if hits.linesearch:
        parts.append(f"line-search iteration limit ({limits.get('linesearch', '?')}) "
                     f"{'' if hits.solver else 'reached '}{times(hits.linesearch)}")
    head = f"{where}: " if where else ""
    return f"{head}MJX-Warp: {', '.join(parts)} (expected in contact-rich steps; see the note on solver limits)"


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers, where the kernels' printf output waits."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


class StdoutFilter:
    """File descriptor 1 through a pipe whose lines `WarpLines` counts and filters.

    `start()` points `sys.stdout` at a duplicate of the original descriptor 1 (Python's output, rich
    included, goes straight there: terminal detection, colours and live displays unchanged), then
    makes descriptor 1 a pipe. What native code writes to descriptor 1 (the Warp kernels' printf)
    is read by a thread, line by line; the lines `WarpLines.feed` keeps are written to
    `sys.stdout` (above a live display, when one is active). `take()` waits until everything
    written so far has been read, then returns the counts since the last `take`. `stop()` restores
    descriptor 1 and `sys.stdout`; it also runs at exit.
    """

    def __init__(self, show_all: bool = False):
        self.lines = WarpLines(show_all)
        self._active = False
        self._cond = threading.Condition()
        self._marks_sent = 0
        self._marks_seen = 0
        self._token = f"\x00lfd-skills-sync-{os.getpid()}-{id(self)}-"

    @property
    def active(self) -> bool:
        return self._active

    def start(self) -> StdoutFilter:
        if self._active:
            return self
        try:
            sys.stdout.flush()
            _flush_c_stdio()
            self._term = os.dup(1)
            self._r, self._w = os.pipe()
        except (OSError, AttributeError, ValueError):
            return self  # no usable descriptor 1: leave output alone
        prev = self._prev_stdout = sys.stdout
        self._stdout = open(self._term, "w", buffering=1, closefd=False,
                            encoding=getattr(prev, "encoding", None) or "utf-8",
                            errors=getattr(prev, "errors", None) or "strict")
        os.dup2(self._w, 1)
        sys.stdout = self._stdout
        self._thread = threading.Thread(target=self._read, name="stdout-filter", daemon=True)
        self._thread.start()
        self._active = True
        atexit.register(self.stop)
        return self

    def _read(self) -> None:
        token = self._token.encode()
        buf = b""
        while True:
            try:
                chunk = os.read(self._r, 1 << 16)
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            # sync marks (`sync`) come out of the stream first: one may follow a line that C's
            # stdio had not ended yet, whose rest comes after the mark
            mark = 0
            while (i := buf.find(token)) >= 0 and (j := buf.find(b"\n", i)) >= 0:
                mark = max(mark, int(buf[i + len(token):j]))
                buf = buf[:i] + buf[j + 1:]
            *lines, buf = buf.split(b"\n")
            for raw in lines:
                self._line(raw.decode("utf-8", "replace"))
            if mark:
                with self._cond:
                    self._marks_seen = max(self._marks_seen, mark)
                    self._cond.notify_all()
        if buf:
            self._line(buf.decode("utf-8", "replace"))
        os.close(self._r)

    def _line(self, line: str) -> None:
        if self.lines.feed(line):
            out = sys.stdout
            try:
                if out is None or out.fileno() == 1:  # never write back into the pipe
                    out = self._stdout
            except (OSError, AttributeError, ValueError, io.UnsupportedOperation):
                pass
            try:
                out.write(line + "\n")
                out.flush()
            except (OSError, ValueError):
                pass

    def sync(self, timeout: float = 30.0) -> bool:
        """Wait until the reader has seen everything written to descriptor 1 so far."""
        if not self._active:
            return True
        _flush_c_stdio()
        with self._cond:
            self._marks_sent += 1
            n = self._marks_sent
        try:
            os.write(1, f"{self._token}{n}\n".encode())
        except OSError:
            return False
        with self._cond:
            return self._cond.wait_for(lambda: self._marks_seen >= n, timeout)

    def take(self) -> Hits:
        """The counts since the last `take`, once everything printed so far has been read."""
        self.sync()
        return self.lines.take()

    def stop(self) -> None:
        if not self._active:
            return
        self.sync(timeout=10.0)
        self._active = False
        atexit.unregister(self.stop)
        try:
            self._stdout.flush()
        except (OSError, ValueError):
            pass
        os.dup2(self._term, 1)
        os.close(self._w)
        self._thread.join(timeout=10.0)
        if sys.stdout is self._stdout:
            sys.stdout = self._prev_stdout
        os.close(self._term)


_active: StdoutFilter | None = None


def current() -> StdoutFilter | None:
    """The running filter (`filtering`), if any."""
    return _active if _active is not None and _active.active else None


@contextlib.contextmanager
def filtering(show_all: bool | None = None) -> Iterator[StdoutFilter]:
    """Run the block with descriptor 1 filtered (`StdoutFilter`); reuses a filter already running.

    `show_all` None: `verbose()`.
    """
    global _active
    running = current()
    if running is not None:
        yield running
        return
    f = StdoutFilter(verbose() if show_all is None else show_all).start()
    _active = f
    try:
        yield f
    finally:
        f.stop()
        if _active is f:
            _active = None


def quiet_third_party(show_all: bool = False) -> None:
    """For a command line: Warp's info messages off (`envs.core.quiet_warp`) and Warp initialised
    now, without the line its native library writes to stderr where no CUDA driver is found
    (JAX on CPUs: the Warp backend runs on the CPU). With `show_all`: LFD_SKILLS_VERBOSE is set
    and Warp left as it is."""
    if show_all:
        os.environ[VERBOSE_ENV] = "1"
        return
    try:
        import warp
    except ImportError:
        return
    from envs.core import quiet_warp  # envs (jax, mujoco) loads with Warp only, so `--help` stays light

    quiet_warp()
    with _stderr_without(NO_CUDA_DRIVER):
        warp.init()  # nothing when initialised already


@contextlib.contextmanager
def _stderr_without(prefix: str) -> Iterator[None]:
    """Descriptor 2 into a temporary file for the block; then every line not starting with
    `prefix` is written to the real stderr."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
        tmp = tempfile.TemporaryFile()
    except (OSError, AttributeError, ValueError):
        yield
        return
    try:
        os.dup2(tmp.fileno(), 2)
        yield
    finally:
        _flush_c_stdio()
        os.dup2(saved, 2)
        os.close(saved)
        tmp.seek(0)
        kept = [ln for ln in tmp.read().decode("utf-8", "replace").splitlines(keepends=True)
                if not ln.startswith(prefix)]
        tmp.close()
        if kept:
            sys.stderr.write("".join(kept))
            sys.stderr.flush()
