"""The OpenCL runtime: one context and queue per process, kernels built once.

Device choice: ``PYOPENCL_CTX`` if set (pyopencl's own convention), else the
first PoCL CPU device (pip's ``pocl-binary-distribution`` when present), else
any device. Programs are cached per (source file, build options): a scene that
needs another kernel variant builds it once and keeps it.

Kernel sources live in the ``kernels/`` folder of the source tree, installed
as the ``clbump.kernels`` package, and include the shared header
``clbump.h`` by a plain ``#include "clbump.h"`` that is expanded here (no
``-I`` path, so install locations with spaces work and PoCL's cache keys on
the full text).
"""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path

import numpy as np

from .resources import data_dir

LOCAL_SIZE = 64  # one fixed work-group size: each new size costs PoCL a compile (POCL-NOTES)


def kernel_source(name: str, base=None) -> str:
    """Text of ``kernels/<name>`` with the shared header expanded (from the folder ``base``,
    default the bundled kernels)."""
    base = data_dir("kernels") if base is None else base
    text = (base / name).read_text()
    header = (base / "clbump.h").read_text()
    return text.replace('#include "clbump.h"', header)


GDS_STATUS = "/sys/devices/system/cpu/vulnerabilities/gather_data_sampling"

# PoCL puts Clang's opencl-c.h, 18,500 lines of the OpenCL C library's declarations, in front of
# every program, and parsing it was about 40 % of the default scene's build time. _OPENCL_H_ is
# its include guard: defined, the header is skipped, and clbump.h declares the library functions
# the kernels call instead (DECLARED_BUILTINS); every kernel compiles to the same machine code
# (tests/test_warmup.py). Runtime.declares_builtins decides where.
DECLARED_BUILTINS_OPTIONS = ("-D_OPENCL_H_", "-DDECLARED_BUILTINS")
ENV_DECLARED_BUILTINS = "CLBUMP_DECLARED_BUILTINS"  # "0": opencl-c.h, as PoCL has it


def _read_text(path: str) -> str | None:
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return None


def fast_gathers(cpu: bool, vendor: str, gds_status: str | None, env: str | None = None) -> bool:
    """Whether the shading kernels load their texture taps by AVX2 gathers (clbump.h,
    ``-DTAP_GATHER``): on an Intel CPU whose gathers the Gather Data Sampling ("Downfall")
    mitigation does not slow, as Linux reports it (``gds_status``, from ``GDS_STATUS``:
    "Not affected" or "Vulnerable..."; absent or "Mitigation: ..." means no). AMD's Zen
    cores microcode their gathers, and there the loads are faster (bench/RESULTS.md,
    optimisation log). ``env``, the variable ``CLBUMP_TAP_GATHERS``, overrides: "1" or "0".
    The kernels use them only where the device compiler has AVX2, and they load the same
    values either way."""
    if env in ("0", "1"):
        return env == "1"
    if not cpu or "intel" not in vendor.lower() or gds_status is None:
        return False
    return gds_status.startswith(("Not affected", "Vulnerable"))


def float_tap_gathers(cpu: bool, vendor: str, cpuinfo: str | None, env: str | None = None) -> bool:
    """Whether emboss's passes, whose taps are single floats (the heights), load them by
    gathers in the runs of one triangle (the 8-lane build) even where the other passes' taps
    are not gathered (``fast_gathers``): on AMD's CPUs of family 26 (Zen 5) and later. There,
    gathered, emboss's frames took 0.84-0.89 of their device time at 512 and 1024 on the
    cylinder, the sphere, the torus and the plane, and 0.86-0.90 at 256 on the cylinder and
    the plane; blinn's and normalmap's, whose taps are pairs of floats loaded a pair at a
    time, 1.15-1.25; and in the build where each lane shades its own triangle, emboss's too
    lost (the sphere at 256, 1.07) or tied (bench/RESULTS.md, optimisation log,
    twenty-seventh session). On Zen 3 (family 25) gathers lost for every method. ``env``,
    the variable ``CLBUMP_TAP_GATHERS``, overrides: "1" or "0" (as for every pass)."""
    if env in ("0", "1"):
        return env == "1"
    family = cpuinfo_field(cpuinfo, "cpu family")
    return cpu and "amd" in vendor.lower() and family is not None and family.isdigit() and int(family) >= 26


