"""Cold and warm start of ``clbump render`` as a whole process, with and without the helper
that compiles the scene's kernels on the second core (``clbump/warmup.py``).

    python bench/cold.py [--runs 5] [--python PATH] [--against NAME=VALUE | --base-python PATH]
                         [--out cold.json] [-- RENDER ARGS...]

Each run renders once with ``CLBUMP_COMPILE_AHEAD=0`` (no helper) and once with the helper,
which first alternating, each from empty kernel caches of its own (``XDG_CACHE_HOME`` and
``POCL_CACHE_DIR`` in a new temporary folder: PoCL's kernel cache and pyopencl's binary cache
both live there, so the user's own caches are neither used nor touched), then once more from the
caches that render left ("warm"). The time is the process's wall time, from its start to its
exit, as a user would see it. "paired" is the median over runs of the helper's cold time over
the time without it in the same run. Every image must be the same bytes.

``--against NAME=VALUE`` also renders each side with that variable in the environment, in the
same run, the four sides in an order that alternates run by run; "paired" then also gives, for
each side, the median of its time with the variable over its time without (a setting A/B'd
from one install: ``--against CLBUMP_DECLARED_BUILTINS=0``). ``--base-python PATH`` does the same
with another install's interpreter in place of the variable (a revision A/B'd against a clean
clone of the one before it, each ``pip install .``-ed in a venv of its own).

``--python`` runs another interpreter's clbump (a fresh ``pip install .`` in its own venv);
the processes run in an empty folder, so they import the installed package, not this tree.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from run import code_info, machine_info  # noqa: E402


def helpers_of(cache: str) -> list[int]:
    """Pids of the helper processes (``python -m clbump.warmup``) whose caches are ``cache``."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc") if os.path.isdir("/proc") else ()):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if b"clbump.warmup" not in f.read():
                    continue
            with open(f"/proc/{pid}/environ", "rb") as f:
                if f"XDG_CACHE_HOME={cache}".encode() in f.read().split(b"\0"):
                    pids.append(int(pid))
        except OSError:
            continue
    return pids


