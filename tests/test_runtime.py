"""The runtime's request that PoCL pin its worker threads (runtime.pocl_worker_affinity)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from clbump import geometry, pipeline, runtime


@pytest.fixture
def all_cores(monkeypatch):
    """A Linux process allowed every one of 4 cores, and no POCL_ variables set."""
    monkeypatch.setattr(runtime.sys, "platform", "linux")
    monkeypatch.setattr(runtime.os, "cpu_count", lambda: 4)
    monkeypatch.setattr(runtime.os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    monkeypatch.delenv("POCL_AFFINITY", raising=False)
    monkeypatch.delenv("POCL_MAX_PTHREAD_COUNT", raising=False)
    monkeypatch.delenv("POCL_CPU_MAX_CU_COUNT", raising=False)
    return monkeypatch


def test_affinity_is_set_only_while_the_device_starts(all_cores):
    with runtime.pocl_worker_affinity() as asked:
        assert asked
        assert os.environ["POCL_AFFINITY"] == "1"
    assert "POCL_AFFINITY" not in os.environ


def test_affinity_is_removed_even_if_the_device_fails_to_start(all_cores):
    with pytest.raises(RuntimeError):
        with runtime.pocl_worker_affinity():
            raise RuntimeError("no device")
    assert "POCL_AFFINITY" not in os.environ


@pytest.mark.parametrize("value", ["0", "1"])
def test_the_users_pocl_affinity_is_kept(all_cores, value):
    all_cores.setenv("POCL_AFFINITY", value)
    with runtime.pocl_worker_affinity() as asked:
        assert not asked
        assert os.environ["POCL_AFFINITY"] == value
    assert os.environ["POCL_AFFINITY"] == value


@pytest.mark.parametrize("allowed", [{1, 2, 3}, {0, 1}, {2, 3}, {0, 1, 2, 3, 4}])
def test_no_pinning_unless_every_core_is_allowed(all_cores, allowed):
    # PoCL pins thread i to core i: a core the process may not use would fail
    all_cores.setattr(runtime.os, "sched_getaffinity", lambda pid: allowed, raising=False)
    with runtime.pocl_worker_affinity() as asked:
        assert not asked
        assert "POCL_AFFINITY" not in os.environ


@pytest.mark.parametrize("name", ["POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT"])
@pytest.mark.parametrize("threads, expected", [("2", True), ("4", True), ("5", False), ("x", False)])
def test_no_pinning_of_more_threads_than_cores(all_cores, name, threads, expected):
    all_cores.setenv(name, threads)
    with runtime.pocl_worker_affinity() as asked:
        assert asked is expected


def test_no_pinning_off_linux_or_on_one_core(all_cores):
    all_cores.setattr(runtime.sys, "platform", "darwin")
    assert not runtime._can_pin_by_index()
    all_cores.setattr(runtime.sys, "platform", "linux")
    all_cores.setattr(runtime.os, "cpu_count", lambda: 1)
    all_cores.setattr(runtime.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert not runtime._can_pin_by_index()


CHILD = """
import json, os
from clbump.runtime import get_runtime
rt = get_runtime()
tasks = f"/proc/{os.getpid()}/task"
single = []
for t in os.listdir(tasks):
    if int(t) != os.getpid():
        cpus = os.sched_getaffinity(int(t))
        if len(cpus) == 1:
            single.extend(cpus)
print(json.dumps({"asked": rt.pocl_affinity_asked, "pocl": "portable computing language" in rt.device.platform.name.lower(),
                  "units": rt.device.max_compute_units, "pinned_to": sorted(single),
                  "env": os.environ.get("POCL_AFFINITY")}))
