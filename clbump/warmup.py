"""Compile a scene's kernels in a second process, so that a cold start uses two cores.

On an empty kernel cache most of a first render is LLVM inside PoCL: building the programs
(``clBuildProgram``) and, at each kernel's first launch, compiling its work-group function for
that work-group size. PoCL does both behind one lock per process, so in one process they take
turns on one core, whatever the threads. Both results go to disk caches that every process
shares: pyopencl's cache of program binaries and PoCL's kernel cache, which keys a work-group
function by program, kernel, work-group size and grid (``compile_launches``). So ``clbump
render`` starts a helper process (``python -m clbump.warmup``) that compiles the same scene's
kernels while it renders: the helper takes them from the last the render launches to the first,
the render from the first, and once they meet each finds the rest in the caches. Nothing needs coordinating: a job both
start at once is compiled twice, and the caches' writes are atomic.

The helper learns which kernels the render launches, on which work-group sizes and with which
``-D`` defines, from the renderer itself: it records a frame of the scene with a runtime that
builds and runs nothing (``kernel_launches``). It compiles each by building its program and
launching it once on the render's grid, on zeros (``compile_launches``): every count and size
zero, so every work-item returns at once, but PoCL compiles the work-group function the render
needs. The helper can only fill caches, which key on everything that makes a kernel; the render's
images are the same bits with or without it (tests/test_warmup.py).

A cold ``clbump render`` of the default scene on the AMD EPYC (2 cores), from a plain ``pip
install .``, took 0.51-1.05 of its time without the helper, paired run by run (medians 0.68-0.83
over five runs of bench/cold.py: README, bench/RESULTS.md), and a warm one about the same. The
helper is started only for a process's first render, with more than one core; it
gives up on a device other than PoCL's CPU, and is sent nothing where memory cannot hold the
render twice over; ``CLBUMP_COMPILE_AHEAD=0`` turns it off.
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
import threading
from typing import NamedTuple

import numpy as np

from .runtime import Runtime, get_runtime, scalar_arg_dtypes

ENV_SWITCH = "CLBUMP_COMPILE_AHEAD"  # "0": no helper
ENV_LOG = "CLBUMP_WARMUP_LOG"  # a file the helper appends to: each kernel it compiled, or why it stopped
DUMMY_BYTES = 1 << 16  # each buffer argument of a compiling launch


class Launch(NamedTuple):
    """A kernel as a render launches it: ``kernels/<source>``'s ``entry``, built with
    ``defines``, on a grid of ``size`` work-items in work-groups of ``local``."""

    source: str
    entry: str
    defines: tuple  # the defines' (name, value) items, as the caller gave them
    local: tuple
    size: tuple

    @classmethod
    def of(cls, kernel: tuple, grid) -> Launch:
        """The launch of a kernel, named by its (source, entry, defines), on a ``Runtime.enqueue``
        grid, ((size...), (local...))."""
        return cls(*kernel, tuple(grid[1]), tuple(grid[0]))


class _KernelName(NamedTuple):
    source: str
    entry: str
    defines: tuple


class _Recorder:
    """The runtime ``rt`` but for its kernels: ``kernel`` builds nothing and ``enqueue`` runs
    nothing, and the launches are kept in ``launches``, in order. Buffers, copies and
    everything else are ``rt``'s own."""

    def __init__(self, rt: Runtime):
        self._rt = rt
        self.launches: list[Launch] = []

    def __getattr__(self, name):
        return getattr(self._rt, name)

    def kernel(self, name: str, entry: str, defines: dict | None = None):
        return _KernelName(name, entry, tuple(defines.items()) if defines else ())

    def enqueue(self, kernel, grid, *args):
        self.launches.append(Launch.of(kernel, grid))

    launch = Runtime.launch  # through this enqueue


def kernel_launches(rt: Runtime, scene, fused: bool = True, mesh=None, height_map=None) -> list[Launch]:
    """The kernels a first render of ``scene`` launches (``Renderer(rt, fused).render(scene,
    mesh, height_map)``), each once, in the order of their first launch: the mesh's own work,
    then the frame's.

    Recorded from the renderer's own stages with a runtime that builds and runs nothing; the
    mesh and the height map are read (where not given) and uploaded as the render does.
    """
    from .render import Renderer

    recorder = _Recorder(rt)
    Renderer(recorder, fused=fused).record(scene, mesh, height_map).submit()
    return list(dict.fromkeys(recorder.launches))


