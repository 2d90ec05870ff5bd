"""Records the value behind every numeric check the tests make, to measure how it spreads across CPUs.

A test's tolerance must hold on any x86-64 CPU, while numpy's and scipy's OpenBLAS pick their kernels by CPU
(``OPENBLAS_CORETYPE``) and numba compiles the alignment kernels for the host (``NUMBA_CPU_NAME``). This plugin
is off unless ``TOLERANCE_LOG`` names a JSONL file (not a ``UGM_`` name: ugm's configuration refuses unknown
``UGM_`` variables, and the CLI tests would fail); it then appends one record per check:

- every passing ``assert`` (pytest's ``pytest_assertion_pass`` hook, which needs ``-o enable_assertion_pass_hook=true``
  and freshly rewritten test modules, hence ``PYTHONPYCACHEPREFIX`` pointing at an empty folder): for each
  comparison in it, the operator and the evaluated left and right values (``pytest.approx`` as expected and
  tolerance);
- every call, made directly from a test file, of ``np.allclose``, ``np.isclose``, ``np.array_equal``,
  ``np.testing.assert_allclose``, ``np.testing.assert_array_equal`` and ``Transform.almost_equal``: the largest
  absolute deviation and, for the tolerant ones, the largest fraction of the allowed deviation used.

Each record is ``{"config", "test", "where", "n", "kind", "src", ...}``: ``config`` is ``TOLERANCE_LABEL``
(a label such as ``SkylakeX``), ``where`` is ``path:line`` of the check, ``n`` counts the checks at that line
within one test. The same file carries one ``{"kind": "session"}`` record with the BLAS kernels in use and the
numba target, so a run can be shown to have used the kernels it claims. ``python tests/_tolerance.py LOG...``
prints the spread per check and per config; docs/testing.md gives the commands and today's figures.
"""

from __future__ import annotations

import ast
import functools
import json
import math
import os
import re
import sys
from collections import defaultdict
from pathlib import Path

ENV_LOG = "TOLERANCE_LOG"
ENV_CONFIG = "TOLERANCE_LABEL"
TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