"""


def test_pocl_workers_are_pinned_one_per_core():
    """In a fresh process (PoCL starts its threads once per process): the runtime's PoCL
    workers each run on one core of their own, and the variable is gone afterwards."""
    if not sys.platform.startswith("linux") or os.environ.get("PYOPENCL_CTX") or "POCL_AFFINITY" in os.environ:
        pytest.skip("pinning is asked for on Linux, on the default device, when POCL_AFFINITY is unset")
    n = os.cpu_count() or 0
    if n < 2 or os.sched_getaffinity(0) != set(range(n)):
        pytest.skip(f"this process may not use every one of the {n} cores, so PoCL is not asked to pin")
    env = {k: v for k, v in os.environ.items() if k not in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT")}
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    info = json.loads(out.stdout.strip().splitlines()[-1])
    if not info["pocl"]:
        pytest.skip("the default OpenCL device is not PoCL's")
    assert info["asked"]
    assert info["env"] is None
    assert info["pinned_to"] == list(range(info["units"]))


def test_a_runtime_builds_the_kernels_of_its_kernel_dir(tmp_path):
    """Runtime(kernel_dir=...) builds that folder's sources, not the bundled ones (bench/ab.py's A
    side): a copy whose blinn leaves the background at 0.5 shows it where the bundled one shows
    the scene's background."""
    import shutil

    from clbump.render import Renderer
    from clbump.resources import data_dir
    from conftest import make_scene

    kernels = tmp_path / "kernels"
    shutil.copytree(str(data_dir("kernels")), kernels)
    shade = (kernels / "shade.cl").read_text()
    assert "lanef value = background;" in shade
    (kernels / "shade.cl").write_text(shade.replace("lanef value = background;", "lanef value = 0.5f;"))
    scene = make_scene("sphere.obj", size=(48, 48))
    default = Renderer(runtime.Runtime())
    bundled, _ = default.render(scene)
    copied, _ = Renderer(runtime.Runtime(kernel_dir=kernels)).render(scene)
    background = default.triangle_ids(scene) < 0
    assert background.any() and not background.all()
    assert np.all(bundled[background] == scene.background)
    assert np.all(copied[background] == 0.5)
    assert np.array_equal(copied[~background], bundled[~background])


def _kernels_copy(tmp_path, header_edit):
    import shutil

    from clbump.resources import data_dir

    kernels = tmp_path / "kernels"
    shutil.copytree(str(data_dir("kernels")), kernels)
    header = (kernels / "clbump.h").read_text()
    (kernels / "clbump.h").write_text(header_edit(header))
    return kernels


def test_programs_declare_the_builtins_on_pocls_cpu_unless_asked_not_to(monkeypatch):
    """The bundled header's declarations build on PoCL's CPU device, and its programs are built
    with them (opencl-c.h skipped); CLBUMP_DECLARED_BUILTINS=0 keeps opencl-c.h."""
    rt = runtime.Runtime()
    if not rt.pocl_cpu:
        pytest.skip(f"the declarations are for PoCL's CPU device, not {rt.describe()}")
    assert rt.declares_builtins()
    declared = set(runtime.DECLARED_BUILTINS_OPTIONS)
    rt.program("accum.cl")
    assert [declared <= set(opts) for name, opts in rt._programs] == [True]
    monkeypatch.setenv(runtime.ENV_DECLARED_BUILTINS, "0")
    kept = runtime.Runtime()
    assert not kept.declares_builtins()
    kept.program("accum.cl")
    assert [declared & set(opts) for name, opts in kept._programs] == [set()]


@pytest.mark.parametrize("edit", ["no declarations", "declarations that do not build"])
def test_programs_keep_opencl_c_h_where_the_declarations_are_missing_or_fail(tmp_path, edit):
    """Another revision's header, without the declarations, is never built with them;
    declarations that do not build (as with a PoCL that puts less in front of a program) fail
    the first build, which is built again with opencl-c.h, and so is every later program. Either
    way the programs build and render the bundled kernels' image."""
    from clbump.render import Renderer
    from conftest import make_scene

    rt = runtime.Runtime()
    if not rt.pocl_cpu:
        pytest.skip(f"the declarations are for PoCL's CPU device, not {rt.describe()}")
    if edit == "no declarations":
        kernels = _kernels_copy(tmp_path, lambda h: h.replace("#ifdef DECLARED_BUILTINS", "#ifdef NO_SUCH_DEFINE"))
    else:
        kernels = _kernels_copy(tmp_path, lambda h: h.replace("size_t OVLD CNFN get_global_id(uint dimindx);",
                                                              "size_t OVLD CNFN get_global_id(no_such_type dimindx);"))
    other = runtime.Runtime(kernel_dir=kernels)
    assert other.declares_builtins() == (edit != "no declarations")  # nothing built yet
    scene = make_scene("sphere.obj", size=(40, 32))
    image, _ = Renderer(other).render(scene)
    assert not other.declares_builtins()
    assert len(other._programs) >= 2  # raster.cl and shade.cl
    assert not any(set(runtime.DECLARED_BUILTINS_OPTIONS) & set(opts) for _, opts in other._programs)
    assert np.array_equal(image, Renderer(rt).render(scene)[0])


