"""Seeded corruption fuzz of file readers, each case in a child process with its peak memory and time.

A :class:`FuzzTarget` is a small valid file (its bytes), a reader (a picklable callable taking the path: a
module-level function or a :func:`functools.partial` of one) and the exception types that count as typed
errors. :func:`run_fuzz` writes ``cases`` corrupted copies, one :data:`MUTATORS` entry after another (so every
corruption kind gets the same share), and reads each in a fresh child process. Every outcome is one of

- ``read``: the reader returned (the damage hit data only: a flipped coordinate byte is still a number);
- ``typed_error``: it raised one of the target's typed errors;
- ``untyped``: it raised anything else (a library exception leaking out), ``timeout``, or ``crashed`` (the child
  died without reporting, e.g. a segfault or the kernel's OOM killer). These three are failures.

Memory: the child reports ``ru_maxrss`` (``getrusage(RUSAGE_SELF)``) when it starts and when the reader is done;
the difference is the case's peak memory above what it inherited from the parent. The target is
``peak <= 3 x max(file size, decoded size) + 150 MB``, where the decoded size is that of the valid file's data or
what a mutation really stores (an NPZ member that truly holds 64 MB may be read); a header that *lies* earns no
allowance. A forked child starts with the parent's pages, so the parent is warmed first (the reader is run once on
the valid file: every module it needs is imported before the first fork, and no child re-imports anything).

Kinds of corruption (``MUTATORS``): random damage (truncation, bytes in the header region, bytes anywhere, a span
deleted or doubled) and "declared size lies": decimal counts in text headers, binary length words, NPZ member
shapes and zip sizes, NPZ members that truly decode to 8-64 MB, MCAP / ROS 1 record lengths and chunk sizes, PNG
IHDR sizes, PCD LZF block sizes, SQLite header fields, nesting 40-300 000 deep and numbers of thousands of digits.
"""

from __future__ import annotations

import io
import json
import math
import multiprocessing as mp
import os
import re
import shutil
import struct
import time
import traceback
import warnings
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from pathlib import Path

import numpy as np

from .errors import DatasetError

__all__ = ["FuzzTarget", "MUTATORS", "GENERIC", "run_fuzz", "mutate", "ALLOWANCE_FACTOR", "ALLOWANCE_MB"]

#: The memory target: peak <= ALLOWANCE_FACTOR x max(file, decoded) + ALLOWANCE_MB.
ALLOWANCE_FACTOR = 3.0
ALLOWANCE_MB = 150.0
_MB = 2**20
#: Values a lying header declares: the int32/uint32 edges, 2^40, 10^12, 10^15, the int64 edge.
_BIG = (2**31 - 1, 2**32 - 1, 2**40, 10**12, 10**15, 2**63 - 1)

#: A mutation: (kind, corrupted bytes, decoded bytes the corrupted file truly holds beyond the valid one's).
Mutation = tuple[str, bytes, int]


@dataclass(frozen=True)
class FuzzTarget:
    """One format to fuzz.

    ``name`` labels the results; ``filename`` is each case's file name (its suffix picks the format);
    ``blob`` the valid file; ``reader(path)`` reads it (picklable); ``typed`` the exceptions that count as typed;
    ``mutators`` names from :data:`MUTATORS`; ``decoded_bytes`` the size of the data the valid file decodes to.
    """

    name: str
    filename: str
    blob: bytes
    reader: Callable[[Path], object]
    typed: tuple[type[BaseException], ...] = (DatasetError,)
    mutators: tuple[str, ...] = ()
    decoded_bytes: int = 0


# ------------------------------------------------------------------------------------------------ mutators
def _truncate(b: bytes, rng: np.random.Generator) -> Mutation:
    return "truncate", b[: int(rng.integers(0, len(b)))], 0


def _flip(b: bytes, rng: np.random.Generator, span: int) -> bytes:
    out = bytearray(b)
    for _ in range(int(rng.integers(1, 9))):
        out[int(rng.integers(0, span))] = int(rng.integers(0, 256))
    return bytes(out)


