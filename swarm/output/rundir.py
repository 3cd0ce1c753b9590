"""Run directories: written under a temporary name and renamed when complete.

A run directory holds ``metrics.json``, ``timeseries.csv``, ``trajectories.png``,
``errors.png`` (and ``clearance.png`` if the run has obstacles), the resolved
``config.toml`` and ``run.json``; runtimes add
``logs/`` and recordings. It is complete or absent, never half-written.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import json
import logging
import math
import os
import secrets
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from swarm.core.errors import ConfigError, OutputError
from world.result import RunResult

log = logging.getLogger(__name__)

TIMESERIES_COLUMNS = [
    "t_s", "uav", "x_m", "y_m", "psi_rad", "mode", "slot_x_m", "slot_y_m", "deviation_m",
    "target_x_m", "target_y_m", "tracking_error_m", "a_m", "vx_mps", "vy_mps", "w_radps",
    "clearance_m",
]


def default_run_dir(name: str, seed: int, *, engine: str = "inproc", maintenance: bool = True,
                    root: Path = Path("runs")) -> Path:
    """``runs/<scenario>[-<engine>][-nomaint]-s<seed>-<date>-<time>-<pid>``: unique across the
    runs started concurrently on one host (the pid), and saying what was run."""
    tags = "".join([f"-{engine}" if engine != "inproc" else "", "" if maintenance else "-nomaint"])
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = root / f"{name}{tags}-s{seed}-{stamp}-{os.getpid()}"
    out, k = base, 1
    while out.exists():
        k += 1
        out = Path(f"{base}-{k}")
    return out


def _is_empty_dir(p: Path) -> bool:
    return p.is_dir() and not any(p.iterdir())


def _cannot_create(out: Path, what: str, parent: Path, e: OSError) -> ConfigError:
    for p in (parent, *parent.parents):  # a component that exists but is not a directory
        if p.exists() and not p.is_dir():
            return ConfigError(str(out), what, f"cannot create it: {p} is not a directory")
    return ConfigError(str(out), what, f"cannot create {parent}: {e.strerror or e}")


def check_out_dir(out: Path, what: str = "--out") -> Path:
    """Refuse, before any work, a run directory that cannot be written: an existing file,
    a non-empty directory (an empty one is fine), a parent that cannot be created (a
    component is a file, no permission, a read-only or full file system) or written in.
    Creates the missing parents; raises :class:`ConfigError` naming ``out`` and ``what``."""
    out = Path(out)
    if out.exists() or out.is_symlink():
        if not out.is_dir():
            raise ConfigError(str(out), what, "exists and is not a directory")
        try:
            if not _is_empty_dir(out):
                raise ConfigError(str(out), what, "already exists and is not empty: choose another "
                                  "run directory")
        except OSError as e:
            raise ConfigError(str(out), what, f"cannot read it: {e.strerror or e}") from None
    probe_dir(out.parent, out, what)
    return out


def check_out_file(path: Path, what: str) -> Path:
    """Refuse, before any work, an output file that cannot be written (a directory, a parent
    that cannot be created or written in); raises :class:`ConfigError`."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(str(path), what, "is a directory, expected a file name")
    probe_dir(path.parent, path, what)
    return path


def probe_dir(parent: Path, out: Path, what: str) -> None:
    """Create ``parent`` if needed and prove it writable by making and removing an entry."""
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cannot_create(out, what, parent, e) from None
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".probe-", dir=parent))
    except OSError as e:
        raise ConfigError(str(out), what, f"cannot write in {parent}: {e.strerror or e}") from None


class Staged:
    """The staging directory of a run (``tmp``) and, once it is renamed, where it went
    (``out``: the requested name, or a free variant of it if that was taken meanwhile)."""

    def __init__(self, tmp: Path, out: Path) -> None:
        self.tmp = tmp
        self.out = out


_WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM,
                           errno.EIO, errno.ENOTDIR, errno.EISDIR, errno.EFBIG})