def is_pocl(platform: str) -> bool:
    """Whether an OpenCL platform of this name is PoCL."""
    return "portable computing language" in platform.lower()


def images_in_host_memory(platform: str, cpu: bool, unified: bool, env: str | None = None) -> bool:
    """Whether the shading kernels write a frame's image straight into the numpy array that
    ``render`` returns (a ``CL_MEM_USE_HOST_PTR`` buffer around it), with no readback command:
    on PoCL's CPU devices, whose buffers made from a host pointer use that memory itself as
    the device's (PoCL's common driver: the device pointer is the host pointer), so the
    kernels' stores are in the array once their event completes. The OpenCL specification
    lets an implementation keep such a buffer elsewhere until it is mapped, so only PoCL on a
    CPU with host-unified memory qualifies, and ``Renderer`` checks the first such frame
    (render.py). On the AMD EPYC a frame took 0.74-0.96 of its wall time without the readback
    (bench/RESULTS.md, optimisation log). ``env``, the variable ``CLBUMP_HOST_IMAGES``,
    overrides: "1" or "0"."""
    if env in ("0", "1"):
        return env == "1"
    return cpu and unified and is_pocl(platform)


X86_64_LEVELS = (  # the psABI's micro-architecture levels, newest first, as /proc/cpuinfo names their features
    ("x86-64-v4", {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}),
    ("x86-64-v3", {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}),
    ("x86-64-v2", {"cx16", "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3"}),
)


def x86_64_level(flags: set[str]) -> str:
    """The newest x86-64 micro-architecture level (``x86-64-v4``, ``-v3``, ``-v2``, else
    ``x86-64``) whose features are all in ``flags`` (/proc/cpuinfo's names): a target CPU
    that every LLVM since 12 knows, and whose code runs on this CPU."""
    best, have = "x86-64", set()
    for name, features in reversed(X86_64_LEVELS):  # each level includes the ones below it
        have |= features
        if not have <= flags:
            break
        best = name
    return best


def cpuinfo_field(cpuinfo: str | None, name: str) -> str | None:
    """The first processor's field ``name`` ("flags", "cpu family", "model name", ...) in the
    text of /proc/cpuinfo, or None where its block (up to the first blank line after a field)
    has none."""
    seen_field = False
    for line in (cpuinfo or "").splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if seen_field:
                break  # the first processor's block has ended
            continue
        seen_field = True
        if key.strip() == name:
            return value.strip()
    return None


def cpu_flags(cpuinfo: str | None) -> set[str]:
    """The first processor's feature flags in the text of /proc/cpuinfo (empty if none)."""
    return set((cpuinfo_field(cpuinfo, "flags") or "").split())


_TARGET_CPUS: dict[int, str] = {}  # PoCL device record's address -> the name set there

# How much of PoCL's device record is searched: 3.0-rc2's is one heap block of 1,032 bytes
# (malloc_usable_size), its llvm_cpu word 80; words past it belong to other blocks, some of
# which hold a copy of that pointer, so a search past the record finds two.
POCL_DEVICE_WORDS = 128


def _readable_ranges() -> list[tuple[int, int]]:
    ranges = []
    with open("/proc/self/maps") as f:
        for line in f:
            span, perms = line.split()[:2]
            if perms.startswith("r"):
                lo, hi = span.split("-")
                ranges.append((int(lo, 16), int(hi, 16)))
    return ranges


def find_c_string_field(record: int, n_words: int, value: bytes, readable) -> int | None:
    """The address of the one pointer among the ``n_words`` 8-byte words at ``record`` that
    points to the NUL-terminated string ``value``, or None if none or several do.
    ``readable(address, n)`` says whether ``n`` bytes there may be read (a pointer is
    followed only where they may)."""
    import ctypes

    if not readable(record, 8 * n_words):
        return None
    words = (ctypes.c_uint64 * n_words).from_address(record)
    want = value + b"\0"
    hits = [i for i in range(n_words)
            if words[i] and readable(words[i], len(want)) and ctypes.string_at(words[i], len(want)) == want]
    return record + 8 * hits[0] if len(hits) == 1 else None


