"""Tests of mkgrid.resources: the memory estimate, the available memory and the refusal before a solve."""

import math
import os
import re
import time
import tracemalloc

import pytest

import mkgrid
from mkgrid import resources
from mkgrid.errors import InputError
from mkgrid.resources import check_memory, estimate_memory, format_bytes, largest_n, parse_size

GIB, MIB = 2**30, 2**20

# Resident-set peaks of whole solve processes (default method): BENCHMARKS.md and measurements on a 2-core EPYC.
MEASURED_PEAK_MIB = {
    (2, 256): 233, (2, 512): 424, (2, 768): 715, (2, 1024): 1185, (2, 2048): 4154,
    # 3-D: Example 4 since issue 12 (multigrid in the stencil format, levels released; benchmarks/memory.py)
    (3, 40): 251, (3, 80): 510, (3, 128): 1312, (3, 256): 8614,
}


@pytest.fixture
def no_override(monkeypatch):
    monkeypatch.delenv("MKGRID_MEMORY_LIMIT", raising=False)


def _gib(text):
    """The number of bytes a message gives as "12 GiB" / "1.5 MiB"."""
    value, unit = text.split()
    return float(value) * {"KiB": 2**10, "MiB": MIB, "GiB": GIB, "TiB": 2**40}[unit]


@pytest.mark.parametrize("dim", [2, 3])
def test_estimate_is_linear_in_vertices(dim):
    ns = [10, 40, 80, 160, 320]
    verts = [(n + 1) ** dim for n in ns]
    est = [estimate_memory(n, dim) for n in ns]
    slopes = [(est[i + 1] - est[i]) / (verts[i + 1] - verts[i]) for i in range(len(ns) - 1)]
    assert all(s == pytest.approx(slopes[0], rel=1e-12) for s in slopes)
    assert 500 < slopes[0] < 4000  # bytes per vertex: tens of float64 arrays
    baseline = est[0] - slopes[0] * verts[0]
    assert 50 * MIB < baseline < 500 * MIB  # Python and the libraries
    assert all(isinstance(e, int) for e in est)


@pytest.mark.parametrize("dim_n, peak_mib", sorted(MEASURED_PEAK_MIB.items()))
def test_estimate_is_slightly_above_measured_peaks(dim_n, peak_mib):
    dim, n = dim_n
    ratio = estimate_memory(n, dim) / (peak_mib * MIB)
    assert 1.0 <= ratio <= 1.35, ratio


def test_estimate_rejects_bad_dim():
    with pytest.raises(InputError, match="dim must be 2 or 3"):
        estimate_memory(10, 4)


def test_refusal_names_n_estimate_and_available(monkeypatch, no_override):
    monkeypatch.setattr(resources, "available_memory", lambda: GIB)
    with pytest.raises(InputError) as exc:
        check_memory(600, 3)
    msg = str(exc.value)
    assert "\n" not in msg
    m = re.fullmatch(r"n=600 in 3-D needs about (\S+ \S+) of memory; (\S+ \S+) are available: use n <= (\d+) "
                     r"\(or set MKGRID_MEMORY_LIMIT to override this check\)", msg)
    assert m, msg
    need, avail, nmax = _gib(m.group(1)), _gib(m.group(2)), int(m.group(3))
    assert need == pytest.approx(estimate_memory(600, 3), rel=0.01)
    assert need > 100 * GIB  # 601**3 vertices at some hundred bytes each
    assert avail == GIB
    assert estimate_memory(nmax, 3) <= GIB < estimate_memory(nmax + 1, 3)


def test_check_passes_when_memory_suffices(monkeypatch, no_override):
    monkeypatch.setattr(resources, "available_memory", lambda: 64 * GIB)
    check_memory(80, 3)
    check_memory(1024, 2)


def test_unknown_available_memory_checks_nothing(monkeypatch, no_override):
    monkeypatch.setattr(resources, "available_memory", lambda: None)
    check_memory(10**6, 3)


def test_nothing_fits(monkeypatch, no_override):
    monkeypatch.setattr(resources, "available_memory", lambda: 10 * MIB)
    with pytest.raises(InputError, match=r"n=8 in 2-D needs about .* 10 MiB are available: too little for any grid"):
        check_memory(8, 2)


@pytest.mark.parametrize("args", [dict(density=1, n=10**9), dict(density="1 + x", n=600, dim=3),
                                  dict(density=4, n=10**5)])
def test_solve_refuses_at_once_allocating_nothing(args, monkeypatch, no_override):
    monkeypatch.setattr(resources, "available_memory", lambda: 16 * GIB)
    mkgrid.solve(1, n=4)  # warm imports
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(InputError, match=rf"^n={args['n']} in [23]-D needs about .* of memory; 16 GiB"):
            mkgrid.solve(**args)
        elapsed = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert elapsed < 0.5
    assert peak < 1 * MIB


def test_grid_construction_allocates_nothing():
    tracemalloc.start()
    try:
        g = mkgrid.Grid(10**9, 3)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert g.size == (10**9 + 1) ** 3 and peak < 64 * 1024