def compile_launches(rt: Runtime, launches, stop=None, done=None) -> int:
    """Compile each launch as PoCL compiles it for a render: build its program, then launch the
    kernel once on the launch's grid, with every buffer argument a zeroed buffer and every
    scalar zero, so that each work-item has no work. The grid is the render's own, not one
    work-group: PoCL compiles a work-group function for its work-group size and also for
    whether each of the grid's sizes is below 65,536 (``...-smallgrid`` in its cache). ``stop()``,
    asked before each, ends it early; ``done(launch)`` is called after each. Returns how many
    were compiled."""
    zeros = []  # a buffer of its own for each buffer argument: none aliases another
    compiled = 0
    for launch in launches:
        if stop is not None and stop():
            break
        k = rt.kernel(launch.source, launch.entry, dict(launch.defines))
        args, buffers = [], 0
        for dtype in scalar_arg_dtypes(rt.cl, k):
            if dtype is not None:
                args.append(np.zeros(1, dtype)[0])
                continue
            if buffers == len(zeros):
                zeros.append(rt.buffer(np.zeros(DUMMY_BYTES // 4, np.int32)))
            args.append(zeros[buffers])
            buffers += 1
        rt.enqueue(k, (launch.size, launch.local), *args).wait()
        compiled += 1
        if done is not None:
            done(launch)
    return compiled


def helper_wanted(env=os.environ) -> bool:
    """Whether a render in this process should start a helper: this process has not made its
    runtime yet (its first render, so its caches may be cold), more than one core, and not
    ``CLBUMP_COMPILE_AHEAD=0``. (The helper itself gives up on a device other than PoCL's CPU,
    and ``Helper.send`` where memory is short.)"""
    return env.get(ENV_SWITCH) != "0" and (os.cpu_count() or 1) > 1 and not get_runtime.cache_info().currsize


class Helper:
    """The parent's end of a helper process. ``start`` it as early as possible: it imports and
    makes its runtime while the parent reads its inputs. ``send`` it those inputs once they are
    read and checked, and ``close`` it when the render is done (or has failed): the helper then
    stops before its next kernel. It is never killed (it may be writing a cache file), and a
    thread reaps it."""

    def __init__(self, proc: subprocess.Popen):
        self._proc = proc
        self._lock = threading.Lock()
        self._writing = False  # a thread is writing the inputs to the pipe
        self._closing = False

    @classmethod
    def start(cls) -> Helper | None:
        """Start ``python -m clbump.warmup``, silent. Its PoCL threads are left unpinned (it runs
        no real work, and pinned they would share the render's cores:
        ``runtime.pocl_worker_affinity``), and its numpy's BLAS has one thread (OpenBLAS's threads
        spin a while after they start: in a few warm runs the render took 0.55 s with the helper
        against 0.50 without, and 0.49 against 0.48 with one BLAS thread). None if it cannot be
        started."""
        env = dict(os.environ, POCL_AFFINITY="0", OPENBLAS_NUM_THREADS="1")
        # run from the folder that holds this clbump package: ``-m`` looks in the current folder
        # first, and another clbump there (a source checkout) would compile other kernels
        here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        try:
            proc = subprocess.Popen([sys.executable, "-m", "clbump.warmup"], stdin=subprocess.PIPE,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, cwd=here)
        except OSError:
            return None
        return cls(proc)

    def send(self, scene, fused: bool, mesh=None, height_map=None, render_bytes: int = 0):
        """Give the helper the render's inputs: ``Renderer(fused=fused).render(scene, mesh,
        height_map)``. Written by a thread (a large mesh fills the pipe long before the helper
        reads it), so the render starts at once. Where memory has no room for the render twice
        over (``render_bytes``, ``memory.estimate_render_bytes``: the helper uploads the mesh and
        texture too), the helper is closed instead."""
        from .memory import available_bytes

        available = available_bytes()
        if available is not None and 2 * render_bytes > available:
            self.close()
            return
        with self._lock:
            if self._closing:
                return
            self._writing = True
        threading.Thread(target=self._write, args=((scene, fused, mesh, height_map),), daemon=True).start()

    def _write(self, inputs):
        try:
            data = pickle.dumps(inputs, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.write(struct.pack("<Q", len(data)))
            self._proc.stdin.write(data)
            self._proc.stdin.flush()
        except Exception:  # it has exited (or the inputs would not pickle): the render compiles alone
            pass
        with self._lock:
            self._writing = False
            if self._closing:
                self._close_pipe()

    def close(self):
        """Tell the helper to stop, once its inputs are written (it finishes the kernel it is
        compiling); idempotent."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
            if not self._writing:
                self._close_pipe()
        threading.Thread(target=self._proc.wait, daemon=True).start()

    def _close_pipe(self):
        try:
            self._proc.stdin.close()
        except OSError:
            pass


def _read_exactly(fd: int, n: int) -> bytes | None:
    data = b""
    while len(data) < n:
        chunk = os.read(fd, n - len(data))
        if not chunk:
            return None
        data += chunk
    return data


def _closed(fd: int) -> bool:
    """Whether the parent has closed its end of the pipe (it writes nothing after the scene)."""
    import select

    readable, _, _ = select.select([fd], [], [], 0)
    return bool(readable) and os.read(fd, 1) == b""


def main() -> int:
    """The helper: make the runtime, read the render's inputs (scene, fused, mesh, height map)
    from the parent on stdin, compile the render's launches from the last, until done or until
    the parent closes stdin. Ctrl-C is the parent's to handle: it closes stdin then."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # (the terminal sends it to both processes)
    rt = get_runtime()
    if not rt.pocl_cpu:
        return 0
    head = _read_exactly(0, 8)
    if head is None:
        return 0
    data = _read_exactly(0, struct.unpack("<Q", head)[0])
    if data is None:
        return 0
    scene, fused, mesh, height_map = pickle.loads(data)
    launches = kernel_launches(rt, scene, fused, mesh, height_map)
    n = compile_launches(rt, reversed(launches), stop=lambda: _closed(0),
                         done=lambda la: _log(f"compiled {la.source} {la.entry} {la.local} {la.size}"))
    _log(f"done: {n} of {len(launches)} kernels" + ("" if n == len(launches) else " (the render closed the pipe)"))
    return 0


def _log(line: str):
    path = os.environ.get(ENV_LOG)
    if path:
        with open(path, "a") as f:
            f.write(f"{os.getpid()} {line}\n")


if __name__ == "__main__":
    try:
        code = main()
    except Exception as exc:  # a helper that fails leaves the render to compile on its own
        _log(f"failed: {type(exc).__name__}: {exc}")
        code = 1
    # no interpreter teardown (0.1-0.2 s after compiling, freeing PoCL's LLVM state), which
    # would take a core from the render's last kernels: every cache file is written and in
    # place once its compile returns (cli.run does the same)
    os._exit(code)