@contextlib.contextmanager
def staging(out: Path) -> Iterator[Staged]:
    """Yield a temporary sibling of ``out`` to write the run in; rename it to ``out`` when
    the block succeeds, delete it when it fails: the run directory is complete or absent.

    A failure to create it is a :class:`ConfigError`; a write failure inside the block (a
    full disk, a read-only directory) an :class:`OutputError`, one line naming the file. If
    ``out`` was taken meanwhile (a non-empty directory), the finished run goes to the first
    free ``out-2``, ``out-3``, ... instead of being lost (``Staged.out`` says where)."""
    out = Path(out)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{secrets.token_hex(3)}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as e:
        raise _cannot_create(out, "--out", tmp, e) from None
    st = Staged(tmp, out)
    try:
        yield st
        st.out = _rename_free(tmp, out)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, ConnectionError) or e.errno not in _WRITE_ERRNOS:
            raise
        raise OutputError(f"{out}: cannot write {e.filename or 'the run directory'}: "
                          f"{e.strerror or e}; no run directory written") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _rename_free(tmp: Path, out: Path) -> Path:
    """Rename ``tmp`` to ``out`` (which may be an empty directory), or to the first free
    ``out-<k>`` if ``out`` is taken."""
    cand, k = out, 1
    while True:
        try:
            if not (cand.exists() and not _is_empty_dir(cand)):
                os.replace(tmp, cand)
                if cand != out:
                    log.warning("%s was taken while the run was written: the run is in %s", out, cand)
                return cand
        except OSError as e:
            if e.errno not in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
                raise
        k += 1
        cand = out.parent / f"{out.name}-{k}"


def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for d in ("bearing-swarm", "numpy", "eclipse-zenoh", "msgpack", "rerun-sdk", "matplotlib"):
        try:
            out[d] = metadata.version(d)
        except metadata.PackageNotFoundError:
            out[d] = "not installed"
    return out


TIMESERIES_CHUNK = 65536  # rows formatted at a time (the text of 1001 UAVs x 1000 ticks is 200 MB)


def write_timeseries(path: Path, r: RunResult) -> None:
    rec = r.recorder
    K, N = rec.n_ticks, rec.n
    ids = np.asarray(r.formation.ids)
    dev = rec.deviation
    trk = rec.tracking_error
    cols = [
        np.repeat(rec.t, N), np.tile(ids, K), rec.x.ravel(), rec.y.ravel(), rec.psi.ravel(),
        rec.mode.ravel(), rec.slot[..., 0].ravel(), rec.slot[..., 1].ravel(), dev.ravel(),
        rec.target[..., 0].ravel(), rec.target[..., 1].ravel(), trk.ravel(), rec.a_m.ravel(),
        rec.cmd[..., 0].ravel(), rec.cmd[..., 1].ravel(), rec.cmd[..., 2].ravel(),
        rec.clearance.ravel(),
    ]
    ints = {1, 5}
    with open(path, "w", newline="") as fh:
        fh.write(",".join(TIMESERIES_COLUMNS) + "\n")
        for a in range(0, K * N, TIMESERIES_CHUNK):
            texts = [_int_texts(c[a:a + TIMESERIES_CHUNK]) if j in ints else float_texts(c[a:a + TIMESERIES_CHUNK])
                     for j, c in enumerate(cols)]
            fh.write("\n".join(map(",".join, zip(*texts, strict=True))))
            fh.write("\n")


def _fmt(v: float) -> str:
    """A float of timeseries.csv: rounded to 12 decimals, shortest text (no -0.0)."""
    return repr(round(v, 12) + 0.0)


