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

import functools
import os
import tempfile
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .errors import DatasetError
from .fuzz import ALLOWANCE_FACTOR, ALLOWANCE_MB, GENERIC, FuzzTarget, run_fuzz
from .registry import load_cloud, save_cloud
from .trajectories import load_trajectory, save_trajectory
from .types import Cloud, Trajectory

__all__ = [
    "FORMATS",
    "make_benchmark_cloud",
    "reader_fuzz_targets",
    "run_reader_benchmark",
    "plot_reader_benchmark",
    "fuzz_file",
]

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


#: Corruption kinds per cloud format (beyond the random damage of GENERIC).
_CLOUD_LIES = {
    "pcd ascii": ("declared number",),
    "pcd binary": ("declared number", "binary length word"),
    "pcd binary_compressed": ("declared number", "pcd lzf block size", "binary length word"),
    "ply binary": ("declared number", "binary length word"),
    "ply ascii": ("declared number",),
    "npy": ("declared number", "binary length word"),
    "npz": ("npz member shape", "npz member bomb", "zip member size"),
    "xyz": ("declared number",),
    "pts": ("declared number",),
}


def _decoded_bytes(cloud: Cloud) -> int:
    """Bytes of the arrays a read of ``cloud`` returns (points as float64 plus every field)."""
    return int(cloud.points.size * 8 + sum(np.asarray(v).nbytes for v in cloud.fields.values()))


def _cloud_targets(small: Cloud, folder: Path) -> list[FuzzTarget]:
    """One target per writable cloud format (:data:`FORMATS`): ``small`` saved in it, read by ``load_cloud``."""
    cloud_reader = functools.partial(load_cloud, allow_empty=True)
    targets = []
    for label, fname, enc in FORMATS:
        path = folder / f"s_{label.replace(' ', '_')}{Path(fname).suffix}"
        blob = save_cloud(path, small, encoding=enc).read_bytes()
        targets.append(
            FuzzTarget(
                label, fname, blob, cloud_reader, (DatasetError,), GENERIC + _CLOUD_LIES[label], _decoded_bytes(small)
            )
        )
    return targets


def _depth_png_target(rng: np.random.Generator) -> FuzzTarget:
    """A 640x480 uint16 TUM depth PNG (depths 5000-5007, drawn from ``rng``), read as a cloud."""
    import cv2

    depth = (rng.integers(0, 8, (480, 640)) + 5000).astype(np.uint16)
    ok, png = cv2.imencode(".png", depth)
    return FuzzTarget(
        "depth png",
        "d.png",
        png.tobytes(),
        functools.partial(load_cloud, format="tum_depth", allow_empty=True),
        (DatasetError,),
        GENERIC + ("png ihdr size", "binary length word"),
        480 * 640 * (2 + 24 + 8),
    )


#: Corruption kinds per bag kind (beyond the random damage of GENERIC).
_BAG_LIES = {
    "ros1": ("ros1 length", "binary length word"),
    "ros2_mcap": ("mcap length", "binary length word"),
    "ros2_sqlite3": ("sqlite header field", "binary length word"),
}


def _bag_targets(small: Cloud, folder: Path) -> list[FuzzTarget]:
    """One target per bag kind: ``small`` as a PointCloud2 message plus a JointState, read by every bag reader."""
    targets = []
    for kind, lies in _BAG_LIES.items():
        blob, suffix = _bag_bytes(folder / f"bag_{kind}", kind, small)
        targets.append(
            FuzzTarget(
                f"bag {kind}",
                f"b{suffix}",
                blob,
                _read_bag_fully,
                (DatasetError,),
                GENERIC + lies,
                _decoded_bytes(small),
            )
        )
    return targets


def _trajectory_targets(folder: Path, rng: np.random.Generator, seed: int) -> list[FuzzTarget]:
    """Our trajectory NPZ and CSV files: 50 samples of 7 joints (drawn from ``rng``), read by ``load_trajectory``."""
    traj = Trajectory(
        np.arange(50) * 0.02, rng.normal(size=(50, 7)), tuple(f"j{i}" for i in range(7)), "success", {"seed": seed}
    )
    targets = []
    for suffix, lies in (
        (".npz", ("npz member shape", "npz member bomb", "zip member size")),
        (".csv", ("long number",)),
    ):
        blob = save_trajectory(folder / f"t{suffix}", traj).read_bytes()
        targets.append(
            FuzzTarget(
                f"trajectory {suffix[1:]}",
                f"t{suffix}",
                blob,
                load_trajectory,
                (DatasetError,),
                GENERIC + lies,
                50 * 8 * 8,
            )
        )
    return targets


def _pose_targets(folder: Path) -> list[FuzzTarget]:
    """The JSON and YAML pose files of geometry, read by ``read_pose_file``."""
    from geometry import PoseFileError, Transform, read_pose_file, write_pose_file

    T = Transform.from_euler("xyz", [0.3, -0.2, 1.1], [0.5, 0.1, 0.9])
    targets = []
    for suffix in (".json", ".yaml"):
        blob = write_pose_file(folder / f"p{suffix}", T, "cam", "obj").read_bytes()
        targets.append(
            FuzzTarget(
                f"pose {suffix[1:]}",
                f"p{suffix}",
                blob,
                read_pose_file,
                (PoseFileError,),
                GENERIC + ("nesting", "long number"),
                0,
            )
        )
    return targets