# --------------------------------------------------------------------------------------------- recording side
class Recorder:
    """A pytest plugin: registered by tests/conftest.py when ``TOLERANCE_LOG`` is set."""

    def __init__(self, path: str, config_label: str):
        self.path = Path(path)
        self.label = config_label
        self.fh = None
        self.item = None
        self.counts: dict[tuple[str, str], int] = defaultdict(int)
        self._undo: list = []

    # ---------------------------------------------------------------- pytest hooks
    def pytest_configure(self, config):
        if not config.getini("enable_assertion_pass_hook"):
            raise RuntimeError(f"{ENV_LOG} is set: run pytest with -o enable_assertion_pass_hook=true")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fh = self.path.open("a")
        self._patch()

    def pytest_unconfigure(self, config):
        for obj, name, old in reversed(self._undo):
            setattr(obj, name, old)
        if self.fh is not None:
            self._write({"kind": "session", **_environment()})
            self.fh.close()
            self.fh = None

    def pytest_runtest_setup(self, item):
        self.item = item

    def pytest_runtest_teardown(self, item):
        self.item = None

    def pytest_runtest_makereport(self, item, call):
        """A failing assert is measured too: its explanation is in the AssertionError pytest raised."""
        exc = call.excinfo
        if exc is None or not isinstance(exc.value, AssertionError):
            return
        where = None
        for entry in reversed(exc.traceback):
            p = str(entry.path)
            if p.startswith(str(TESTS)) and p != str(Path(__file__).resolve()):
                where = f"{Path(p).relative_to(REPO)}:{entry.lineno + 1}"
                break
        text = str(exc.value)
        lines = text.splitlines()
        at = next((i for i, ln in enumerate(lines) if ln.startswith("assert ")), None)
        if where is None or at is None:
            return
        expl = "\n".join([lines[at][len("assert ") :], *lines[at + 1 :]])
        self._record(where, "assert", _source_line(where), parts=_parse_explanation(expl), failed=True)

    def pytest_assertion_pass(self, item, lineno, orig, expl):
        where = _caller_in_tests()
        if where is None:
            return
        parts = _parse_explanation(expl)
        self._record(where, "assert", orig, parts=parts)

    # ---------------------------------------------------------------- the wrapped checks
    def _patch(self):
        import numpy as np

        def wrap(obj, name, measure):
            old = getattr(obj, name)

            @functools.wraps(old)
            def new(*a, **k):
                out = old(*a, **k)  # a failing assert_* raises before anything is recorded
                where = _caller_in_tests(direct=True)
                if where is not None:
                    try:
                        info = measure(*a, **k)
                    except Exception as e:  # measuring must never change what a test does
                        info = {"error": f"{type(e).__name__}: {e}"}
                    if isinstance(out, bool | np.bool_):
                        info["result"] = bool(out)
                    self._record(where, name, _source_line(where), **info)
                return out

            setattr(obj, name, new)
            self._undo.append((obj, name, old))

        def close(a, b, rtol=1e-5, atol=1e-8, *_, **__):
            return _deviation(a, b, rtol, atol)

        def close_testing(actual, desired, rtol=1e-7, atol=0, *_, **__):
            return _deviation(actual, desired, rtol, atol)

        def equal(a, b, *_, **__):
            return _deviation(a, b, 0.0, 0.0)

        wrap(np, "allclose", close)
        wrap(np, "isclose", close)
        wrap(np, "array_equal", equal)
        wrap(np.testing, "assert_allclose", close_testing)
        wrap(np.testing, "assert_array_equal", equal)
        try:
            from geometry.transform import Transform
        except ImportError:  # pragma: no cover - the package is always there in this repo
            return

        def almost(self_T, other, *, atol_m=1e-9, atol_rad=1e-9):
            d = self_T.inverse() @ other
            dt, da = float(np.linalg.norm(d.translation)), float(d.angle)
            return {
                "dev_m": dt,
                "dev_rad": da,
                "atol_m": atol_m,
                "atol_rad": atol_rad,
                "used": _used(dt, atol_m, da, atol_rad),
            }

        wrap(Transform, "almost_equal", almost)

    def _record(self, where: str, kind: str, src: str, **info):
        test = self.item.nodeid if self.item is not None else "<collection>"
        n = self.counts[(test, where)]
        self.counts[(test, where)] += 1
        self._write({"config": self.label, "test": test, "where": where, "n": n, "kind": kind, "src": src, **info})

    def _write(self, rec: dict):
        if self.fh is not None:
            self.fh.write(json.dumps(rec, default=_jsonable) + "\n")
            self.fh.flush()


def _used(dt, at, da, ar):
    parts = [x / t if t > 0 else (0.0 if x == 0 else math.inf) for x, t in ((dt, at), (da, ar))]
    return max(parts)


def _deviation(a, b, rtol, atol) -> dict:
    """Largest |a - b| and the largest fraction of ``atol + rtol |b|`` it uses (inf where no deviation is allowed
    and some occurs; NaN where both are NaN counts as equal, as numpy's checks do by default for assert_*)."""
    import numpy as np

    x = np.asarray(a)
    y = np.asarray(b)
    if x.dtype.kind not in "biufc" or y.dtype.kind not in "biufc":
        return {"nonnumeric": True}
    x, y = np.broadcast_arrays(x.astype(np.float64, copy=False), y.astype(np.float64, copy=False))
    if x.size == 0:
        return {"dev": 0.0, "used": 0.0, "rtol": rtol, "atol": atol, "size": 0}
    both_nan = np.isnan(x) & np.isnan(y)
    with np.errstate(invalid="ignore", over="ignore"):
        d = np.where(both_nan | (x == y), 0.0, np.abs(x - y))
        allowed = atol + rtol * np.abs(y)
        used = np.where(d == 0, 0.0, np.divide(d, allowed, out=np.full_like(d, np.inf), where=allowed > 0))
    return {
        "dev": float(np.max(d)),
        "used": float(np.max(used)),
        "rtol": float(rtol),
        "atol": float(atol),
        "scale": float(np.nanmax(np.abs(y))) if np.isfinite(y).any() else None,
        "size": int(x.size),
    }