@pytest.mark.parametrize("text, expected", [
    ("1048576", 2**20), ("512M", 512 * MIB), ("1.5G", 3 * GIB // 2), ("2GiB", 2 * GIB), ("3k", 3072),
    (" 64 MB ", 64 * MIB), ("1t", 2**40), (".5G", GIB // 2),
])
def test_parse_size(text, expected):
    assert parse_size(text) == expected


@pytest.mark.parametrize("text", ["", "lots", "-1G", "1X", "G", "1 2"])
def test_parse_size_rejects(text):
    with pytest.raises(InputError, match=r"^MKGRID_MEMORY_LIMIT=.* is not a size"):
        parse_size(text)


def test_env_override_lowers_and_raises_the_limit(monkeypatch):
    monkeypatch.setattr(resources, "available_memory", lambda: GIB)
    monkeypatch.setenv("MKGRID_MEMORY_LIMIT", "100M")
    with pytest.raises(InputError, match=r"n=80 in 2-D needs about .*; 100 MiB are allowed by MKGRID_MEMORY_LIMIT"):
        check_memory(80, 2)
    monkeypatch.setenv("MKGRID_MEMORY_LIMIT", "1T")
    check_memory(600, 3)  # about 360 GiB: allowed although only 1 GiB is "available"


def test_bad_env_override_is_bad_input(monkeypatch):
    monkeypatch.setenv("MKGRID_MEMORY_LIMIT", "lots")
    with pytest.raises(InputError, match="MKGRID_MEMORY_LIMIT='lots' is not a size"):
        mkgrid.solve(1, n=8)


def test_meminfo_parsing(tmp_path):
    f = tmp_path / "meminfo"
    f.write_text("MemTotal:       32000000 kB\nMemFree:         1000 kB\nMemAvailable:   20000000 kB\n")
    assert resources._meminfo_available(f) == 20000000 * 1024
    f.write_text("MemTotal:       32000000 kB\n")
    assert resources._meminfo_available(f) is None
    assert resources._meminfo_available(tmp_path / "missing") is None


def _cgroup_tree(tmp_path, proc_text, files):
    root = tmp_path / "cgroup"
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    proc = tmp_path / "proc_cgroup"
    proc.write_text(proc_text)
    return root, proc


def test_cgroup_v2_limit(tmp_path):
    root, proc = _cgroup_tree(tmp_path, "0::/user.slice/job\n", {"user.slice/job/memory.max": "4294967296\n",
                                                                   "memory.max": "max\n"})
    assert resources._cgroup_limit(root, proc) == 4 * GIB


def test_cgroup_v1_limit(tmp_path):
    root, proc = _cgroup_tree(tmp_path, "4:memory:/\n3:cpu:/\n", {"memory/memory.limit_in_bytes": "2147483648\n"})
    assert resources._cgroup_limit(root, proc) == 2 * GIB
    root, proc = _cgroup_tree(tmp_path / "b", "5:cpuacct,memory:/docker/abc\n",
                              {"memory/docker/abc/memory.limit_in_bytes": "1073741824\n"})
    assert resources._cgroup_limit(root, proc) == GIB


def test_cgroup_unlimited(tmp_path):
    root, proc = _cgroup_tree(tmp_path, "0::/\n4:memory:/\n", {"memory.max": "max\n",
                                                               "memory/memory.limit_in_bytes": "9223372036854771712\n"})
    assert resources._cgroup_limit(root, proc) is None
    assert resources._cgroup_limit(tmp_path / "none", tmp_path / "none.txt") is None


def test_available_memory_is_capped_by_cgroup(monkeypatch):
    monkeypatch.setattr(resources, "_meminfo_available", lambda: 32 * GIB)
    monkeypatch.setattr(resources, "_cgroup_limit", lambda: 4 * GIB)
    assert resources.available_memory() == 4 * GIB
    monkeypatch.setattr(resources, "_cgroup_limit", lambda: None)
    assert resources.available_memory() == 32 * GIB


def test_available_memory_falls_back_to_sysconf(monkeypatch):
    monkeypatch.setattr(resources, "_meminfo_available", lambda: None)
    monkeypatch.setattr(resources, "_cgroup_limit", lambda: None)
    monkeypatch.setattr(resources, "_sysconf_available", lambda: 3 * GIB)
    assert resources.available_memory() == 3 * GIB
    monkeypatch.setattr(resources, "_sysconf_available", lambda: None)
    assert resources.available_memory() is None


@pytest.mark.skipif(not hasattr(os, "sysconf"), reason="needs os.sysconf")
def test_available_memory_of_this_machine():
    avail = resources.available_memory()
    physical = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    assert isinstance(avail, int) and 0 < avail <= physical


@pytest.mark.parametrize("count, text", [(512, "512 B"), (1536, "1.5 KiB"), (21 * GIB, "21 GiB"),
                                         (int(1.24 * GIB), "1.2 GiB"), (344 * GIB, "344 GiB")])
def test_format_bytes(count, text):
    assert format_bytes(count) == text


@pytest.mark.parametrize("dim", [2, 3])
def test_largest_n_is_the_largest_that_fits(dim):
    for budget in (GIB, 16 * GIB, 10**15):
        n = largest_n(dim, budget)
        assert estimate_memory(n, dim) <= budget < estimate_memory(n + 1, dim)
    assert math.isfinite(largest_n(dim, 10**40))