def reader_fuzz_targets(small: Cloud, folder: Path, seed: int) -> list[FuzzTarget]:
    """The fuzz targets of the datasets layer: every writable cloud format, a TUM depth PNG, the three bag
    kinds, our trajectory NPZ / CSV and the JSON / YAML pose files, each a small valid file made here."""
    d = Path(folder)
    # one generator for the depth image and then the trajectory, in this order (the files are fixed by the seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    targets = _cloud_targets(small, d)
    targets.append(_depth_png_target(rng))
    targets += _bag_targets(small, d)
    targets += _trajectory_targets(d, rng, seed)
    targets += _pose_targets(d)
    return targets


def run_reader_benchmark(
    *,
    n_points: int = 200_000,
    seed: int = 0,
    repeats: int = 3,
    fuzz_cases: int = 200,
    fuzz_points: int = 200,
    extra_targets: Sequence[FuzzTarget] | Callable[[Path], Sequence[FuzzTarget]] = (),
    workers: int = 2,
    start_method: str = "fork",
    on_step: Callable[[str], None] | None = None,
) -> dict:
    """Run both parts; returns a JSON-ready dict (``formats``: one row per format, ``fuzz``: per fuzz target).

    ``extra_targets`` adds fuzz targets of higher layers (the ugm CLI adds the trajectory library), or a function
    of the working folder returning them. Each fuzz case runs in a child process (:func:`datasets.fuzz.run_fuzz`).
    """
    step = on_step or (lambda _msg: None)
    big = make_benchmark_cloud(n_points, seed)
    small = make_benchmark_cloud(fuzz_points, seed + 1)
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
            p.unlink()
            step(f"speed {label}")
        targets = reader_fuzz_targets(small, d, seed)
        targets += list(extra_targets(d) if callable(extra_targets) else extra_targets)
        t0 = time.perf_counter()
        if fuzz_cases:
            for i, target in enumerate(targets):
                fuzz[target.name] = run_fuzz(
                    target, fuzz_cases, seed, d, format_index=i, workers=workers, start_method=start_method
                )
                step(f"fuzz {target.name}")
        fuzz_wall = time.perf_counter() - t0
    worst = max(fuzz.items(), key=lambda kv: kv[1]["worst_allowance_fraction"] or 0.0, default=(None, None))
    return {
        "benchmark": "readers",
        "seed": seed,
        "n_points": n_points,
        "repeats": repeats,
        "fuzz_cases_per_format": fuzz_cases,
        "fuzz_workers": workers,
        "fuzz_start_method": start_method,
        "formats": rows,
        "fuzz": fuzz,
        "fuzz_cases_total": sum(f["cases"] for f in fuzz.values()),
        "fuzz_untyped_total": sum(f["failures"] for f in fuzz.values()),
        "fuzz_over_memory_total": sum(f["over_memory_target"] for f in fuzz.values()),
        "fuzz_worst_allowance_fraction": worst[1]["worst_allowance_fraction"] if worst[1] else None,
        "fuzz_worst_format": worst[0],
        "fuzz_peak_mb_max": max((f["peak_mb_max"] or 0.0 for f in fuzz.values()), default=None),
        "fuzz_wall_s": fuzz_wall,
        "target": {
            "fuzz_untyped_total": 0,
            "fuzz_over_memory_total": 0,
            "memory": f"peak <= {ALLOWANCE_FACTOR:g} x max(file, decoded) + {ALLOWANCE_MB:g} MB",
        },
        "cpu_count": os.cpu_count(),
    }


def plot_reader_benchmark(result: dict, path: str | Path) -> Path:
    """Bar charts: read/write throughput per format and the fuzz outcome shares. Written with the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["formats"]
    labels = [r["format"] for r in rows]
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(19, 5.2))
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
    for key, colour in (("read", "tab:green"), ("typed_error", "tab:blue"), ("failures", "tab:red")):
        vals = np.array([fz[n][key] / max(fz[n]["cases"], 1) for n in names])
        ax2.bar(names, vals, bottom=bottom, color=colour, label=key)
        bottom += vals
    ax2.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax2.set_ylabel("share of corrupted files")
    ax2.set_title(f"corruption fuzz: {result['fuzz_untyped_total']} untyped / timeouts / crashes")
    ax2.legend(loc="lower right")
    ax3.bar(names, [fz[n]["worst_allowance_fraction"] or 0.0 for n in names], color="tab:purple")
    ax3.axhline(1.0, color="tab:red", lw=1)
    ax3.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax3.set_ylabel("worst case peak / allowance")
    ax3.set_title(f"peak memory per case; allowance {result['target']['memory']}", fontsize=9)
    fig.tight_layout()
    from datasets.figures import save_figure

    return save_figure(fig, path, dpi=110)