def _caller_in_tests(direct: bool = False) -> str | None:
    """``path:line`` of the innermost frame in a test file (tests/**, not this file), or None. ``direct``: only
    when the wrapper's own caller is that frame (a check the product makes inside a call is not the test's)."""
    me = str(Path(__file__).resolve())
    f = sys._getframe(2 if direct else 1)
    while f is not None:
        p = f.f_code.co_filename
        if p.startswith(str(TESTS)) and p != me:
            return f"{Path(p).relative_to(REPO)}:{f.f_lineno}"
        if direct:
            return None
        f = f.f_back
    return None


@functools.lru_cache(maxsize=4096)
def _source_line(where: str) -> str:
    path, line = where.rsplit(":", 1)
    try:
        return (REPO / path).read_text().splitlines()[int(line) - 1].strip()
    except (OSError, IndexError):
        return ""


_APPROX = re.compile(r"^(?P<left>.+?) == (?P<exp>[^±]+?) ± (?P<tol>\S+)$")


def _parse_explanation(expl: str) -> list[dict]:
    """The comparisons of an assert's first explanation line, evaluated: ``[{op, left, right}]`` (numbers where
    they evaluate to one, else None). pytest shows the last comparison of a chain ``a < b < c``."""
    first = expl.split("\n", 1)[0].strip()
    m = _APPROX.match(first)
    if m:
        return [{"op": "approx", "left": _value(m["left"]), "right": _value(m["exp"]), "tol": _value(m["tol"])}]
    try:
        tree = ast.parse(first, mode="eval").body
    except SyntaxError:
        return [{"op": None}]
    comps = tree.values if isinstance(tree, ast.BoolOp) else [tree]
    out = []
    for c in comps:
        if isinstance(c, ast.Compare) and any(isinstance(op, ast.Is | ast.IsNot | ast.In | ast.NotIn) for op in c.ops):
            out.append({"op": None})  # identity and membership: not numbers
        elif isinstance(c, ast.Compare) and len(c.ops) == 1:
            out.append(
                {
                    "op": type(c.ops[0]).__name__,
                    "left": _value(ast.unparse(c.left)),
                    "right": _value(ast.unparse(c.comparators[0])),
                }
            )
        elif isinstance(c, ast.Compare):
            terms = [c.left, *c.comparators]
            for op, lo, hi in zip(c.ops, terms[:-1], terms[1:], strict=True):
                out.append({"op": type(op).__name__, "left": _value(ast.unparse(lo)), "right": _value(ast.unparse(hi))})
        else:
            out.append({"op": None})
    return out


def _value(text: str):
    import numpy as np

    ns = {"np": np, "inf": math.inf, "nan": math.nan, "array": np.array, "__builtins__": {"abs": abs}}
    try:
        v = eval(text, ns)  # the text is pytest's repr of evaluated operands: literals and np.float64(...)
    except Exception:
        return None
    if isinstance(v, bool | np.bool_):
        return None
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.ndim == 0:
        return float(a)
    if a.size <= 16:
        return a.tolist()
    return None


def _jsonable(o):
    try:
        return float(o)
    except (TypeError, ValueError):
        return repr(o)


