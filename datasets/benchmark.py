"""The readers benchmark (``ugm bench readers``): speed and robustness of every writable format.

1. **Round trip and speed**: a seeded random cloud of ``n_points`` (rgb, intensity, label, normals) is written and
   read back in each format/encoding; we report write/read time (best of ``repeats``), file size, throughput and
   the largest coordinate error of the round trip (float32 formats ~1e-7 m; NPY/NPZ exactly 0).
2. **Corruption fuzz**: ``fuzz_cases`` seeded corruptions per format (truncation at a random byte, random bytes in
   the header region, random bytes anywhere) of a small valid file, each read with ``load_cloud``. Every outcome
   must be either a cloud or a typed :class:`~datasets.DatasetError`; anything else (a library exception leaking
   out) counts as ``untyped`` and is listed. Target: 0 untyped. Trajectory NPZ/CSV files are fuzzed the same way.

No recorded data is needed. Times depend on the machine and its load; the fuzz counts are exact for a seed.
"""

from __future__ import annotations

import os
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .errors import DatasetError
from .registry import load_cloud, save_cloud
from .trajectories import load_trajectory, save_trajectory
from .types import Cloud, Trajectory

__all__ = ["FORMATS", "make_benchmark_cloud", "run_reader_benchmark", "plot_reader_benchmark", "fuzz_file"]

#: (label, file name, encoding) of every writable cloud format.
FORMATS: tuple[tuple[str, str, str | None], ...] = (
    ("pcd ascii", "c.pcd", "ascii"),
    ("pcd binary", "c.pcd", "binary"),
    ("pcd binary_compressed", "c.pcd", "binary_compressed"),
    ("ply binary", "c.ply", "binary_little_endian"),
    ("ply ascii", "c.ply", "ascii"),
    ("npy", "c.npy", None),
    ("npz", "c.npz", None),
    ("xyz", "c.xyz", None),
    ("pts", "c.pts", None),
)