def _header_bytes(b: bytes, rng: np.random.Generator) -> Mutation:
    return "header bytes", _flip(b, rng, min(len(b), 400)), 0


def _random_bytes(b: bytes, rng: np.random.Generator) -> Mutation:
    return "random bytes", _flip(b, rng, len(b)), 0


def _splice(b: bytes, rng: np.random.Generator) -> Mutation:
    i = int(rng.integers(0, len(b)))
    n = int(rng.integers(1, 65))
    if rng.random() < 0.5:
        return "span deleted", b[:i] + b[i + n :], 0
    return "span doubled", b[: i + n] + b[i : i + n] + b[i + n :], 0


def _declared_number(b: bytes, rng: np.random.Generator) -> Mutation:
    nums = list(re.finditer(rb"\d+", b[:2048]))
    if not nums:
        return _header_bytes(b, rng)
    m = nums[int(rng.integers(0, len(nums)))]
    v = int(m.group()) if len(m.group()) < 30 else 1
    new = int(rng.choice(_BIG)) if rng.random() < 0.5 else max(v, 1) * int(rng.integers(2, 10**6))
    return "declared number", b[: m.start()] + str(new).encode() + b[m.end() :], 0


def _binary_word(b: bytes, rng: np.random.Generator) -> Mutation:
    pos = 4 * int(rng.integers(0, max(1, min(len(b), 4096) // 4)))
    word = struct.pack("<Q", int(rng.choice(_BIG)))[: 4 if rng.random() < 0.6 else 8]
    return "binary length word", b[:pos] + word + b[pos + len(word) :], 0


def _members(b: bytes) -> dict[str, bytes] | None:
    try:
        with zipfile.ZipFile(io.BytesIO(b)) as zf:
            return {n: zf.read(n) for n in zf.namelist()}
    except Exception:  # not a readable zip (the caller falls back to another mutation)
        return None


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for n, data in members.items():
            zf.writestr(n, data)
    return buf.getvalue()


def _npy_header(shape: tuple[int, ...], descr: str) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def _npz_shape(b: bytes, rng: np.random.Generator) -> Mutation:
    mem = _members(b)
    if not mem:
        return _binary_word(b, rng)
    name = sorted(mem)[int(rng.integers(0, len(mem)))]
    f = io.BytesIO(mem[name])
    try:
        version = np.lib.format.read_magic(f)
        hdr = np.lib.format._read_array_header(f, version)  # (shape, fortran, dtype)
    except Exception:  # a member that is no npy: damage its first bytes instead
        mem[name] = _flip(mem[name], rng, min(64, len(mem[name])))
        return "npz member shape", _zip(mem), 0
    shape = list(hdr[0]) or [1]
    k = int(rng.integers(0, len(shape)))
    shape[k] = int(rng.choice(_BIG)) if rng.random() < 0.5 else max(shape[k], 1) * int(rng.integers(2, 1000))
    mem[name] = _npy_header(tuple(shape), hdr[2].str if not hdr[2].names else "<f8") + mem[name][f.tell() :]
    return "npz member shape", _zip(mem), 0


def _npz_bomb(b: bytes, rng: np.random.Generator) -> Mutation:
    """A member that truly holds 8-64 MB of zeros (a few KB deflated), of a plausible or a wrong shape."""
    mem = _members(b)
    if not mem:
        return _binary_word(b, rng)
    name = sorted(mem)[int(rng.integers(0, len(mem)))]
    nbytes = int(rng.choice([8, 16, 32, 64])) * _MB
    cols = int(rng.choice([1, 2, 3, 7]))
    rows = nbytes // (8 * cols)
    shape = (rows,) if cols == 1 else (rows, cols)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for n, data in mem.items():
            if n != name:
                zf.writestr(n, data)
        with zf.open(name, "w", force_zip64=True) as fh:
            fh.write(_npy_header(shape, "<f8"))
            zeros = bytes(_MB)
            for _ in range(rows * cols * 8 // _MB):
                fh.write(zeros)
    return "npz member bomb", buf.getvalue(), rows * cols * 8


def _zip_size(b: bytes, rng: np.random.Generator) -> Mutation:
    heads = [m.start() for m in re.finditer(rb"PK\x01\x02", b)] + [m.start() for m in re.finditer(rb"PK\x03\x04", b)]
    if not heads:
        return _binary_word(b, rng)
    h = heads[int(rng.integers(0, len(heads)))]
    off = h + (24 if b[h + 2 : h + 4] == b"\x01\x02" else 22)  # uncompressed size in each header kind
    word = struct.pack("<I", int(rng.choice([2**31 - 1, 2**32 - 1, int(rng.integers(0, 2**20))])))
    return "zip member size", b[:off] + word + b[off + 4 :], 0


def _mcap_length(b: bytes, rng: np.random.Generator) -> Mutation:
    recs, pos = [], 8
    while pos + 9 <= len(b) - 8:
        op, length = b[pos], struct.unpack_from("<Q", b, pos + 1)[0]
        recs.append((pos, op))
        pos += 9 + length
    if not recs:
        return _binary_word(b, rng)
    pos, op = recs[int(rng.integers(0, len(recs)))]
    big = struct.pack("<Q", int(rng.choice(_BIG)))
    if op == 0x06 and rng.random() < 0.5:  # the chunk's uncompressed size
        return "mcap chunk size", b[: pos + 25] + big + b[pos + 33 :], 0
    return "mcap record length", b[: pos + 1] + big + b[pos + 9 :], 0


def _ros1_length(b: bytes, rng: np.random.Generator) -> Mutation:
    recs, pos = [], 13
    while pos + 4 <= len(b):
        hlen = struct.unpack_from("<I", b, pos)[0]
        if pos + 8 + hlen > len(b):
            break
        dlen = struct.unpack_from("<I", b, pos + 4 + hlen)[0]
        recs.append((pos, hlen))
        pos += 8 + hlen + dlen
    if not recs:
        return _binary_word(b, rng)
    pos, hlen = recs[int(rng.integers(0, len(recs)))]
    big = struct.pack("<I", int(rng.choice([2**31 - 1, 2**32 - 1, int(rng.integers(2**20, 2**30))])))
    sz = b.find(b"size=", pos + 4, pos + 4 + hlen)
    r = rng.random()
    if sz >= 0 and r < 0.34:
        return "ros1 chunk size", b[: sz + 5] + big + b[sz + 9 :], 0
    off = pos if r < 0.67 else pos + 4 + hlen
    return "ros1 record length", b[:off] + big + b[off + 4 :], 0


def _png_ihdr(b: bytes, rng: np.random.Generator) -> Mutation:
    if b[12:16] != b"IHDR":
        return _binary_word(b, rng)
    w, h = struct.unpack(">II", b[16:24])
    if rng.random() < 0.5:
        w = int(2 ** rng.integers(10, 31))
    else:
        h = int(2 ** rng.integers(10, 31))
    ihdr = struct.pack(">II", w, h) + b[24:29]
    crc = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return "png ihdr size", b[:16] + ihdr + crc + b[33:], 0


def _lzf_sizes(b: bytes, rng: np.random.Generator) -> Mutation:
    i = b.find(b"DATA binary_compressed\n")
    if i < 0:
        return _binary_word(b, rng)
    off = i + len(b"DATA binary_compressed\n") + (4 if rng.random() < 0.5 else 0)
    word = struct.pack("<I", int(rng.choice([2**31 - 1, 2**32 - 1, int(rng.integers(0, 2**24))])))
    return "pcd lzf block size", b[:off] + word + b[off + 4 :], 0


#: Offsets of the SQLite header's size/count fields (page size, reserved, payload fractions, counters,
#: page count, freelist, schema cookie and format, cache size, vacuum, encoding, user version, ...).
_SQLITE_FIELDS = (16, 20, 21, 24, 28, 32, 36, 40, 44, 48, 52, 56, 60, 64, 92, 96)


def _sqlite_header(b: bytes, rng: np.random.Generator) -> Mutation:
    if not b.startswith(b"SQLite format 3\x00"):
        return _binary_word(b, rng)
    off = int(rng.choice(_SQLITE_FIELDS))
    n = 2 if off == 16 else (1 if off in (20, 21) else 4)
    v = int(rng.choice([2**31 - 1, 2**32 - 1, int(rng.integers(0, 2**16))])) % (2 ** (8 * n))
    return "sqlite header field", b[:off] + v.to_bytes(n, "big") + b[off + n :], 0


def _nesting(b: bytes, rng: np.random.Generator) -> Mutation:
    k = int(rng.choice([40, 1000, 10_000, 100_000, 300_000]))
    return f"nesting {k}", b"[" * k + b + b"]" * k, 0


def _long_number(b: bytes, rng: np.random.Generator) -> Mutation:
    nums = list(re.finditer(rb"\d+(?:\.\d+)?", b))
    if not nums:
        return _header_bytes(b, rng)
    m = nums[int(rng.integers(0, len(nums)))]
    k = int(rng.choice([300, 400, 4300, 10_000, 100_000]))
    new = b"1" + b"0" * k if rng.random() < 0.7 else b"1e" + b"9" * min(k, 400)
    return "long number", b[: m.start()] + new + b[m.end() :], 0


#: Every corruption kind by name.
MUTATORS: dict[str, Callable[[bytes, np.random.Generator], Mutation]] = {
    "truncate": _truncate,
    "header bytes": _header_bytes,
    "random bytes": _random_bytes,
    "splice": _splice,
    "declared number": _declared_number,
    "binary length word": _binary_word,
    "npz member shape": _npz_shape,
    "npz member bomb": _npz_bomb,
    "zip member size": _zip_size,
    "mcap length": _mcap_length,
    "ros1 length": _ros1_length,
    "png ihdr size": _png_ihdr,
    "pcd lzf block size": _lzf_sizes,
    "sqlite header field": _sqlite_header,
    "nesting": _nesting,
    "long number": _long_number,
}
#: Random damage, used for every format.
GENERIC = ("truncate", "header bytes", "random bytes", "splice")


def mutate(target: FuzzTarget, seed: int, index: int, format_index: int = 0) -> Mutation:
    """Case ``index`` of ``target``: its kind is ``mutators[index % len]``, its randomness seeded by
    (``seed``, ``format_index``, ``index``), so any one case can be rebuilt alone."""
    kinds = target.mutators or GENERIC
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7919, format_index, index]))
    return MUTATORS[kinds[index % len(kinds)]](target.blob, rng)


# ------------------------------------------------------------------------------------------------ children
def _maxrss_bytes() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def _child(conn, path: str, reader: Callable[[Path], object], typed: tuple[type[BaseException], ...]) -> None:
    # C libraries (libpng, SQLite) print their own complaints; the outcome is reported through the pipe.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    rss0 = _maxrss_bytes()
    t0 = time.perf_counter()
    detail = ""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader(Path(path))
        outcome = "read"
    except typed as e:
        outcome, detail = "typed_error", f"{type(e).__name__}: {str(e)[:160]}"
    except BaseException as e:  # noqa: B036 - the thing the fuzz exists to find, RecursionError and MemoryError too
        tb = traceback.extract_tb(e.__traceback__)
        where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        outcome, detail = "untyped", f"{type(e).__name__}: {str(e)[:160]}{where}"
    conn.send(
        {"outcome": outcome, "detail": detail, "time_s": time.perf_counter() - t0, "peak_bytes": _maxrss_bytes() - rss0}
    )
    conn.close()


@dataclass
class _Running:
    proc: mp.process.BaseProcess
    conn: object
    index: int
    kind: str
    file_bytes: int
    legit_bytes: int
    folder: Path
    started: float = field(default_factory=time.perf_counter)


def _warm_parent(target: FuzzTarget, root: Path) -> None:
    """Read the valid file once in this process: every module the reader needs is imported before the first
    fork (so no child re-imports anything and its peak memory is the reader's own)."""
    warm = root / "valid" / target.filename
    warm.parent.mkdir(exist_ok=True)
    warm.write_bytes(target.blob)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        target.reader(warm)
    shutil.rmtree(warm.parent, ignore_errors=True)


def _mp_context(target: FuzzTarget, start_method: str):
    """The multiprocessing context of ``start_method``; a forkserver preloads the reader's module."""
    ctx = mp.get_context(start_method)
    if start_method == "forkserver":
        # The server imports the reader's module once (it takes effect when the server starts, on first use).
        fn = getattr(target.reader, "func", target.reader)
        ctx.set_forkserver_preload(["datasets.formats", "datasets.bags", getattr(fn, "__module__", "datasets")])
    return ctx


def _start_case(ctx, target: FuzzTarget, seed: int, index: int, format_index: int, root: Path) -> _Running:
    """Write corrupted copy ``index`` into its own folder under ``root`` and start a child reading it."""
    kind, data, legit = mutate(target, seed, index, format_index)
    d = root / str(index)
    d.mkdir(exist_ok=True)
    (d / target.filename).write_bytes(data)
    rx, tx = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(tx, str(d / target.filename), target.reader, target.typed))
    proc.start()
    tx.close()
    return _Running(proc, rx, index, kind, len(data), legit, d)


