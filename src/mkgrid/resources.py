"""Resources a solve needs, checked before it allocates anything: memory.

:func:`~mkgrid.solve` calls :func:`check_memory` right after validating
``n`` and ``dim``, so that a grid too large for the machine is refused at once
with one line naming both numbers, instead of swapping or being killed after
minutes.

The environment variable ``MKGRID_MEMORY_LIMIT`` replaces the available
memory in that check: a number of bytes, or a number with a ``K``, ``M``,
``G`` or ``T`` suffix (binary multiples: ``512M``, ``1.5G``, ``2GiB``).  Set it
lower to keep runs small, or higher to try a solve the check would refuse.
"""

from __future__ import annotations

import logging
import math
import os
import re
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["estimate_memory", "available_memory", "memory_budget", "check_memory", "parse_size", "format_bytes",
           "largest_n", "ENV_LIMIT"]

log = logging.getLogger(__name__)

#: environment variable that overrides the available memory (bytes, or with a K/M/G/T suffix)
ENV_LIMIT = "MKGRID_MEMORY_LIMIT"

_MIB = 2**20

#: ``dim -> (bytes per vertex, baseline bytes)`` of :func:`estimate_memory` (the fit is in its docstring)
_FIT = {2: (1100, 200 * _MIB), 3: (700, 250 * _MIB)}

_UNITS = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}

#: cgroup limits at or above this are "no limit" (cgroup v1 writes 2**63 rounded down to a page)
_NO_LIMIT = 2**60

_CGROUP_ROOT = Path("/sys/fs/cgroup")
_PROC_CGROUP = Path("/proc/self/cgroup")
_MEMINFO = Path("/proc/meminfo")


def _vertices(n, dim: int) -> int:
    if np.ndim(n) == 0:
        return (int(n) + 1) ** dim
    return math.prod(int(c) + 1 for c in n)


def estimate_memory(n, dim: int) -> int:
    """Bytes a solve on ``n`` cells per side in ``dim`` dimensions needs at its peak, slightly over.

    Parameters
    ----------
    n : int or sequence of int
        Cells per side, or per axis.
    dim : int
        2 or 3.

    Returns
    -------
    int
        ``baseline + bytes_per_vertex * (n + 1)**dim``.

    Notes
    -----
    A straight line in the number of vertices per dimension, fitted to the
    resident-set peaks of whole processes (Python, NumPy, SciPy, PyAMG and
    Numba included) solving with the default method (``newton``):

    * 2-D (Examples 1-3): 256² 233 MiB, 512² 424 MiB, 768² 715 MiB,
      1024² 1140-1185 MiB, 2048² 4154 MiB: 930-1030 bytes per vertex between
      successive sizes, over a 180 MiB start.  Used: 1100 bytes per vertex +
      200 MiB (1024²: 1302 MiB, 2048²: 4604 MiB estimated).
    * 3-D (Examples 4-6), since issue 12 (the multigrid path assembles in the
      stencil format, no level's data outlives it, docs/method.md "Memory"):
      Example 4 at 128³ 1298-1306 MiB (620-638 bytes per vertex, the
      start included), 256³ 8614 MiB (532 bytes per vertex); before, 64³
      592-646 MiB, 128³ 2970-3595 MiB, 160³ 7208 MiB.  40³ 251 MiB, 80³
      510 MiB.  Where the exact Newton matrix differs from the monotone one
      (Example 6, hard densities) a step holds both: 152 bytes per vertex
      more, which the margin covers.  Used: 700 bytes per vertex + 250 MiB
      (80³: 605 MiB, 128³: 1683 MiB, 256³: 11.3 GiB estimated).

    The 2-D fit predates issue 12 (whose changes lower 2-D peaks as well) and
    is kept: it stays over.  The estimate exceeds every measured peak by
    10-35 %.  The thesis method and the coarse levels of the coarse-to-fine start need less.
    """
    if dim not in _FIT:
        raise InputError(f"dim must be 2 or 3, got dim={dim!r}")
    per_vertex, baseline = _FIT[dim]
    return baseline + per_vertex * _vertices(n, dim)


def _meminfo_available(path: Path = _MEMINFO) -> int | None:
    """``MemAvailable`` of ``/proc/meminfo`` in bytes, or ``None``."""
    try:
        text = path.read_text()
    except OSError:
        return None
    m = re.search(r"^MemAvailable:\s+(\d+)\s*kB", text, re.MULTILINE)
    return int(m.group(1)) * 1024 if m else None


def _sysconf_available() -> int | None:
    """Available (else physical) memory from ``os.sysconf``, or ``None`` where there is none."""
    for pages in ("SC_AVPHYS_PAGES", "SC_PHYS_PAGES"):
        try:
            return int(os.sysconf(pages)) * int(os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, ValueError, OSError):
            continue
    return None


def _read_limit(path: Path) -> int | None:
    """A cgroup memory limit file's value in bytes; ``None`` if absent, unreadable or unlimited."""
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    if not text.isdigit() or int(text) >= _NO_LIMIT:
        return None  # "max" (v2) or a v1 value near 2**63
    return int(text)