def _environment() -> dict:
    names = (
        "OPENBLAS_CORETYPE",
        "NUMBA_CPU_NAME",
        "NUMBA_CPU_FEATURES",
        "NPY_DISABLE_CPU_FEATURES",
        "OPENCV_CPU_DISABLE",
    )
    out: dict = {"env": {k: os.environ.get(k) for k in names}}
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

        out["numpy_dispatch"] = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    except ImportError:  # pragma: no cover - numpy < 2
        pass
    if "cv2" in sys.modules:
        out["opencv_cpu"] = sys.modules["cv2"].getCPUFeaturesLine()
    try:
        from threadpoolctl import threadpool_info

        out["blas"] = [
            {"lib": Path(i["filepath"]).name, "architecture": i.get("architecture"), "threads": i.get("num_threads")}
            for i in threadpool_info()
        ]
    except Exception as e:  # pragma: no cover - threadpoolctl ships with scikit-learn
        out["blas"] = repr(e)
    try:
        import numba

        out["numba_cpu"] = [numba.config.CPU_NAME, numba.config.CPU_FEATURES]
        kernels = sys.modules.get("alignment.kernels")
        if kernels is not None:
            hits = misses = 0
            for v in vars(kernels).values():
                st = getattr(v, "stats", None)
                if st is not None and hasattr(st, "cache_hits"):
                    hits += sum(st.cache_hits.values())
                    misses += sum(st.cache_misses.values())
            out["numba_cache"] = {"hits": hits, "misses": misses}
    except Exception as e:  # pragma: no cover
        out["numba_cpu"] = repr(e)
    return out


def plugin_from_environment() -> Recorder | None:
    path = os.environ.get(ENV_LOG)
    if not path:
        return None
    label = os.environ.get(ENV_CONFIG) or os.environ.get("OPENBLAS_CORETYPE") or "default"
    return Recorder(path, label)


# --------------------------------------------------------------------------------------------- reading side
def load(paths: list[str]) -> tuple[list[dict], list[dict]]:
    recs, sessions = [], []
    for p in paths:
        for line in Path(p).read_text().splitlines():
            r = json.loads(line)
            (sessions if r.get("kind") == "session" else recs).append(r)
    return recs, sessions


SMALL, LARGE = {"Lt", "LtE"}, {"Gt", "GtE"}


def checks(rec: dict) -> list[dict]:
    """The numbers one record checks: ``{"q": name, "left": x, "right": y, "op": op}`` for comparisons (which side
    is the measured one is decided per site, in :func:`table`), ``{"q", "value", "limit", "op"}`` otherwise, where
    ``op`` "dev" means value <= limit must hold and "equal" means value == 0."""
    kind = rec["kind"]
    if kind == "assert":
        out = []
        for i, p in enumerate(rec.get("parts", [])):
            left, right, op = p.get("left"), p.get("right"), p.get("op")
            if op == "approx":
                if isinstance(left, float) and isinstance(right, float):
                    out.append(
                        {"q": f"[{i}] |x - expected|", "value": abs(left - right), "limit": p.get("tol"), "op": "dev"}
                    )
            elif op in SMALL | LARGE | {"Eq", "NotEq"} and (isinstance(left, float) or isinstance(right, float)):
                out.append({"q": f"[{i}]", "left": left, "right": right, "op": op})
        return out
    if kind == "almost_equal":
        return [
            {"q": "|dt| m", "value": rec.get("dev_m"), "limit": rec.get("atol_m"), "op": "dev"},
            {"q": "|dR| rad", "value": rec.get("dev_rad"), "limit": rec.get("atol_rad"), "op": "dev"},
        ]
    if "dev" in rec:
        if kind in ("array_equal", "assert_array_equal"):
            return [{"q": "max|a-b|", "value": rec["dev"], "limit": 0.0, "op": "equal"}]
        return [
            {"q": "max|a-b|", "value": rec["dev"], "limit": None, "op": "info"},
            {"q": "share of tol", "value": rec.get("used"), "limit": 1.0, "op": "dev"},
        ]
    return []


def _num(x) -> bool:
    return isinstance(x, float) and math.isfinite(x)