def _poll_case(r: _Running, ready: list, timeout_s: float) -> dict | None:
    """The child's report once case ``r`` is over (``ready`` is what :func:`wait` returned): its own report, or
    a ``timeout`` (the child is killed) or ``crashed`` outcome; None while it is still running."""
    res = None
    if r.conn in ready or r.proc.sentinel in ready:
        try:
            res = r.conn.recv() if r.conn.poll() else None
        except (EOFError, OSError):
            res = None
        if res is None and r.proc.is_alive() and time.perf_counter() - r.started <= timeout_s:
            return None  # the pipe closed a moment before the exit: wait for it
    elif time.perf_counter() - r.started <= timeout_s:
        return None
    if res is None:
        if r.proc.is_alive():
            r.proc.kill()  # a case of ours past its timeout
            res = {"outcome": "timeout", "detail": f"no result after {timeout_s:g} s", "time_s": timeout_s}
        else:
            r.proc.join()
            res = {"outcome": "crashed", "detail": f"exit code {r.proc.exitcode}", "time_s": float("nan")}
        res["peak_bytes"] = None
    return res


def _finish_case(r: _Running, res: dict) -> dict:
    """Reap the child of case ``r``, remove its folder and return its report with the case's facts added."""
    r.proc.join()
    r.conn.close()
    shutil.rmtree(r.folder, ignore_errors=True)
    res.update(
        index=r.index,
        kind=r.kind,
        file_bytes=r.file_bytes,
        legit_bytes=r.legit_bytes,
        wall_s=time.perf_counter() - r.started,
    )
    return res