def make_benchmark_cloud(n_points: int, seed: int) -> Cloud:
    """A seeded cloud: points (N, 3) uniform in a 4 m cube, rgb, intensity (float32), label (uint16), normals."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0]))
    nrm = rng.normal(size=(n_points, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    fields = {
        "rgb": rng.integers(0, 256, (n_points, 3), dtype=np.uint8),
        "intensity": rng.uniform(0, 1000, n_points).astype(np.float32),
        "label": rng.integers(0, 50, n_points).astype(np.uint16),
        "normal_x": nrm[:, 0].astype(np.float32),
        "normal_y": nrm[:, 1].astype(np.float32),
        "normal_z": nrm[:, 2].astype(np.float32),
    }
    return Cloud(rng.uniform(-2, 2, (n_points, 3)), fields, source=f"bench:{seed}")


def _best(fn: Callable[[], object], repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return float(best)


def _corrupt(blob: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    b = bytearray(blob)
    mode = int(rng.integers(0, 3))
    if mode == 0:
        return "truncate", bytes(b[: int(rng.integers(0, len(b)))])
    span = min(len(b), 400) if mode == 1 else len(b)
    for _ in range(int(rng.integers(1, 9))):
        b[int(rng.integers(0, span))] = int(rng.integers(0, 256))
    return ("header bytes" if mode == 1 else "random bytes"), bytes(b)


def fuzz_file(
    blob: bytes, name: str, reader: Callable[[Path], object], cases: int, rng: np.random.Generator, folder: Path
) -> dict:
    """Read ``cases`` corrupted copies of ``blob``; count clouds, typed errors and untyped exceptions."""
    out = {"cases": cases, "read": 0, "typed_error": 0, "untyped": 0, "untyped_examples": []}
    p = folder / f"fuzz_{name}"
    for _ in range(cases):
        mode, data = _corrupt(blob, rng)
        p.write_bytes(data)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                reader(p)
            out["read"] += 1
        except DatasetError:
            out["typed_error"] += 1
        except Exception as e:  # the thing the benchmark exists to find
            out["untyped"] += 1
            if len(out["untyped_examples"]) < 5:
                tb = traceback.extract_tb(e.__traceback__)[-1]
                out["untyped_examples"].append(
                    f"{mode}: {type(e).__name__}: {str(e)[:120]} ({Path(tb.filename).name}:{tb.lineno})"
                )
    return out


def _bag_bytes(path: Path, kind: str, cloud: Cloud) -> tuple[bytes, str]:
    """A bag with one PointCloud2 (x y z float32 + rgb) and one JointState, written with rosbags' writers;
    returns the bytes of its storage file (the .bag, .mcap or .db3) and that file's suffix."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    PF = T["sensor_msgs/msg/PointField"]
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam")
    rec = np.zeros(len(cloud), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"] = cloud.points.T
    c = cloud.rgb.astype(np.uint32)
    rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    pc2 = T["sensor_msgs/msg/PointCloud2"](
        header=header,
        height=1,
        width=len(cloud),
        fields=[PF(name=a, offset=4 * i, datatype=7, count=1) for i, a in enumerate(("x", "y", "z", "rgb"))],
        is_bigendian=False,
        point_step=16,
        row_step=16 * len(cloud),
        data=np.frombuffer(rec.tobytes(), np.uint8),
        is_dense=True,
    )
    js = T["sensor_msgs/msg/JointState"](
        header=header, name=["a", "b"], position=np.array([0.1, 0.2]), velocity=np.zeros(0), effort=np.zeros(0)
    )
    if kind == "ros1":
        w, ser, target = Writer1(path.with_suffix(".bag")), ts.serialize_ros1, path.with_suffix(".bag")
    else:
        plugin = StoragePlugin.MCAP if kind == "ros2_mcap" else StoragePlugin.SQLITE3
        w, ser, target = Writer2(path, version=9, storage_plugin=plugin), ts.serialize_cdr, path
    with w:
        c1 = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        c2 = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        w.write(c1, 1_000_000_000, ser(pc2, "sensor_msgs/msg/PointCloud2"))
        w.write(c2, 1_000_000_000, ser(js, "sensor_msgs/msg/JointState"))
    f = target if target.is_file() else next(x for x in target.iterdir() if x.suffix in (".mcap", ".db3"))
    return f.read_bytes(), f.suffix


def _read_bag_fully(p: Path) -> None:
    from .bags import list_topics, read_joint_states

    list_topics(p)
    load_cloud(p, topic="/points", allow_empty=True)
    read_joint_states(p, "/joint_states")


def run_reader_benchmark(
    *,
    n_points: int = 200_000,
    seed: int = 0,
    repeats: int = 3,
    fuzz_cases: int = 200,
    fuzz_points: int = 200,
    on_step: Callable[[str], None] | None = None,
) -> dict:
    """Run both parts; returns a JSON-ready dict (``formats``: one row per format, ``fuzz``: per format)."""
    step = on_step or (lambda _msg: None)
    big = make_benchmark_cloud(n_points, seed)
    small = make_benchmark_cloud(fuzz_points, seed + 1)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    rows, fuzz = [], {}
    with tempfile.TemporaryDirectory(prefix="ugm-bench-readers-") as tmp:
        d = Path(tmp)
        for label, fname, enc in FORMATS:
            p = d / fname
            t_write = _best(lambda p=p, enc=enc: save_cloud(p, big, encoding=enc), repeats)
            t_read = _best(lambda p=p: load_cloud(p), repeats)
            back = load_cloud(p)
            err = float(np.abs(back.points - big.points).max())
            kept = sorted(k for k in big.fields if k in back.fields)
            rows.append(
                {
                    "format": label,
                    "points": n_points,
                    "write_s": t_write,
                    "read_s": t_read,
                    "read_mpts_per_s": n_points / t_read / 1e6,
                    "size_mb": p.stat().st_size / 1e6,
                    "bytes_per_point": p.stat().st_size / n_points,
                    "max_coord_error_m": err,
                    "fields_kept": kept,
                }
            )
            step(f"speed {label}")
            small_path = save_cloud(d / f"s_{fname}", small, encoding=enc)
            fuzz[label] = fuzz_file(
                small_path.read_bytes(),
                f"{label.replace(' ', '_')}{Path(fname).suffix}",
                lambda q: load_cloud(q, allow_empty=True),
                fuzz_cases,
                rng,
                d,
            )
            step(f"fuzz {label}")
        for kind in ("ros1", "ros2_mcap", "ros2_sqlite3"):
            blob, suffix = _bag_bytes(d / f"bag_{kind}", kind, small)
            fuzz[f"bag {kind}"] = fuzz_file(blob, f"bag_{kind}{suffix}", _read_bag_fully, fuzz_cases, rng, d)
            step(f"fuzz bag {kind}")
        traj = Trajectory(
            np.arange(50) * 0.02, rng.normal(size=(50, 7)), tuple(f"j{i}" for i in range(7)), "success", {"seed": seed}
        )
        for suffix in (".npz", ".csv"):
            blob = save_trajectory(d / f"t{suffix}", traj).read_bytes()
            fuzz[f"trajectory {suffix[1:]}"] = fuzz_file(blob, f"t{suffix}", load_trajectory, fuzz_cases, rng, d)
            step(f"fuzz trajectory {suffix[1:]}")
    total_untyped = sum(f["untyped"] for f in fuzz.values())
    return {
        "benchmark": "readers",
        "seed": seed,
        "n_points": n_points,
        "repeats": repeats,
        "fuzz_cases_per_format": fuzz_cases,
        "formats": rows,
        "fuzz": fuzz,
        "fuzz_untyped_total": total_untyped,
        "target": {"fuzz_untyped_total": 0},
        "cpu_count": os.cpu_count(),
    }


def plot_reader_benchmark(result: dict, path: str | Path) -> Path:
    """Bar charts: read/write throughput per format and the fuzz outcome shares. Written with the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["formats"]
    labels = [r["format"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 4.8))
    x = np.arange(len(rows))
    ax1.bar(x - 0.2, [r["points"] / r["read_s"] / 1e6 for r in rows], 0.4, label="read")
    ax1.bar(x + 0.2, [r["points"] / r["write_s"] / 1e6 for r in rows], 0.4, label="write")
    ax1.set_xticks(x, labels, rotation=45, ha="right")
    ax1.set_ylabel("million points / s")
    ax1.set_yscale("log")
    ax1.set_title(f"{result['n_points']} points, seed {result['seed']}")
    ax1.legend()
    names = list(result["fuzz"])
    fz = result["fuzz"]
    bottom = np.zeros(len(names))
    for key, colour in (("read", "tab:green"), ("typed_error", "tab:blue"), ("untyped", "tab:red")):
        vals = np.array([fz[n][key] / fz[n]["cases"] for n in names])
        ax2.bar(names, vals, bottom=bottom, color=colour, label=key)
        bottom += vals
    ax2.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax2.set_ylabel("share of corrupted files")
    ax2.set_title(f"corruption fuzz: {result['fuzz_untyped_total']} untyped exceptions")
    ax2.legend(loc="lower right")
    fig.tight_layout()
    from datasets.figures import save_figure

    return save_figure(fig, path, dpi=110)