def _cgroup_limit_files(root: Path, proc_cgroup: Path) -> list[Path]:
    """The cgroup v2 ``memory.max`` and v1 ``memory.limit_in_bytes`` files that may limit this process."""
    files = [root / "memory.max", root / "memory" / "memory.limit_in_bytes"]
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return files
    for line in lines:
        _, controllers, rel = (line.split(":", 2) + ["", ""])[:3]
        rel = rel.strip().lstrip("/")
        if not rel:
            continue
        if controllers == "":
            files.append(root / rel / "memory.max")
        elif "memory" in controllers.split(","):
            files.append(root / "memory" / rel / "memory.limit_in_bytes")
    return files


def _cgroup_limit(root: Path = _CGROUP_ROOT, proc_cgroup: Path = _PROC_CGROUP) -> int | None:
    """The smallest cgroup (v2 or v1) memory limit set on this process, or ``None``."""
    limits = [v for v in map(_read_limit, _cgroup_limit_files(root, proc_cgroup)) if v is not None]
    return min(limits) if limits else None


def available_memory() -> int | None:
    """Bytes of memory a new solve can use now.

    Returns
    -------
    int or None
        ``MemAvailable`` of ``/proc/meminfo`` (else ``os.sysconf``'s available
        or physical pages), capped by a cgroup v2 ``memory.max`` or v1
        ``memory.limit_in_bytes`` where one is set; ``None`` where none of
        these can be read (then nothing is checked).
    """
    avail = _meminfo_available()
    if avail is None:
        avail = _sysconf_available()
    limit = _cgroup_limit()
    if limit is not None:
        avail = limit if avail is None else min(avail, limit)
    return avail


def parse_size(text: str) -> int:
    """Bytes given as ``"1073741824"``, ``"512M"``, ``"1.5G"`` or ``"2GiB"`` (binary multiples).

    Parameters
    ----------
    text : str
        A number, optionally followed by ``K``, ``M``, ``G`` or ``T`` (and
        ``B`` or ``iB``), any case.

    Returns
    -------
    int
    """
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?|\.\d+)\s*([KMGT]?)(?:I?B)?\s*", str(text), re.IGNORECASE)
    if m is None:
        raise InputError(f"{ENV_LIMIT}={text!r} is not a size: give bytes or a number with a K, M, G or T suffix")
    return int(float(m.group(1)) * _UNITS[m.group(2).upper()])


def memory_budget() -> tuple[int | None, str]:
    """The memory a solve may use and where that number comes from.

    Returns
    -------
    budget : int or None
        ``MKGRID_MEMORY_LIMIT`` if set, else :func:`available_memory`.
    source : str
        How to name it in a message: ``"are available"`` or
        ``"are allowed by MKGRID_MEMORY_LIMIT"``.
    """
    override = os.environ.get(ENV_LIMIT, "").strip()
    if override:
        return parse_size(override), f"are allowed by {ENV_LIMIT}"
    return available_memory(), "are available"


def largest_n(dim: int, budget: int) -> int:
    """The largest ``n`` whose :func:`estimate_memory` fits in ``budget`` bytes (below 2 if none does)."""
    per_vertex, baseline = _FIT[dim]
    vertices = max(budget - baseline, 0) // per_vertex
    n = max(int(vertices ** (1.0 / dim)) - 1, 1)
    while estimate_memory(n + 1, dim) <= budget:
        n += 1
    while n > 1 and estimate_memory(n, dim) > budget:
        n -= 1
    return n


def format_bytes(count: int) -> str:
    """``count`` bytes in binary units, two or three significant digits (``"344 GiB"``, ``"1.2 GiB"``)."""
    value, unit = float(count), "B"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if value < 1024 or unit == "EiB":
            break
        value /= 1024
    if value >= 1e4:
        return f"{value:.3g} {unit}"
    return f"{value:.0f} {unit}" if value >= 10 or unit == "B" else f"{value:.1f} {unit}"


def check_memory(n, dim: int) -> None:
    """Refuse a solve that needs more memory than there is.

    Parameters
    ----------
    n : int or sequence of int
        Cells per side, or per axis.
    dim : int
        2 or 3.

    Raises
    ------
    InputError
        When :func:`estimate_memory` exceeds :func:`memory_budget`; the
        message names both numbers and the largest ``n`` that fits.
    """
    budget, source = memory_budget()
    need = estimate_memory(n, dim)
    if budget is None:
        log.debug("available memory unknown: not checking n=%d in %d-D (about %s)", n, dim, format_bytes(need))
        return
    if need <= budget:
        return
    nmax = largest_n(dim, budget)
    hint = f"use n <= {nmax}" if nmax >= 2 else "too little for any grid"
    if np.ndim(n) != 0 and len(set(int(c) for c in n)) == 1:
        n = int(n[0])
    if np.ndim(n) != 0:
        n = "x".join(str(int(c)) for c in n)
        hint = f"{hint} cells per side, or as many vertices" if nmax >= 2 else hint
    raise InputError(f"n={n} in {dim}-D needs about {format_bytes(need)} of memory; {format_bytes(budget)} {source}: "
                     f"{hint} (or set {ENV_LIMIT} to override this check)")