def run_fuzz(
    target: FuzzTarget,
    cases: int,
    seed: int,
    folder: str | os.PathLike,
    *,
    format_index: int = 0,
    workers: int = 2,
    timeout_s: float = 120.0,
    start_method: str = "fork",
) -> dict:
    """Read ``cases`` corrupted copies of ``target.blob``, each in a child process (``workers`` at a time).

    ``start_method`` is ``fork`` (children share the warm parent's imports) or ``forkserver`` (the reader and
    typed errors must then be picklable; the server imports the reader's module once). Returns counts per outcome
    and per corruption kind, the peak memory and time of the cases, the memory target and the cases over it.
    """
    root = Path(folder) / f"fuzz_{re.sub(r'[^A-Za-z0-9]+', '_', target.name)}"
    root.mkdir(parents=True, exist_ok=True)
    _warm_parent(target, root)
    ctx = _mp_context(target, start_method)
    results: list[dict] = []
    running: list[_Running] = []
    next_case = 0
    t_start = time.perf_counter()
    while next_case < cases or running:
        while next_case < cases and len(running) < workers:
            running.append(_start_case(ctx, target, seed, next_case, format_index, root))
            next_case += 1
        ready = wait([r.conn for r in running] + [r.proc.sentinel for r in running], timeout=1.0)
        for r in list(running):
            res = _poll_case(r, ready, timeout_s)
            if res is not None:
                results.append(_finish_case(r, res))
                running.remove(r)
    shutil.rmtree(root, ignore_errors=True)
    return _summary(target, results, time.perf_counter() - t_start, seed)