# A function definition's first line, at the start of a line, that is neither static nor a
# kernel (ALWAYS_INLINE is static inline: clbump.h)
_NOT_STATIC = re.compile(r"^(?!static\b|__kernel\b|ALWAYS_INLINE\b|typedef\b)[A-Za-z_][\w \t*]*?\b(\w+)\s*\((?!.*;\s*$)")


def test_kernel_functions_are_static_but_one():
    """Every function in kernels/ but the kernels is static: PoCL builds with -Dinline=, so an
    inline function is an external definition that each program including it compiles, called or
    not (the default scene's builds took 0.43 s static, 0.64 s external, to the same machine code).
    The one exception, kept external so that its build's code stays as measured, is shade.cl's
    geometric_normal_lanes (its comment says why)."""
    from clbump.resources import data_dir

    kernels = data_dir("kernels")
    header = (kernels / "clbump.h").read_text()
    defines = re.findall(r"^#define ALWAYS_INLINE (.*)$", header, re.M)
    assert len(defines) == 2 and all(d.startswith("static inline") for d in defines), defines
    external = [(path.name, m.group(1)) for path in sorted(kernels.iterdir()) if path.suffix in (".cl", ".h")
                for m in map(_NOT_STATIC.match, path.read_text().splitlines()) if m]
    assert external == [("shade.cl", "geometric_normal_lanes")]
    assert _NOT_STATIC.match("inline float dot3(float3 a, float3 b) { return 0.0f; }")
    assert _NOT_STATIC.match("float8 lanes_min(int8 v) {") and not _NOT_STATIC.match("float8 lanes_min(int8 v);")


def _kernel_define(name: str, source: str) -> float:
    """The value of ``#define name`` in kernels/``source``: a float literal (1e-12f, 0x1p24f) as
    the float32 it is, an integer or a double as it reads."""
    from clbump.resources import data_dir

    (text,) = re.findall(rf"^#define {name} (\S+)", (data_dir("kernels") / source).read_text(), re.M)
    single = text.endswith("f") and not re.fullmatch(r"0x[0-9a-fA-F]+", text)
    digits = text[:-1] if single else text
    value = float.fromhex(digits) if digits.startswith("0x") else float(digits)
    return float(np.float32(value)) if single else value


@pytest.mark.parametrize("name, source, host", [
    ("TEX_PAD", "clbump.h", lambda: pipeline.TEX_PAD),
    ("UV_LIMIT", "clbump.h", lambda: pipeline.UV_LIMIT),
    ("LOCAL_EDGE_FLOAT4S", "clbump.h", lambda: pipeline.LOCAL_EDGE_FLOAT4S),
    ("CORNER_RECORD_FLOAT4S", "shade.cl", lambda: pipeline.CORNER_RECORD_BYTES / 16),
    ("CLEAR_KEYS", "raster.cl", lambda: pipeline.CLEAR_KEYS),
    ("UV_DET_EPS", "tangent.cl", lambda: np.float32(geometry.UV_DET_EPS)),  # (a float32 there)
    ("FIX_DIR", "tangent.cl", lambda: pipeline.FIXED_ONE),
])
def test_constants_written_twice_agree(name, source, host):
    """The constants that both the host and a kernel source spell out (a -D option for each
    would put them in every build's options, and in PoCL's cache keys): the same value in
    both, as float32 where the kernel's is a float."""
    assert _kernel_define(name, source) == float(host()), name


# -- a target CPU for PoCL where its LLVM has no name for the host's ----------------------