def name_pocl_target_cpu(device, cpuinfo: str | None, env: str | None) -> str | None:
    """Give pip's PoCL a target CPU that its compiler knows, where it has none.

    PoCL 3.0-rc2 (``pocl-binary-distribution`` 3.0, the newest on PyPI; LLVM 14) takes the
    device's CPU name from LLVM, whose 14 knows AMD's families up to 25 (Zen 3 and 4 as
    ``znver3``): on a newer one (Zen 5, family 26) it answers "generic", which PoCL hands
    clang as ``-target-cpu``, and clang, which has no x86 CPU of that name, refuses every
    build ("unknown target CPU 'generic'"). PoCL 3.1 and later read ``POCL_LLVM_CPU_NAME``
    and fall back by themselves; 3.0-rc2 has neither, and it checks its build options, so
    no ``-target-cpu`` can be passed. So here, on x86-64 only, where the device's record
    holds a pointer to "generic" (one such field in its first ``POCL_DEVICE_WORDS`` words),
    that pointer is set to ``env`` (the variable ``POCL_LLVM_CPU_NAME``, as later PoCLs read
    it) or else to the newest x86-64 level whose features ``cpuinfo`` lists
    (``x86_64_level``). PoCL keeps the name for the device's life and may free it: it is
    copied by the C library's ``strdup``. Returns the name set, or None where the device's
    CPU has a name already (every other PoCL, every other CPU) or none was found; a device
    named so once keeps its name for the process (``_TARGET_CPUS``)."""
    import bisect
    import ctypes
    import platform

    if device.int_ptr in _TARGET_CPUS:
        return _TARGET_CPUS[device.int_ptr]
    if platform.machine() not in ("x86_64", "AMD64") or not sys.platform.startswith("linux"):
        return None
    try:
        ranges = _readable_ranges()
    except OSError:
        return None

    starts = [lo for lo, _ in ranges]  # the kernel lists mappings in address order

    def readable(address, n):
        i = bisect.bisect_right(starts, address) - 1
        return i >= 0 and address + n <= ranges[i][1]

    field = find_c_string_field(device.int_ptr, POCL_DEVICE_WORDS, b"generic", readable)
    if field is None:
        return None
    name = env or x86_64_level(cpu_flags(cpuinfo))
    libc = ctypes.CDLL(None)
    libc.strdup.restype, libc.strdup.argtypes = ctypes.c_void_p, [ctypes.c_char_p]
    copy = libc.strdup(name.encode())
    if not copy:
        return None
    ctypes.c_void_p.from_address(field).value = copy
    _TARGET_CPUS[device.int_ptr] = name
    return name