def _summary(target: FuzzTarget, results: Sequence[dict], wall_s: float, seed: int) -> dict:
    results = sorted(results, key=lambda r: r["index"])
    outcomes = ("read", "typed_error", "untyped", "timeout", "crashed")
    out: dict = {"cases": len(results), **{k: 0 for k in outcomes}}
    by_kind: dict[str, dict] = {}
    over, failures = [], []
    measured, times = [], []  # (fraction of the allowance, peak / base, case)
    for r in results:
        out[r["outcome"]] += 1
        kind = r["kind"].split(" ")[0] if r["kind"].startswith("nesting") else r["kind"]
        k = by_kind.setdefault(kind, {"cases": 0, **{o: 0 for o in outcomes}})
        k["cases"] += 1
        k[r["outcome"]] += 1
        if r["outcome"] in ("untyped", "timeout", "crashed") and len(failures) < 8:
            failures.append(f"case {r['index']} ({r['kind']}): {r['detail']}")
        times.append(r["time_s"])
        if r["peak_bytes"] is None:
            continue
        base = max(r["file_bytes"], target.decoded_bytes, r["legit_bytes"], 1)
        allowance = ALLOWANCE_FACTOR * base + ALLOWANCE_MB * _MB
        measured.append((r["peak_bytes"] / allowance, r["peak_bytes"] / base, r))
        if r["peak_bytes"] > allowance:
            over.append(
                f"case {r['index']} ({r['kind']}): peak {r['peak_bytes'] / _MB:.1f} MB, "
                f"allowance {allowance / _MB:.1f} MB"
            )
    t = np.array([x for x in times if math.isfinite(x)] or [0.0])
    peaks = [m[2]["peak_bytes"] for m in measured]
    worst = max(measured, key=lambda m: m[0]) if measured else None
    out.update(
        failures=out["untyped"] + out["timeout"] + out["crashed"],
        failure_examples=failures,
        by_kind=by_kind,
        file_bytes_valid=len(target.blob),
        decoded_bytes_valid=target.decoded_bytes,
        peak_mb_max=float(max(peaks) / _MB) if peaks else None,
        peak_mb_median=float(np.median(peaks) / _MB) if peaks else None,
        worst_allowance_fraction=float(worst[0]) if worst else None,
        worst_ratio=float(worst[1]) if worst else None,
        worst_case=(
            {k: worst[2][k] for k in ("index", "kind", "file_bytes", "legit_bytes", "outcome", "peak_bytes")}
            if worst
            else None
        ),
        over_memory_target=len(over),
        over_memory_examples=over[:8],
        time_ms_median=float(np.median(t) * 1000),
        time_ms_max=float(t.max() * 1000),
        wall_s=wall_s,
        seed=seed,
        mutators=list(target.mutators or GENERIC),
    )
    return out


def outcome_json(result: dict) -> str:
    """One line of the per-format fuzz figures (for logs)."""
    keys = ("cases", "read", "typed_error", "failures", "peak_mb_max", "worst_allowance_fraction", "wall_s")
    return json.dumps({k: result.get(k) for k in keys})