def _spread(vs: list[float]) -> float:
    """(max - min) / max |value| of one check across configs: 0 where all configs agree bit for bit."""
    hi, lo = max(vs), min(vs)
    if hi == lo:
        return 0.0
    scale = max(abs(hi), abs(lo))
    return (hi - lo) / scale if scale > 0 and math.isfinite(scale) else math.inf


def table(recs: list[dict]) -> dict:
    """Per check site (``where``, quantity): the measured values per config, the limit(s), whether the value
    differs between configs for one and the same check (test, occurrence), and the margin: limit / worst for
    "must be small" bounds, worst / limit for "must be large" ones (both >= 1 while the check passes)."""
    raw: dict = defaultdict(list)
    for r in recs:
        for c in checks(r):
            raw[(r["where"], c["q"])].append((r, c))
    out = {}
    for key, items in raw.items():
        r0, c0 = items[0]
        op = c0["op"]
        rows = []  # (config, (test, n), value, limit, sense)
        if "left" in c0:
            lefts = {c.get("left") for _, c in items}
            rights = {c.get("right") for _, c in items}
            measured_left = not (len(lefts) == 1 and len(rights) > 1)
            for r, c in items:
                v, lim = (c["left"], c["right"]) if measured_left else (c["right"], c["left"])
                o = c["op"]
                if not measured_left:  # a < x reads x > a
                    o = {"Lt": "Gt", "LtE": "GtE", "Gt": "Lt", "GtE": "LtE"}.get(o, o)
                sense = "small" if o in SMALL else "large" if o in LARGE else "equal"
                rows.append((r["config"], (r["test"], r["n"]), v, lim, sense))
        else:
            for r, c in items:
                sense = "small" if c["op"] == "dev" else c["op"]
                rows.append((r["config"], (r["test"], r["n"]), c.get("value"), c.get("limit"), sense))
        per_cfg: dict = defaultdict(list)
        same: dict = defaultdict(dict)
        limits = set()
        failed = False
        for cfg, ident, v, lim, _sense in rows:
            if _num(v) or (isinstance(v, float) and math.isinf(v)):
                per_cfg[cfg].append(v)
                same[ident][cfg] = v
            if _num(lim):
                limits.add(lim)
        for r, _ in items:
            failed |= bool(r.get("failed"))
        sense = rows[0][4]
        margin = None
        vals = [v for vs in per_cfg.values() for v in vs]
        pairs = [(v, lim) for _, _, v, lim, _ in rows if _num(v) and _num(lim)]
        if pairs and sense == "small":
            margin = min((lim / v if v > 0 else math.inf) for v, lim in pairs)
        elif pairs and sense == "large":
            margin = min((v / lim if lim > 0 else math.inf) for v, lim in pairs)
        out[key] = {
            "where": key[0],
            "q": key[1],
            "src": r0["src"],
            "sense": sense,
            "op": op,
            "limits": sorted(limits),
            "per_config": {k: (min(v), max(v), len(v)) for k, v in per_cfg.items()},
            "varies": any(len(set(d.values())) > 1 for d in same.values()),
            "spread": max((_spread(list(d.values())) for d in same.values()), default=0.0),
            "constant": len(set(vals)) <= 1,
            "margin": margin,
            "failed": failed,
        }
    return out


def summarise(paths: list[str], only_varying: bool = False, out=sys.stdout) -> dict:
    """Prints the table of :func:`table` as TSV: one row per check site and quantity, min..max per config."""
    recs, sessions = load(paths)
    tab = table(recs)
    configs = sorted({r["config"] for r in recs})
    print("\t".join(["where", "quantity", "sense", "limit", "margin", "spread", *configs, "src"]), file=out)
    for key in sorted(tab, key=lambda k: (k[0].rsplit(":", 1)[0], int(k[0].rsplit(":", 1)[1]), k[1])):
        row = tab[key]
        if only_varying and not row["varies"]:
            continue
        cells = []
        for c in configs:
            v = row["per_config"].get(c)
            cells.append(f"{v[0]:.4g}..{v[1]:.4g}" if v else "-")
        lim = ",".join(f"{x:.4g}" for x in row["limits"][:3]) + ("..." if len(row["limits"]) > 3 else "")
        m = row["margin"]
        flag = f"{row['spread']:.2g}" if row["varies"] else "0"
        fields = [row["where"], row["q"], row["sense"], lim or "-", "-" if m is None else f"{m:.3g}", flag]
        print("\t".join([*fields, *cells, " ".join(row["src"].split())[:110]]), file=out)
    for s in sessions:
        print("# session", json.dumps(s), file=out)
    return tab


