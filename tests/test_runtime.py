"""The runtime's request that PoCL pin its worker threads (runtime.pocl_worker_affinity)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from clbump import runtime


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