V2 = {"cx16", "lahf_lm", "popcnt", "sse4_1", "sse4_2", "ssse3"}
V3 = V2 | {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}
V4 = V3 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}


@pytest.mark.parametrize("flags, level", [
    (V4 | {"sse2", "avx512vbmi"}, "x86-64-v4"),
    (V4 - {"avx512vl"}, "x86-64-v3"),            # AVX-512 without VL is not level 4
    (V3, "x86-64-v3"),
    (V3 - {"movbe"}, "x86-64-v2"),
    ({"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}, "x86-64"),  # levels are cumulative
    (V2 - {"popcnt"}, "x86-64"),
    (set(), "x86-64"),
])
def test_x86_64_level_is_the_newest_whose_features_the_cpu_lists(flags, level):
    assert runtime.x86_64_level(flags) == level


def test_cpu_flags_are_read_from_cpuinfo():
    text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nflags\t\t: fpu sse2 avx2\n\nprocessor\t: 1\nflags\t: fpu\n"
    assert runtime.cpu_flags(text) == {"fpu", "sse2", "avx2"}
    assert runtime.cpu_flags("processor\t: 0\n") == set()
    assert runtime.cpu_flags(None) == set()


def _record(*strings):
    """A fake device record: 16 words, word i pointing to strings[i] (None: a null word), and
    the buffers that keep the strings alive."""
    import ctypes

    words = (ctypes.c_uint64 * 16)()
    keep = []
    for i, s in enumerate(strings):
        if s is not None:
            buf = ctypes.create_string_buffer(s)
            keep.append(buf)
            words[i] = ctypes.addressof(buf)
    return words, keep


def _everything_readable(address, n):
    return True


def test_the_one_field_pointing_to_the_string_is_found():
    import ctypes

    words, keep = _record(b"x86_64-unknown-linux-gnu", None, b"generics", b"generic", b"avx512")
    base = ctypes.addressof(words)
    assert runtime.find_c_string_field(base, 16, b"generic", _everything_readable) == base + 8 * 3
    assert runtime.find_c_string_field(base, 3, b"generic", _everything_readable) is None  # not within 3 words


def test_no_field_is_taken_where_two_point_to_the_string_or_none_does():
    import ctypes

    words, keep = _record(b"generic", None, b"generic")
    assert runtime.find_c_string_field(ctypes.addressof(words), 16, b"generic", _everything_readable) is None
    words, keep = _record(b"znver3", b"")
    assert runtime.find_c_string_field(ctypes.addressof(words), 16, b"generic", _everything_readable) is None


def test_words_that_are_not_readable_pointers_are_not_followed():
    """A word that is no pointer into readable memory is never dereferenced (that would crash
    the process): the search asks ``readable`` first, and skips it."""
    import ctypes

    words, keep = _record(None, b"generic")
    words[0] = 0xDEAD0000  # unmapped: reading it would be a segmentation fault
    good = ctypes.addressof(keep[0])
    asked = []

    def readable(address, n):
        asked.append(address)
        return address != 0xDEAD0000

    assert runtime.find_c_string_field(ctypes.addressof(words), 16, b"generic", readable) == ctypes.addressof(words) + 8
    assert 0xDEAD0000 in asked and good in asked
    assert runtime.find_c_string_field(ctypes.addressof(words), 16, b"generic", lambda a, n: False) is None


linux_x86_64 = pytest.mark.skipif(
    not sys.platform.startswith("linux") or os.uname().machine != "x86_64",
    reason="the target CPU is named only on Linux x86-64 (the platform of pip's PoCL 3.0-rc2 builds)")


@pytest.fixture
def fresh_names(monkeypatch):
    """The process's record of devices named so far, empty (a fake record's address may be one
    that an earlier test's had)."""
    monkeypatch.setattr(runtime, "_TARGET_CPUS", {})


class _FakeDevice:
    def __init__(self, words):
        import ctypes

        self.int_ptr = ctypes.addressof(words)


@linux_x86_64
def test_a_generic_cpu_name_is_replaced_by_the_cpus_level_or_the_users_name(fresh_names):
    import ctypes

    cpuinfo = "flags\t: " + " ".join(sorted(V3)) + "\n"
    words, keep = _record(b"x86_64-unknown-linux-gnu", b"generic", b"avx2")
    assert runtime.name_pocl_target_cpu(_FakeDevice(words), cpuinfo, None) == "x86-64-v3"
    assert ctypes.string_at(words[1]) == b"x86-64-v3"
    assert ctypes.string_at(words[0]) == b"x86_64-unknown-linux-gnu" and ctypes.string_at(words[2]) == b"avx2"
    again = runtime.name_pocl_target_cpu(_FakeDevice(words), cpuinfo, "x86-64-v2")
    assert again == "x86-64-v3" and ctypes.string_at(words[1]) == b"x86-64-v3"  # named once a process
    words, keep = _record(b"generic")
    assert runtime.name_pocl_target_cpu(_FakeDevice(words), cpuinfo, "znver3") == "znver3"
    assert ctypes.string_at(words[0]) == b"znver3"


@linux_x86_64
def test_a_cpu_with_a_name_is_left_alone(fresh_names):
    words, keep = _record(b"x86_64-unknown-linux-gnu", b"znver3")
    before = list(words)
    assert runtime.name_pocl_target_cpu(_FakeDevice(words), "flags\t: avx2\n", "x86-64-v2") is None
    assert list(words) == before


TARGET_CHILD = """
import json
import numpy as np
from clbump.runtime import get_runtime
from clbump.render import Renderer
import conftest
rt = get_runtime()
img, rep = Renderer(rt).render(conftest.make_scene("sphere.obj", size=(48, 48)))
print(json.dumps({"target": rt.target_cpu, "describe": rt.describe(), "image": img.tolist()}))
"""


def _child(env_extra):
    env = {k: v for k, v in os.environ.items() if k != "POCL_LLVM_CPU_NAME"}
    env.update(env_extra)
    env["PYTHONPATH"] = os.pathsep.join([os.path.dirname(__file__)] + [p for p in [env.get("PYTHONPATH")] if p])
    out = subprocess.run([sys.executable, "-c", TARGET_CHILD], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@linux_x86_64
def test_pocl_builds_on_a_cpu_its_llvm_cannot_name():
    """On a CPU that pip's PoCL's LLVM 14 calls "generic" (AMD Zen 5, family 26), every build
    failed ("unknown target CPU 'generic'"). In a fresh process the runtime names the CPU by its
    level and renders; where that is x86-64-v4, POCL_LLVM_CPU_NAME=x86-64-v3 picks the level
    below, whose kernels render the same scene (to float32 rounding: the two may contract
    different products into FMAs). (A level below PoCL's kernel library, chosen by the CPU's
    features, builds programs without their kernels.)"""
    if os.environ.get("PYOPENCL_CTX"):
        pytest.skip("PYOPENCL_CTX picks the device")
    first = _child({})
    if first["target"] is None:
        pytest.skip(f"PoCL names this CPU itself, or the device is not PoCL's: {first['describe']}")
    flags = runtime.cpu_flags(runtime._read_text("/proc/cpuinfo"))
    assert first["target"] == runtime.x86_64_level(flags)
    assert f"kernels for {first['target']}" in first["describe"]
    a = np.array(first["image"])
    assert np.isfinite(a).all() and a.std() > 0.01
    if first["target"] == "x86-64-v4":
        other = _child({"POCL_LLVM_CPU_NAME": "x86-64-v3"})
        assert other["target"] == "x86-64-v3"
        assert np.abs(a - np.array(other["image"])).max() < 1e-4


def test_cpuinfo_fields_are_the_first_processors():
    """A field is read from the first processor's block only: where that block has none, a
    later processor's is not taken for it."""
    text = "\nprocessor\t: 0\ncpu family\t: 25\n\nprocessor\t: 1\ncpu family\t: 26\nmodel name\t: other\n"
    assert runtime.cpuinfo_field(text, "cpu family") == "25"
    assert runtime.cpuinfo_field(text, "model name") is None
    assert runtime.cpuinfo_field(None, "flags") is None