class Runtime:
    """Context, profiling queue and the program cache.

    Attributes
    ----------
    ctx : pyopencl.Context
    queue : pyopencl.CommandQueue
        In-order, with profiling on (stage times come from event timestamps).
    device : pyopencl.Device
    build_seconds : float
        Total time spent building programs in this process.
    cpu : bool
        The device is a CPU (and not the checker, Oclgrind's device).
    pocl_cpu : bool
        The device is PoCL's CPU device (where clbump.h's library declarations and the
        compiling helper apply).
    target_cpu : str or None
        The CPU the kernels are compiled for where clbump had to name it for PoCL
        (``name_pocl_target_cpu``), else None (PoCL's own choice).
    pocl_affinity_asked : bool
        PoCL was asked to pin its worker threads, one per core (``pocl_worker_affinity``).
    fast_gathers : bool
        The shading kernels load texture taps by gathers (``fast_gathers``).
    float_tap_gathers : bool
        Emboss's passes load their taps, single floats, by gathers in the 8-lane build
        (``float_tap_gathers``).
    host_images : bool
        The shading kernels write images into the host arrays (``images_in_host_memory``).

    Parameters
    ----------
    kernel_dir : path-like, optional
        Build the kernels from this folder instead of the bundled ones (``bench/ab.py``
        runs two revisions' kernels side by side this way).
    """

    def __init__(self, kernel_dir=None):
        import pyopencl as cl

        self.cl = cl
        self.kernel_dir = None if kernel_dir is None else Path(kernel_dir)
        with pocl_worker_affinity() as self.pocl_affinity_asked:
            if os.environ.get("PYOPENCL_CTX"):
                self.ctx = cl.create_some_context(interactive=False)
            else:
                self.ctx = cl.Context([_pick_device(cl)])
        self.device = self.ctx.devices[0]
        cpuinfo = _read_text("/proc/cpuinfo")
        self.target_cpu = None
        if is_pocl(self.device.platform.name):
            self.target_cpu = name_pocl_target_cpu(self.device, cpuinfo, os.environ.get("POCL_LLVM_CPU_NAME"))
        self.queue = cl.CommandQueue(self.ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
        self._programs: dict[tuple[str, tuple[str, ...]], object] = {}
        self._kernels: dict[tuple, object] = {}  # by (source, entry, defines' items)
        self.build_seconds = 0.0
        self.checker = "oclgrind" in self.device.platform.name.lower()
        self.has_fp64 = bool(self.device.double_fp_config)
        self.cpu = cpu = self.device.type == cl.device_type.CPU and not self.checker
        self.pocl_cpu = cpu and is_pocl(self.device.platform.name)
        self._declares_builtins = None  # (declares_builtins)
        self.fast_gathers = fast_gathers(cpu, self.device.vendor, _read_text(GDS_STATUS),
                                         os.environ.get("CLBUMP_TAP_GATHERS"))
        self.float_tap_gathers = float_tap_gathers(cpu, self.device.vendor, cpuinfo,
                                                   os.environ.get("CLBUMP_TAP_GATHERS"))
        self.host_images = images_in_host_memory(self.device.platform.name, cpu, bool(self.device.host_unified_memory),
                                                 os.environ.get("CLBUMP_HOST_IMAGES"))
        # buffers made from host memory must start on the device's base address alignment
        self.base_align = max(int(self.device.mem_base_addr_align) // 8, 16)
        self._description = None

    def describe(self) -> str:
        """Platform, version and device, in one line (queried once: it is in every report)."""
        if self._description is None:
            d = self.device
            self._description = (f"{d.platform.name} {d.platform.version.strip()} / {d.name.strip()} "
                                 f"({d.max_compute_units} compute units"
                                 + (f"; kernels for {self.target_cpu})" if self.target_cpu else ")"))
        return self._description

    def program(self, name: str, defines: dict | None = None):
        """The built program ``kernels/<name>`` for these ``-D`` defines (cached)."""
        opts = tuple(sorted(f"-D{k}" if v is True else f"-D{k}={v}" for k, v in (defines or {}).items() if v is not False))
        if self.checker:
            opts = opts + ("-DCHECKER",)
        if self.target_cpu is not None:
            # PoCL's cache keys a build on the device's CPU as it started ("generic"): the name
            # set since goes in the options, so that another name cannot reuse its binaries
            opts = opts + (f"-DCLBUMP_TARGET_CPU={self.target_cpu}",)
        declared = self.declares_builtins()
        key = (name, opts + DECLARED_BUILTINS_OPTIONS if declared else opts)
        prog = self._programs.get(key)
        if prog is None:
            t0 = time.perf_counter()
            source = kernel_source(name, self.kernel_dir)
            try:
                prog = self._build(source, key[1])
            except self.cl.Error:
                if not declared:
                    raise
                # the declarations do not build here (a PoCL that puts less in front of a
                # program): this and every later program keep opencl-c.h
                # (none was built without them before: the setting only ever turns off here)
                self._declares_builtins = False
                key = (name, opts)
                prog = self._build(source, opts)
            self.build_seconds += time.perf_counter() - t0
            self._programs[key] = prog
        return prog

    def _build(self, source: str, opts: tuple):
        # arg info: the kernels' scalar parameter types, for scalar_arg_dtypes (kernel()).
        # The checker builds unoptimised: Oclgrind's own LLVM canonicalises the lanes'
        # masks (n - sext(cmp) into n + zext(cmp)), and Oclgrind then extends a true
        # lane of a vector compare to 255, not 1. Optimised, setup culled every triangle
        # there, so the checker saw no pixel drawn; unoptimised, its images have PoCL's
        # bits (tests/test_oclgrind.py).
        unoptimised = ["-cl-opt-disable"] if self.checker else []
        return self.cl.Program(self.ctx, source).build(
            options=list(opts) + ["-cl-std=CL1.2", "-cl-kernel-arg-info"] + unoptimised)

    def declares_builtins(self) -> bool:
        """Whether programs are built with the OpenCL C library's declarations from clbump.h
        instead of Clang's opencl-c.h (``DECLARED_BUILTINS_OPTIONS``): on PoCL's CPU device, not
        with ``CLBUMP_DECLARED_BUILTINS=0``, where the header has the declarations (another
        revision's, ``kernel_dir``, may not), and until a build with them fails. That happens
        where PoCL does not put opencl-c.h's base header in front of a program (another PoCL):
        ``program`` then builds that program again as PoCL has it, and every later one. (No
        probe build decides it first: that was a small program's build, about 0.1 s in a cold
        process.)"""
        if self._declares_builtins is None:
            base = data_dir("kernels") if self.kernel_dir is None else self.kernel_dir
            self._declares_builtins = (self.pocl_cpu and os.environ.get(ENV_DECLARED_BUILTINS) != "0"
                                       and "#ifdef DECLARED_BUILTINS" in (base / "clbump.h").read_text())
        return self._declares_builtins

    def kernel(self, name: str, entry: str, defines: dict | None = None):
        """A ``cl.Kernel`` object, one per (program, entry, defines as given), kept for reuse.

        Looked up by the defines' items as the caller ordered them, before the program's
        sorted options are formatted: a frame asks for two or three kernels, and formatting
        the options was about 5 us a lookup (a 256 x 256 frame is 0.3 ms)."""
        key = (name, entry, tuple(defines.items()) if defines else ())
        k = self._kernels.get(key)
        if k is None:
            k = self.cl.Kernel(self.program(name, defines), entry)
            # With its scalar types declared, pyopencl packs a kernel's arguments in one
            # generated function: ~1 us for 20 arguments, where its generic path takes
            # ~10 us per numpy scalar: 0.1 ms of a 1 ms frame at 256 x 256.
            k.set_scalar_arg_dtypes(scalar_arg_dtypes(self.cl, k))
            self._kernels[key] = k
        return k

    def buffer(self, array_or_nbytes, write: bool = True):
        """A device buffer: from a numpy array (copied) or of a byte size."""
        mf = self.cl.mem_flags
        flags = mf.READ_WRITE if write else mf.READ_ONLY
        if isinstance(array_or_nbytes, np.ndarray):
            a = np.ascontiguousarray(array_or_nbytes)
            return self.cl.Buffer(self.ctx, flags | mf.COPY_HOST_PTR, hostbuf=a if a.nbytes else np.zeros(1, a.dtype))
        return self.cl.Buffer(self.ctx, flags, max(int(array_or_nbytes), 4))

    def host_buffer(self, array: np.ndarray):
        """A write-only device buffer whose memory is ``array``'s (``CL_MEM_USE_HOST_PTR``):
        C-contiguous, its start aligned to ``base_align``. Only where ``host_images`` do
        the kernels' stores reach the array without a map (``images_in_host_memory``)."""
        if not array.flags.c_contiguous or array.__array_interface__["data"][0] % self.base_align:
            raise ValueError(f"a host buffer needs a C-contiguous array aligned to {self.base_align} bytes")
        mf = self.cl.mem_flags
        return self.cl.Buffer(self.ctx, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=array)

    # Launches: ``launch`` sets a kernel's arguments and enqueues it now (for the work done once
    # per mesh or texture); a frame's stages record theirs instead (pipeline.Events) and enqueue
    # them together. Both size their grids with the ``grid_*`` functions.
    @staticmethod
    def grid_1d(n_items: int):
        """(global, local) sizes of a 1-D kernel over ``n_items``, padded to the work-group size."""
        return (max(LOCAL_SIZE, -(-int(n_items) // LOCAL_SIZE) * LOCAL_SIZE),), (LOCAL_SIZE,)

    @staticmethod
    def grid_image(width: int, height: int, local=(8, 8)):
        """(global, local) sizes of an image-space kernel: a 2D grid of work-groups of ``local``
        items over ``width`` x ``height`` items (padded)."""
        return (-(-int(width) // local[0]) * local[0], -(-int(height) // local[1]) * local[1]), local

    @staticmethod
    def grid_runs(cols: int, rows: int, width: int, height: int):
        """(global, local) sizes of an image-space kernel whose work-items take runs of ``cols`` x
        ``rows`` pixels (``RUN_COLS`` x ``RUN_ROWS`` in clbump.h): a 2D grid of (width / cols) x
        (height / rows) items, in work-groups of 64 that cover 8 rows of the image (8 x 8
        items of one pixel, 16 x 4 of 4 x 2 pixels). A work-group's pixels in 8 long rows,
        not 16 short ones, matter where a pass is bound by memory: 4 x 2 runs in groups of
        8 x 8 items took 1.17-1.30x the time of 8 x 1 runs on the plane at 1024, in 16 x 4
        1.02-1.04x (bench/RESULTS.md, optimisation log)."""
        return Runtime.grid_image(-(-int(width) // cols), -(-int(height) // rows), local=(8 * rows, 8 // rows))

    def enqueue(self, kernel, grid, *args):
        """Set ``kernel``'s arguments and enqueue it on ``grid`` ((global, local) sizes)."""
        kernel.set_args(*args)
        return self.cl.enqueue_nd_range_kernel(self.queue, kernel, *grid)

    def launch(self, kernel, n_items: int, *args):
        """Enqueue a 1-D kernel over ``n_items`` (padded to the work-group size)."""
        return self.enqueue(kernel, self.grid_1d(n_items), *args)


def scalar_arg_dtypes(cl, kernel) -> list:
    """numpy dtypes of a kernel's by-value parameters, None for its buffers (from the
    program's arg info: ``-cl-kernel-arg-info``)."""
    from pyopencl import cltypes

    types = {"float": np.float32, "int": np.int32, "uint": np.uint32, "float2": cltypes.float2,
             "float4": cltypes.float4}
    dtypes = []
    for i in range(kernel.num_args):
        if kernel.get_arg_info(i, cl.kernel_arg_info.ADDRESS_QUALIFIER) != cl.kernel_arg_address_qualifier.PRIVATE:
            dtypes.append(None)  # a buffer
            continue
        name = kernel.get_arg_info(i, cl.kernel_arg_info.TYPE_NAME).rstrip("\0").strip()
        if name not in types:
            raise TypeError(f"kernel {kernel.function_name}: parameter {i} has type {name!r}, not in scalar_arg_dtypes")
        dtypes.append(types[name])
    return dtypes


@contextmanager
def pocl_worker_affinity():
    """Ask PoCL to pin its worker threads, thread i to core i, while it starts them.

    PoCL's pthread device wakes all its workers for each kernel and lets them take the
    work-groups in chunks. Unpinned, on this project's 2-core machine, Linux often woke
    both workers on the same core once the calling thread had been busy for a while
    (20 ms of numpy), and went on doing so for the next dozen frames: one core then ran
    the whole kernel, in twice the time. A 256 x 256 frame after such work took 1.06-1.18
    ms unpinned and 0.64-0.82 ms pinned; at 1024 and up pinning changed nothing
    (bench/RESULTS.md, optimisation log, sixth session).

    Yields whether it asked: PoCL's own switch ``POCL_AFFINITY`` is set to 1 only while
    the device starts, and only when the user has not set it (``POCL_AFFINITY=0`` turns
    this off) and when pinning thread i to core i is possible: on Linux, with every
    online core, numbered from 0, allowed to this process (PoCL pins by index, and a
    core outside the allowed set would fail), and no more PoCL threads asked for than
    cores. Other OpenCL platforms ignore the variable; a PoCL already started in this
    process keeps its threads as they are.
    """
    asked = "POCL_AFFINITY" not in os.environ and _can_pin_by_index()
    if asked:
        os.environ["POCL_AFFINITY"] = "1"
    try:
        yield asked
    finally:
        if asked:
            del os.environ["POCL_AFFINITY"]  # the device has read it; child processes do not inherit it


def _can_pin_by_index() -> bool:
    if not sys.platform.startswith("linux") or not hasattr(os, "sched_getaffinity"):
        return False
    n = os.cpu_count() or 0
    for name in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT"):  # PoCL's thread counts, old and new name
        threads = os.environ.get(name, "")
        if threads and (not threads.isdigit() or int(threads) > n):
            return False
    return n > 1 and os.sched_getaffinity(0) == set(range(n))


def _pick_device(cl):
    devices = []
    for p in cl.get_platforms():
        try:
            devices += [(p, d) for d in p.get_devices()]
        except cl.Error:
            continue
    if not devices:
        raise RuntimeError("no OpenCL device found: install pocl-binary-distribution (pip install pyopencl[pocl])")

    def rank(pd):
        p, d = pd
        pocl = is_pocl(p.name) or "pocl" in p.version.lower()
        return (not pocl, d.type != cl.device_type.CPU)

    return sorted(devices, key=rank)[0][1]


@lru_cache(maxsize=1)
def get_runtime() -> Runtime:
    """The process-wide runtime (created on first use)."""
    return Runtime()


def event_ms(event) -> float:
    """Device time of a finished event, in milliseconds."""
    return (event.profile.end - event.profile.start) * 1e-6