def render_once(python: str, args: list[str], cache: str, workdir: str, helper: bool,
                extra_env: dict | None = None) -> tuple[float, bytes]:
    """One ``clbump render`` process, with ``extra_env`` added to this process's environment:
    (wall seconds, the PNG's bytes). Waits for its helper to exit too (it stops at its next
    kernel once the render is done), so that no run overlaps the next."""
    env = dict(os.environ, XDG_CACHE_HOME=cache, POCL_CACHE_DIR=os.path.join(cache, "pocl"),
               CLBUMP_COMPILE_AHEAD="1" if helper else "0", **(extra_env or {}))
    out = os.path.join(workdir, "out.png")
    t0 = time.perf_counter()
    proc = subprocess.run([python, "-m", "clbump", "render", *args, "-o", out], cwd=workdir, env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"clbump render failed ({proc.returncode}): {proc.stderr.strip()}")
    if not os.path.isdir("/proc"):  # no way to see the helper here: give it time to stop
        time.sleep(2.0)
    deadline = time.monotonic() + 60
    while helpers_of(cache) and time.monotonic() < deadline:
        time.sleep(0.05)
    with open(out, "rb") as f:
        return wall, f.read()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--python", default=sys.executable, help="interpreter whose clbump to run")
    ap.add_argument("--against", metavar="NAME=VALUE",
                    help="also render each side with this environment variable, paired run by run")
    ap.add_argument("--base-python", metavar="PATH",
                    help="also render each side with this interpreter's clbump, paired run by run")
    ap.add_argument("--out", help="write the results as JSON here")
    ap.add_argument("render_args", nargs="*", help="after --: arguments of clbump render (default: none, the "
                                                   "bundled default scene)")
    a = ap.parse_args(argv)
    if a.against and a.base_python:
        ap.error("give --against or --base-python, not both")
    sides = [("helper", True, a.python, {}), ("alone", False, a.python, {})]
    # the other sides' (interpreter, environment), their label, and what they are paired against
    against = paired_with = None
    if a.against:
        name, eq, value = a.against.partition("=")
        if not name or not eq:
            ap.error(f"--against {a.against!r}: give NAME=VALUE")
        other, against, paired_with = (a.python, {name: value}), f"with {a.against}", "without it"
    elif a.base_python:
        other, against, paired_with = (a.base_python, {}), f"the base ({a.base_python})", "this install"
    if against:
        sides += [("helper_against", True, *other), ("alone_against", False, *other)]
    results = {"machine": machine_info(), "code": code_info(), "python": a.python, "render_args": a.render_args,
               "against": a.against, "base_python": a.base_python, "runs": []}
    images = set()
    work = tempfile.mkdtemp(prefix="clbump-cold-")
    try:
        for i in range(a.runs):
            row = {}
            for name, helper, python, extra_env in (sides if i % 2 == 0 else sides[::-1]):
                cache = tempfile.mkdtemp(prefix="cache-", dir=work)
                row[name + "_cold_s"], png = render_once(python, a.render_args, cache, work, helper, extra_env)
                images.add(png)
                row[name + "_warm_s"], png = render_once(python, a.render_args, cache, work, helper, extra_env)
                images.add(png)
                shutil.rmtree(cache, ignore_errors=True)
            row["paired"] = row["helper_cold_s"] / row["alone_cold_s"]
            line = (f"run {i + 1}: cold {row['alone_cold_s']:.2f} s alone, {row['helper_cold_s']:.2f} s with the "
                    f"helper ({row['paired']:.3f}); warm {row['alone_warm_s']:.2f} / {row['helper_warm_s']:.2f} s")
            if against:
                for side in ("helper", "alone"):
                    row[f"{side}_against_paired"] = row[f"{side}_against_cold_s"] / row[f"{side}_cold_s"]
                line += (f"; {against}: cold {row['alone_against_cold_s']:.2f} s alone "
                         f"({row['alone_against_paired']:.3f}), {row['helper_against_cold_s']:.2f} s with the helper "
                         f"({row['helper_against_paired']:.3f})")
            results["runs"].append(row)
            print(line, flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    runs = results["runs"]
    summary = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    summary.update({k.replace("_s", "_range_s"): (min(r[k] for r in runs), max(r[k] for r in runs))
                    for k in runs[0] if k.endswith("_s")})
    summary.update({k + "_range": (min(r[k] for r in runs), max(r[k] for r in runs))
                    for k in runs[0] if k.endswith("paired")})
    summary["images_identical"] = len(images) == 1
    results["summary"] = summary
    m = results["machine"]
    print(f"\n{m['cpu']}, {m['cores']} cores, {m['opencl']}, pocl {m['pocl']}")
    print(f"medians of {len(runs)} runs: cold {summary['alone_cold_s']:.2f} s alone "
          f"({summary['alone_cold_range_s'][0]:.2f}-{summary['alone_cold_range_s'][1]:.2f}), "
          f"{summary['helper_cold_s']:.2f} s with the helper "
          f"({summary['helper_cold_range_s'][0]:.2f}-{summary['helper_cold_range_s'][1]:.2f}); paired "
          f"{summary['paired']:.3f} ({summary['paired_range'][0]:.3f}-{summary['paired_range'][1]:.3f}); warm "
          f"{summary['alone_warm_s']:.2f} s alone, {summary['helper_warm_s']:.2f} s with the helper")
    if against:
        for side, what in (("alone", "alone"), ("helper", "with the helper")):
            lo, hi = summary[f"{side}_against_cold_range_s"]
            plo, phi = summary[f"{side}_against_paired_range"]
            print(f"{against}, {what}: cold {summary[f'{side}_against_cold_s']:.2f} s ({lo:.2f}-{hi:.2f}), "
                  f"paired against {paired_with} {summary[f'{side}_against_paired']:.3f} ({plo:.3f}-{phi:.3f}); "
                  f"warm {summary[f'{side}_against_warm_s']:.2f} s")
    print("images: " + ("all the same bytes" if summary["images_identical"] else f"{len(images)} different"))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(results, f, indent=1)
    return 0 if summary["images_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