def float_texts(a: np.ndarray) -> list[str]:
    """:func:`_fmt` of each value of ``a``, the same text, without rounding each in Python.

    For 1e-4 <= |v| < 8192, ``round(v, 12)`` is the double nearest to the correctly
    rounded 12-decimal text of ``v`` that ``"%.12f"`` writes, and that text without its
    trailing zeros is the double's shortest repr: it has at most 16 significant digits,
    and no other decimal on the 1e-12 grid (nor a shorter one, which lies on it) rounds to
    the same double, whose spacing there is below 1e-12 (2^-40 up to 8192). Zeros and
    infinities are written as they are; every other value (tiny, huge, NaN) by :func:`_fmt`."""
    vals = a.tolist()
    if not vals:
        return []
    text = ("%.12f\n" * len(vals)) % tuple(vals)  # one call in C
    out = text.split("\n")
    out.pop()
    out = list(map(str.rstrip, out, itertools.repeat("0")))  # its trailing zeros go
    # one digit stays after the point: where the text is a whole number, |v - rint(v)| <= 5e-13
    with np.errstate(invalid="ignore"):  # inf - inf: NaN, not near
        near = np.abs(a - np.rint(a)) < 1e-11
    for i in np.flatnonzero(near).tolist():
        if out[i][-1] == ".":
            out[i] += "0"
    m = np.abs(a)
    for i in np.flatnonzero(~((m >= 1e-4) & (m < 8192.0))).tolist():
        v = vals[i]
        if v == 0.0:
            out[i] = "0.0"
        elif math.isinf(v):
            out[i] = "inf" if v > 0 else "-inf"
        else:
            out[i] = _fmt(v)
    return out


def _int_texts(a: np.ndarray) -> list[str]:
    return list(map(str, map(int, a.tolist())))


def metrics_document(r: RunResult) -> dict[str, Any]:
    s = r.scenario
    doc: dict[str, Any] = {
        "scenario": s.name,
        "engine": r.engine,
        "seed": s.seed,
        "duration_s": s.duration_s,
        "dt_s": s.dt_s,
        "verdict": r.extra.get("verdict", {"status": "ok", "reasons": []}),
        "n_uav": r.formation.n,
        "maintenance": s.avoidance.maintenance,
        "d_safe_m": s.avoidance.d_safe_m,
    }
    doc.update(r.metrics)
    doc["lost"] = r.extra.get("lost", [])
    doc["rejected_messages"] = r.extra.get("rejected_messages", {})
    for k, v in r.extra.items():
        if k not in doc:
            doc[k] = v
    return doc


def write_run_dir(r: RunResult, out: Path, argv: list[str], *, figures: bool = True,
                  writers: list[Any] | None = None) -> Path:
    """Write a complete run directory at ``out`` (atomically, :func:`staging`) and return
    where it is. ``writers`` are callables ``f(tmpdir, result)`` that add files
    (recordings)."""
    with staging(Path(out)) as st:
        write_run_files(r, st.tmp, argv, figures=figures, writers=writers)
    return st.out


def write_run_files(r: RunResult, tmp: Path, argv: list[str], *, figures: bool = True,
                    writers: list[Any] | None = None) -> None:
    """The files of a run directory, into ``tmp`` (a staging directory). A write error
    names the file being written."""
    run = {
        "scenario": r.scenario.name,
        "source": r.scenario.source,
        "engine": r.engine,
        "seed": r.scenario.seed,
        "command": argv,
        "cwd": os.getcwd(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "versions": package_versions(),
    }
    cfg = r.scenario.to_toml_dict()
    cfg["formation_resolved"] = r.formation.to_toml_dict()
    steps: list[tuple[str, Any]] = [
        ("metrics.json", lambda p: write_json(p, metrics_document(r), sort_keys=False)),
        ("timeseries.csv", lambda p: write_timeseries(p, r)),
        ("config.toml", lambda p: p.write_bytes(tomli_w.dumps(cfg).encode())),
        ("run.json", lambda p: write_json(p, run)),
    ]
    steps += [(getattr(w, "filename", "recording"), lambda p, w=w: w(tmp, r)) for w in writers or []]
    if figures:
        from swarm.output.plots import plot_clearance, plot_errors, plot_trajectories  # matplotlib: only here

        steps += [("trajectories.png", lambda p: plot_trajectories(r, p)),
                  ("errors.png", lambda p: plot_errors(r, p))]
        if r.obstacles:
            steps.append(("clearance.png", lambda p: plot_clearance(r, p)))
    for name, write in steps:
        try:
            write(tmp / name)
        except OSError as e:
            if e.filename is None:
                e.filename = name
            raise


def write_json(path: Path, doc: Any, *, sort_keys: bool = False) -> None:
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=2, sort_keys=sort_keys)
        fh.write("\n")