ORDER = ("Prescott", "Haswell", "Zen", "SkylakeX", "numba-generic", "baseline")


def _says_measured(where: str) -> bool:
    """The check's line, or one of the four lines above it within its block, gives a measured figure
    ("measured ...", a comment); a module-level limit named in the check counts when its comment does."""
    path, line = where.rsplit(":", 1)
    try:
        lines = (REPO / path).read_text().splitlines()
    except OSError:
        return False
    i = int(line) - 1
    for j in range(i, max(-1, i - 5), -1):
        text = lines[j].strip()
        if j < i and (not text or text.startswith(("def ", "@"))):
            break
        if "measured" in text:
            return True
    names = set(re.findall(r"\b[A-Z][A-Z0-9_]{2,}\b", lines[i]))
    return any(
        re.match(rf"{n}\s*=", ln) and any("measured" in c for c in lines[max(0, k - 4) : k + 1])
        for n in names
        for k, ln in enumerate(lines)
    )


def measured_table(paths: list[str], out=sys.stdout) -> None:
    """Markdown: one row per check whose limit comes from a measured spread (a "measured" comment beside it),
    with min-max per config, the limit and the margin (limit / worst, or worst / limit for lower bounds)."""
    recs, _ = load(paths)
    tab = table(recs)
    seen = {r["config"] for r in recs}
    configs = [c for c in ORDER if c in seen] + sorted(seen - set(ORDER))
    print("| check | quantity | " + " | ".join(configs) + " | limit | margin |", file=out)
    print("|---|---|" + "---|" * len(configs) + "---|---|", file=out)
    for key in sorted(tab, key=lambda k: (k[0].rsplit(":", 1)[0], int(k[0].rsplit(":", 1)[1]), k[1])):
        row = tab[key]
        if row["sense"] not in ("small", "large") or not _says_measured(row["where"]):
            continue
        if row["margin"] is None or not math.isfinite(row["margin"]):
            continue  # a range's open side, or a bound no value approaches
        if re.search(r"\bwrong\b|_off\b|\boff\b|\bearly\b|fails|^assert not", _source_line(row["where"])):
            continue  # the known wrong answer each measured check is also run on
        cells = []
        for c in configs:
            v = row["per_config"].get(c)
            cells.append("-" if not v else f"{v[0]:.3g}" if v[0] == v[1] else f"{v[0]:.3g}-{v[1]:.3g}")
        lim = ", ".join(f"{x:.3g}" for x in row["limits"][:2]) + (" ..." if len(row["limits"]) > 2 else "")
        m = row["margin"]
        where = row["where"].replace("tests/", "", 1)
        src = " ".join(row["src"].split())[:70].replace("|", "\\|")
        name = row["q"] if row["q"] != "[0]" else ""
        print(
            f"| {where} `{src}` | {name} | "
            + " | ".join(cells)
            + f" | {lim or '-'} | "
            + ("-" if m is None else f"{m:.2g}x")
            + " |",
            file=out,
        )


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    ap.add_argument("logs", nargs="+", help="JSONL files written with TOLERANCE_LOG")
    ap.add_argument("--varying", action="store_true", help="only the checks whose value differs between configs")
    ap.add_argument("--measured", action="store_true", help="Markdown table of the checks with a measured limit")
    a = ap.parse_args()
    if a.measured:
        measured_table(a.logs)
    else:
        summarise(a.logs, only_varying=a.varying)
