"""The monitor benchmark: leave-one-out over a library (simulated) or a Baxter skill (real), the brute-force check,
the seed's baseline and the online flag, written as ``monitor_bench.json`` plus two pictures.

Definitions (as the seed counted them)
--------------------------------------
* ``loo_accuracy``: each execution classified by the monitor fitted on all the others (its outlier threshold
  calibrated on those others only); an execution beyond the threshold counts as flagged (failure).
* ``called_success_but_failed``: failed executions among those called successful (a fraction).
* ``called_failure_but_succeeded``: successful executions among those called failed (a fraction).
* ``classify_ms``: wall time of :meth:`Monitor.classify` for one raw execution against the rest of the library
  (representation, normalisation, pruned exact kNN, vote), median and 95th percentile.
* ``matches_brute_force``: whether, for every query, the pruned search returned the same neighbours and
  distances as brute-force DTW over the same library (computed in the same run).
* ``baseline_1nn_accuracy``: plain 1-NN, dependent multivariate DTW on the raw series at the recorded rate,
  Sakoe-Chiba window 20, each channel z-normalised over the whole set.
* ``online``: each execution streamed against the others (the threshold calibrated on those others only).
  ``detected_rate``: failures flagged no later than ``detect_within_s`` after the event (sim: the slip, or the
  end of the turn when the valve just did not turn far enough; Baxter: at or before the labelled anomaly signal
  time, so ``detect_within_s = 0``). ``median_delay_s``: flag time minus event time over flagged failures
  (negative = earlier). ``false_alarm_rate``: successful executions flagged at any time.
  ``online_detected_within_s`` (beyond the seed's keys): per delay of :data:`DELAYS_REPORTED_S`, the failures
  flagged no later than that after their event.
* ``online_phase_reach`` (``--split placement``): the failures that at least one of the phase rule's candidate
  terms flags within ``online_phase_within_s`` of the event at a limit flagging no success of the other
  placements (no false-alarm budget; :func:`monitoring.phase.phase_term_reach`): what the terms can reach at
  all, beside what the budgeted rule reached (``online``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geometry.fileio import write_json, write_jsonl

from .dtw import Normaliser, distance_matrix
from .errors import SeriesError
from .monitor import LocalRules, Monitor, MonitorSettings, event_index, local_rules, represent
from .novelty import NoveltyFeatures, novelty_scale
from .online import BreakawayFeatures, calibrate_online, first_flag, open_end_costs

__all__ = ["run_monitor_bench", "BAXTER_SETTINGS", "SIM_SETTINGS", "load_sim_set", "load_baxter_set"]

#: The settings of a ``joint``-representation library (one placement, one plan): joint positions decimated
#: 50 -> 5 Hz, raw radians (every execution shares one plan, so absolute joint values carry the deflection caused by
#: the grasp); ``ugm bench monitor --split loo`` uses them on such a library.
SIM_SETTINGS = MonitorSettings(decimate=10, window=3, normalisation="none", n_neighbors=1)
#: The Baxter representation: log1p of all six channels (force/torque norms, speed norms and tactile std span
#: orders of magnitude; log1p keeps the empty-gripper tactile level apart from low-signal held objects), 20 Hz,
#: channels z-normalised (over the training executions of each fold), window 20 (1 s); offline 1-NN
#: (leave-one-out errors 1 / 1 / 1 on skills 4 / 5 / 7). Online: the channel break-away rule, the sample-novelty
#: rule or both, chosen per library by leave-one-out (:func:`monitoring.monitor.local_rules`), flagging on the
#: first sample. Each rule's features and factor are chosen per library as well
#: (:func:`monitoring.online.select_breakaway` among :data:`BAXTER_BREAKAWAY_GRID`, the successes' critical
#: factors doubled (margin 2); :func:`monitoring.novelty.select_novelty` among :data:`BAXTER_NOVELTY_GRID`,
#: margin 1.2), each against a 2 % false-alarm budget (:func:`monitoring.novelty.allowed_false_alarms`); see
#: docs/monitoring.md for the configurations measured. The summed-cost and neighbour-vote rules are off: on these
#: skills they added false alarms faster than detections.
BAXTER_BREAKAWAY_GRID = (
    BreakawayFeatures((("repr", 2),), 10),  # change over 0.1 s, envelope +-0.5 s (the fixed rule's setting)
    BreakawayFeatures((("repr", 1),), 10),  # faster change
    BreakawayFeatures((("repr", 5),), 10),  # slower change
    BreakawayFeatures((("repr", 2),), 5),  # tighter / looser envelope in time
    BreakawayFeatures((("repr", 2),), 20),
    BreakawayFeatures((("raw", 2),), 10),  # change in recorded units (a force step, not a ratio)
    BreakawayFeatures((("repr", 2), ("repr", 0)), 10),  # change and level
    BreakawayFeatures((("repr", 2), ("raw", 2)), 10),  # change in both spaces
)
#: Sample-novelty candidates (:mod:`monitoring.novelty`): levels and 1-sample changes of all six channels, of the
#: force/torque and speed norms alone, of the two tactile channels alone; successes' samples within +-0.5 s; each
#: sample's distance compared with the successes' largest distance within +-0.5 s of the same time (local 10),
#: not with their largest over the whole motion: a quiet phase then gets a tight limit of its own.
BAXTER_NOVELTY_GRID = (
    NoveltyFeatures(None, (1,), 10, local=10),
    NoveltyFeatures((0, 1, 2, 3), (1,), 10, local=10),
    NoveltyFeatures((4, 5), (1,), 10, local=10),
)
BAXTER_SETTINGS = MonitorSettings(
    decimate=1,
    window=20,
    normalisation="zscore-global",
    n_neighbors=1,
    log1p_channels=(0, 1, 2, 3, 4, 5),
    online_rules=("channel-breakaway", "sample-novelty"),
    online_choose_rules=True,
    online_persist=1,
    online_breakaway_budget=0.02,
    online_breakaway_margin=2.0,
    online_breakaway_grid=BAXTER_BREAKAWAY_GRID,
    online_novelty_grid=BAXTER_NOVELTY_GRID,
    online_novelty_budget=0.02,
    online_novelty_margin=1.2,
    online_choice_budget=0.02,
)


#: The delays after the event (seconds) at which ``online_detected_within_s`` counts the flagged failures.
DELAYS_REPORTED_S = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0)


def load_sim_set(library, robot: str, task: str) -> dict:
    """A library's ``joint``-representation executions of ``robot``/``task`` as the benchmark takes them: ``t``,
    ``q``, ``labels``, ``events`` (:func:`monitoring.monitor.event_time`), ``ids`` and ``channels``."""
    return _set_of(library.records(robot, task, representation="joint"))


def load_baxter_set(root: str | Path, skill: int) -> dict:
    from datasets.baxter import load_baxter

    trs = load_baxter(root, skill)
    return {
        "t": [tr.t for tr in trs],
        "q": [tr.q for tr in trs],
        "labels": [tr.label for tr in trs],
        "events": [tr.meta.get("anomaly_time_s") if tr.label != "success" else None for tr in trs],
        "ids": [tr.meta.get("file") for tr in trs],
        "channels": trs[0].joint_names if trs else (),
    }


def _nn_excluding(D: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row: nearest and second-nearest other column (index and distance)."""
    Dm = D.copy()
    np.fill_diagonal(Dm, np.inf)
    o = np.argsort(Dm, axis=1, kind="stable")[:, :2]
    r = np.arange(len(D))
    return o[:, 0], Dm[r, o[:, 0]], o[:, 1], Dm[r, o[:, 1]]


def _loo_predictions(D: np.ndarray, y: np.ndarray, s: MonitorSettings) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out labels from a full distance matrix, with the outlier threshold of each fold calibrated on
    the other executions only (their distance to their nearest other, excluding the held-out one)."""
    M = len(D)
    n1, d1, n2, d2 = _nn_excluding(D)
    pred = np.empty(M, dtype=object)
    flagged_unknown = np.zeros(M, dtype=bool)
    classes = np.unique(y)
    for e in range(M):
        keep = np.arange(M) != e
        nn_d = np.where(n1 == e, d2, d1)[keep]
        thr = np.quantile(nn_d, s.threshold_quantile) * s.threshold_margin
        row = D[e].copy()
        row[e] = np.inf
        order = np.lexsort((np.arange(M), row))[: s.n_neighbors]
        votes = {c: 0 for c in classes}
        for j in order:
            votes[y[j]] += 1
        lab = max(classes, key=lambda c: (votes[c], -list(classes).index(c)))
        if row[order[0]] > thr:
            lab, flagged_unknown[e] = s.outlier_label, True
        pred[e] = lab
    return pred, flagged_unknown


def _loo_predictions_refit(
    R: Sequence[np.ndarray], y: np.ndarray, s: MonitorSettings, prog: Callable[[str, int, int], None]
) -> tuple[np.ndarray, np.ndarray]:
    """Leave-one-out labels where fold e normalises with a :class:`Normaliser` fitted on the executions other
    than e (as ``Monitor.fit(others)`` does), then as :func:`_loo_predictions` with that fold's distances."""
    M = len(R)
    pred = np.empty(M, dtype=object)
    unknown = np.zeros(M, dtype=bool)
    for e in range(M):
        nz = Normaliser.fit([R[m] for m in range(M) if m != e], s.normalisation)
        De = distance_matrix([nz(x) for x in R], window=s.window)
        p, u = _loo_predictions(De, y, s)
        pred[e], unknown[e] = p[e], u[e]
        prog("leave-one-out (per-fold normalisation)", e + 1, M)
    return pred, unknown


def _online_loo(
    T: np.ndarray | None,
    succ: np.ndarray,
    lengths: np.ndarray,
    s: MonitorSettings,
    times: Sequence[np.ndarray],
    events: Sequence[float | None],
    R: Sequence[np.ndarray] | None = None,
    chosen: list | None = None,
) -> list[int | None]:
    """First flag index per execution (decimated samples), each against all the others, calibrated on the
    others only. T : (M, M, L) open-end costs, NaN past each query's length (None when no cost rule is active);
    R : the un-normalised representations (needed by the local rules -- channel break-away, sample novelty --
    whose calibration for execution e, features, limits and the choice between them by leave-one-out too, is
    :func:`monitoring.monitor.local_rules` on the executions other than e: the product's function). ``chosen``
    collects per execution ``(rules label, break-away label, factor, novelty label)``."""
    M = len(lengths)
    locs = [LocalRules(tuple(s.online_rules), None, None)] * M  # no local rule active
    breaks: list[np.ndarray | None] = [None] * M
    novel: list[np.ndarray | None] = [None] * M
    if {"channel-breakaway", "sample-novelty"} & set(s.online_rules):
        if R is None:
            raise ValueError("the local online rules need the representations R")
        locs, breaks, novel = _local_rules_loo(R, succ, lengths, s, times, events, chosen)
    if T is None:  # no cost rule: the local rules alone
        out = []
        for e in range(M):
            cal = calibrate_online(
                np.full((1, 1), np.nan),
                persist=s.online_persist,
                rules=locs[e].rules,
                breakaway=locs[e].breakaway,
                novelty=locs[e].novelty,
            )
            out.append(first_flag(np.zeros(lengths[e]), cal, None, breaks[e], novel[e]))
        return out
    votes = _failed_neighbour_votes(T, succ, lengths, s, times, events)  # before T is overwritten below
    a1, b1, b2 = _nearest_successes(T, succ)
    past = np.arange(T.shape[2])[None, :] >= lengths[:, None]
    out: list[int | None] = []
    sidx = np.where(succ)[0]
    for e in range(M):
        # Successful executions other than e, each against successful references other than itself and e.
        rows = sidx[sidx != e]
        dS = np.where(a1[rows] == e, b2[rows], b1[rows])
        dS = np.where(past[rows], np.nan, dS)
        dS = np.where(np.isfinite(dS) | np.isnan(dS), dS, np.nan)
        cal = calibrate_online(
            dS,
            quantile=s.online_quantile,
            margin=s.online_margin,
            persist=s.online_persist,
            vote_k=s.online_vote_k,
            vote_need=s.online_vote_need,
            rules=locs[e].rules,
            breakaway=locs[e].breakaway,
            novelty=locs[e].novelty,
        )
        mine = b1[e, : lengths[e]]  # already excludes e itself
        out.append(first_flag(mine, cal, votes[e], breaks[e], novel[e]))
    return out


def _local_rules_loo(
    R: Sequence[np.ndarray],
    succ: np.ndarray,
    lengths: np.ndarray,
    s: MonitorSettings,
    times: Sequence[np.ndarray],
    events: Sequence[float | None],
    chosen: list | None,
) -> tuple[list[LocalRules], list[np.ndarray | None], list[np.ndarray | None]]:
    """Per execution e, the local rules calibrated on the others (:func:`monitoring.monitor.local_rules`) and
    where e's samples break them: (rules, break-away hits (L_e,) bool or None, novelty hits or None). Appends
    e's choice to ``chosen`` (see :func:`_online_loo`)."""
    M = len(lengths)
    labels = np.where(succ, s.success_label, s.outlier_label)
    ev_idx = [None if succ[m] else event_index(times[m], events[m], s.decimate) for m in range(M)]
    locs: list[LocalRules] = []
    breaks: list[np.ndarray | None] = [None] * M
    novel: list[np.ndarray | None] = [None] * M
    cache: dict = {}
    for e in range(M):  # the product's calibration on the executions other than e
        keep = [m for m in range(M) if m != e]
        loc = local_rules(R, labels, s, event_idx=ev_idx, rows=keep, novelty_cache=cache)
        locs.append(loc)
        if loc.breakaway is not None:
            breaks[e] = loc.breakaway.hits(loc.breakaway.features.changes(R[e], s.log1p_channels))[: lengths[e]]
        if loc.novelty is not None:
            novel[e] = loc.novelty.hits(R[e])[: lengths[e]]
        if chosen is not None:
            chosen.append(
                (
                    loc.label,
                    loc.breakaway.features.label() if loc.breakaway is not None else None,
                    loc.breakaway.factor if loc.breakaway is not None else None,
                    loc.novelty.features.label() if loc.novelty is not None else None,
                )
            )
    return locs, breaks, novel


def _failed_neighbour_votes(
    T: np.ndarray,
    succ: np.ndarray,
    lengths: np.ndarray,
    s: MonitorSettings,
    times: Sequence[np.ndarray],
    events: Sequence[float | None],
) -> list[np.ndarray]:
    """The already-failed-neighbours rule per execution e: (L_e,) bool, whether at least ``online_vote_need`` of
    e's ``online_vote_k`` nearest others (by open-end cost ``T``, e excluded) had failed ``online_vote_lead_s``
    before each of e's samples."""
    M = len(lengths)
    ev = np.array([np.inf if (succ[m] or events[m] is None) else float(events[m]) for m in range(M)])
    votes = []
    k = min(s.online_vote_k, M - 1)
    for e in range(M):
        Te = np.where(np.isnan(T[e, :, : lengths[e]]), np.inf, T[e, :, : lengths[e]]).astype(np.float64)
        Te[e] = np.inf
        near = np.argpartition(Te, k - 1, axis=0)[:k]  # (k, L_e)
        t_e = np.asarray(times[e])[:: s.decimate][: lengths[e]] - float(np.asarray(times[e])[0])
        due = np.where(np.isfinite(ev), ev - s.online_vote_lead_s, np.inf)[near]
        votes.append((due <= t_e[None, :]).sum(axis=0) >= s.online_vote_need)
    return votes


def _nearest_successes(T: np.ndarray, succ: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (query, sample), the nearest and second-nearest successful reference other than the query itself,
    without sorting the whole axis: (a1 (M, L) the nearest's index, b1 (M, L) its cost, b2 (M, L) the second's,
    float64). Overwrites ``T`` (M, M, L) (the caller's tensor is scratch)."""
    M = len(T)
    T[:, ~succ, :] = np.inf
    T[np.arange(M), np.arange(M), :] = np.inf
    a1 = np.argmin(np.where(np.isnan(T), np.inf, T), axis=1)  # (M, L)
    b1 = np.take_along_axis(T, a1[:, None, :], axis=1)[:, 0, :].astype(np.float64)
    np.put_along_axis(T, a1[:, None, :], np.inf, axis=1)
    b2 = np.min(T, axis=1).astype(np.float64)
    return a1, b1, b2


@dataclass
class _Offline:
    """The leave-one-out classification: predictions, flagged-unknown mask, the errors with the normaliser fitted
    on all, and the pruned classify's timings (ms, CPU ms) and agreement with brute force per execution."""

    pred: np.ndarray
    unknown: np.ndarray
    loo_global_errors: int
    ms: list[float]
    cpu_ms: list[float]
    match: list[bool]
    brute_s: float


@dataclass
class _Online:
    """The online flag per execution: failures detected within ``detect_within_s`` of their event (and the delays
    of those flagged, s), successes flagged, flag times (s), and the local rules each fold chose."""

    detect_within_s: float
    det: list[bool] = field(default_factory=list)
    delays: list[float] = field(default_factory=list)
    fa: list[bool] = field(default_factory=list)
    flag_times: list[float | None] = field(default_factory=list)
    chosen: list = field(default_factory=list)


def run_monitor_bench(
    data: dict,
    *,
    source: Literal["sim", "baxter"],
    settings: MonitorSettings,
    out_dir: str | Path,
    seed: int = 0,
    skill: int | None = None,
    detect_within_s: float = 1.0,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Run the benchmark on ``data`` (:func:`load_sim_set` / :func:`load_baxter_set`) and write
    ``out_dir/monitor_bench.json``, ``confusion.png`` and ``flagged_example.png``. Returns the JSON dict."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prog = on_progress or (lambda *a: None)
    y = np.asarray(data["labels"], dtype=object)
    M = len(y)
    if M < 3:
        from .errors import EmptyLibraryError

        raise EmptyLibraryError(f"the benchmark needs at least 3 executions, got {M}")
    fail = y != settings.success_label
    settings = _with_novelty_scales(settings, data["q"], fail)
    # the monitor on all executions (for timing, exclude the query's own row)
    mon = Monitor.fit(data["q"], y, settings=settings, ids=list(range(M)))
    off = _offline(mon, data, y, fail, settings, prog)
    called_fail = off.pred != settings.success_label
    base_pred_fail, base_acc, baseline_s = _baseline_1nn(data["q"], fail)
    prog("baseline", 1, 1)
    onl = _online(mon, data, fail, settings, detect_within_s, prog)
    res = _summary(source, skill, seed, settings, fail, called_fail, off, (base_pred_fail, base_acc, baseline_s), onl)
    _plots(out, y, fail, called_fail, data, mon, off.pred, onl.flag_times, settings)
    write_json(out / "monitor_bench.json", res)
    return res


def _with_novelty_scales(settings: MonitorSettings, q: Sequence[np.ndarray], fail: np.ndarray) -> MonitorSettings:
    """``settings`` with every sample-novelty candidate that has no scale given one fitted on the set's successes
    (when the sample-novelty rule is on)."""
    if "sample-novelty" not in settings.online_rules:
        return settings
    # The novelty features' scale, fitted once on every success of the set (label-aware only in that it uses the
    # successes; a held-out execution moves it by about 1 / n), so that each fold's rule -- the product's, on the
    # executions other than the held-out one -- slices one set of distances.
    reps = [represent(x, settings) for x, ok in zip(q, ~fail) if ok]
    grid = tuple(
        f if f.scale is not None else f.with_scale(novelty_scale(f, reps)) for f in settings.online_novelty_grid
    )
    return replace(settings, online_novelty_grid=grid)


def _offline(mon: Monitor, data: dict, y: np.ndarray, fail: np.ndarray, s: MonitorSettings, prog) -> _Offline:
    """Brute-force DTW over every pair, the leave-one-out classification (each fold's normaliser fitted on its
    training executions only) and the pruned search timed and checked against brute force (on the monitor fitted
    on all, whose normaliser is one fixed map)."""
    M = len(y)
    t0 = time.perf_counter()
    D = distance_matrix(mon.classifier.index_.series, window=s.window)
    brute_s = time.perf_counter() - t0
    prog("brute-force DTW", 1, 1)
    pred_global, unknown_global = _loo_predictions(D, y, s)
    if s.normalisation in ("none", "zscore-series"):
        pred, unknown = pred_global, unknown_global
    else:
        pred, unknown = _loo_predictions_refit(mon.refs, y, s, prog)
    loo_global_errors = int(np.sum((pred_global != s.success_label) != fail))
    ms, cpu_ms, match = [], [], []
    for e in range(M):
        t1, c1 = time.perf_counter(), time.thread_time()
        v = mon.classify(data["q"][e], exclude=e)
        ms.append((time.perf_counter() - t1) * 1e3)
        cpu_ms.append((time.thread_time() - c1) * 1e3)
        row = D[e].copy()
        row[e] = np.inf
        order = np.lexsort((np.arange(M), row))[: s.n_neighbors]
        got = [m.id for m in v.nearest]
        match.append(
            got == order.tolist() and np.allclose([m.distance for m in v.nearest], row[order], rtol=1e-9, atol=1e-9)
        )
        prog("classify (pruned)", e + 1, M)
    return _Offline(pred, unknown, loo_global_errors, ms, cpu_ms, match, brute_s)


def _baseline_1nn(q: Sequence[np.ndarray], fail: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The seed's baseline: 1-NN, raw series, window 20, z-normalised over the set. Returns (called failed (M,)
    bool, accuracy, seconds for its distance matrix and vote)."""
    raw = [np.asarray(x, dtype=np.float64) for x in q]
    nz = Normaliser.fit(raw, "zscore-global")
    t2 = time.perf_counter()
    Db = distance_matrix([nz(x) for x in raw], window=20)
    np.fill_diagonal(Db, np.inf)
    base_pred_fail = fail[np.argmin(Db, axis=1)]
    base_acc = float(np.mean(base_pred_fail == fail))
    return base_pred_fail, base_acc, time.perf_counter() - t2


def _online(mon: Monitor, data: dict, fail: np.ndarray, s: MonitorSettings, detect_within_s: float, prog) -> _Online:
    """Each execution streamed against the others (:func:`_online_loo`, with the open-end costs of every prefix
    against every other execution when a cost rule is on), and what its first flag means: a failure detected no
    later than ``detect_within_s`` after its event, or a false alarm on a success."""
    Xn = mon.classifier.index_.series
    M = len(fail)
    lengths = np.array([len(x) for x in Xn])
    L = int(lengths.max())
    T = None
    if {"unlike-success", "failed-neighbours"} & set(s.online_rules):
        if s.normalisation not in ("none", "zscore-series"):
            # The cost rules would need every fold's own normaliser (M^3 open-end costs); not written.
            raise SeriesError("the benchmark's online cost rules need a normalisation that is not fitted on the set")
        T = np.full((M, M, L), np.nan, dtype=np.float32)  # 4 bytes: 526 x 526 x 100 is ~110 MB
        for q in range(M):
            T[q, :, : lengths[q]] = open_end_costs(Xn[q], Xn, window=s.window)
            prog("online costs", q + 1, M)
    onl = _Online(detect_within_s)
    flags = _online_loo(T, ~fail, lengths, s, data["t"], data["events"], mon.refs, onl.chosen)
    del T
    for e in range(M):
        t_dec = np.asarray(data["t"][e])[:: s.decimate]
        ft = None if flags[e] is None else float(t_dec[flags[e]])
        onl.flag_times.append(ft)
        if fail[e]:
            ev = data["events"][e]
            if ev is None:
                onl.det.append(ft is not None)
            else:
                onl.det.append(ft is not None and ft - float(ev) <= detect_within_s)
                if ft is not None:
                    onl.delays.append(ft - float(ev))
        else:
            onl.fa.append(ft is not None)
    return onl


def _summary(
    source: str,
    skill: int | None,
    seed: int,
    settings: MonitorSettings,
    fail: np.ndarray,
    called_fail: np.ndarray,
    off: _Offline,
    baseline: tuple[np.ndarray, float, float],
    onl: _Online,
) -> dict:
    """The ``monitor_bench.json`` document (see the module for its keys)."""
    base_pred_fail, base_acc, baseline_s = baseline
    correct = called_fail == fail
    n_called_ok = int((~called_fail).sum())
    n_called_fail = int(called_fail.sum())
    ms, cpu_ms, chosen, delays = off.ms, off.cpu_ms, onl.chosen, onl.delays
    factors = [c[2] for c in chosen if c[2] is not None]
    return {
        "source": source,
        "skill": skill,
        "n": len(fail),
        "loo_accuracy": float(correct.mean()),
        "called_success_but_failed": float((fail & ~called_fail).sum() / n_called_ok) if n_called_ok else 0.0,
        "called_failure_but_succeeded": float((~fail & called_fail).sum() / n_called_fail) if n_called_fail else 0.0,
        "classify_ms": {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95))},
        "matches_brute_force": bool(all(off.match)),
        # CPU time of the same calls: the wall time above includes waiting for a core on a shared machine.
        "classify_cpu_ms": {"median": float(np.median(cpu_ms)), "p95": float(np.percentile(cpu_ms, 95))},
        "baseline_1nn_accuracy": base_acc,
        "online": {
            "detected_rate": float(np.mean(onl.det)) if onl.det else None,
            "median_delay_s": float(np.median(delays)) if delays else None,
            "false_alarm_rate": float(np.mean(onl.fa)) if onl.fa else None,
        },
        # Beyond the required keys: counts, so the fractions can be read back.
        "n_success": int((~fail).sum()),
        "n_failure": int(fail.sum()),
        "loo_errors": int((~correct).sum()),
        # The same leave-one-out with the normalisation fitted on all executions (held-out one included).
        "loo_errors_normaliser_fitted_on_all": off.loo_global_errors,
        "loo_flagged_unknown": int(off.unknown.sum()),
        "baseline_1nn_errors": int((base_pred_fail != fail).sum()),
        "online_detected": int(np.sum(onl.det)),
        "online_false_alarms": int(np.sum(onl.fa)),
        "detect_within_s": onl.detect_within_s,
        # Failures with an event flagged no later than each delay after it (how far a miss of "at or before" is).
        "online_detected_within_s": {f"{w:g}": int(sum(d <= w for d in delays)) for w in DELAYS_REPORTED_S},
        "matches_brute_force_fraction": float(np.mean(off.match)),
        "brute_force_all_pairs_s": off.brute_s,
        "baseline_all_pairs_s": baseline_s,
        "seed": seed,
        "settings": asdict(settings),
        # Per held-out execution, what the leave-one-out on the others chose: how often each.
        "online_rules_chosen": _counts([c[0] for c in chosen]),
        "online_breakaway_chosen": _counts([c[1] for c in chosen if c[1] is not None]),
        "online_breakaway_factor": {"median": float(np.median(factors))} if factors else {},
        "online_novelty_chosen": _counts([c[3] for c in chosen if c[3] is not None]),
    }


def _counts(items: list) -> dict:
    return {k: int(v) for k, v in zip(*np.unique(items, return_counts=True))} if items else {}


def _against_plain(rows: Sequence[tuple[float, float, float]]) -> dict[str, Any]:
    """How the tuned choices stood against the plain setting over the folds (:func:`monitoring.tuning.tune`):
    the folds that kept it, and the medians of its inner accuracy, of the chosen candidate's advantage and of the
    bar (standard errors)."""
    if not rows:
        return {}
    a = np.asarray(rows, dtype=float)

    def med(c: int) -> float | None:
        x = a[:, c][~np.isnan(a[:, c])]
        return float(np.median(x)) if len(x) else None

    return {
        "folds": len(rows),
        "kept_plain": int(np.sum(a[:, 1] == 0.0)),
        "plain_inner_accuracy_median": med(0),
        "advantage_z_median": med(1),
        "required_z_median": med(2),
    }


def _plots(out: Path, y, fail, called_fail, data, mon: Monitor, pred, flag_times, s: MonitorSettings) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cm = np.array(
        [
            [np.sum(~fail & ~called_fail), np.sum(~fail & called_fail)],
            [np.sum(fail & ~called_fail), np.sum(fail & called_fail)],
        ]
    )
    fig, ax = plt.subplots(figsize=(4, 3.6))
    ax.imshow(cm, cmap="Blues")
    for (i, j), v in np.ndenumerate(cm):
        ax.text(j, i, str(v), ha="center", va="center", fontsize=14)
    ax.set_xticks([0, 1], ["called success", "called failure"])
    ax.set_yticks([0, 1], ["success", "failure"])
    ax.set_title("leave-one-out confusion")
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=110)
    plt.close(fig)

    # One flagged execution (the first failure called failure) against its nearest library match.
    cand = [e for e in range(len(y)) if fail[e] and called_fail[e]] or list(range(len(y)))
    e = cand[0]
    v = mon.classify(data["q"][e], exclude=e)
    m = int(v.nearest[0].id)
    C = min(4, np.asarray(data["q"][e]).shape[1])
    fig, axes = plt.subplots(C, 1, figsize=(7, 1.8 * C), sharex=True)
    axes = np.atleast_1d(axes)
    names = list(data.get("channels") or [f"ch{c}" for c in range(C)])
    for c in range(C):
        axes[c].plot(data["t"][e], np.asarray(data["q"][e])[:, c], label=f"#{e} ({y[e]}, flagged)")
        axes[c].plot(data["t"][m], np.asarray(data["q"][m])[:, c], "--", label=f"nearest #{m} ({y[m]})")
        if data["events"][e] is not None:
            axes[c].axvline(float(data["events"][e]), color="r", lw=0.8, label="event")
        if flag_times[e] is not None:
            axes[c].axvline(flag_times[e], color="k", lw=0.8, ls=":", label="online flag")
        axes[c].set_ylabel(names[c][:18], fontsize=7)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(out / "flagged_example.png", dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------- split benchmark
#: The settings of the grown library's monitor (task representation, 50 Hz): the config's defaults
#: (``monitoring.monitor``): decimated to 5 Hz, the classifier tuned on the library it is given (k, window,
#: normalisation, channels).
TASK_SETTINGS = MonitorSettings(decimate=10, window=2, normalisation="zscore-global", n_neighbors=1, tune=True)


def load_task_set(library, robot: str, task: str) -> dict:
    """A grown library's ``task`` executions as the benchmark takes them: :func:`load_sim_set`'s keys plus
    ``groups`` (placement per execution), ``outcomes`` and ``joint`` (the recorded joint positions, the seed's
    representation, for its baseline)."""
    recs = library.records(robot, task, representation="task")
    d = _set_of(recs)
    joint_names = [n for n in (recs[0].raw_channel_names or ()) if not n.startswith("effort_")][:7] if recs else []
    d["joint"] = [r.raw_channels(joint_names) for r in recs]
    d["groups"] = [r.placement for r in recs]
    d["outcomes"] = [r.outcome for r in recs]
    d["spans"] = [r.meta.get("segment_times_s") if isinstance(r.meta, dict) else None for r in recs]
    return d


def _set_of(recs) -> dict:
    from .monitor import event_time

    return {
        "t": [r.t for r in recs],
        "q": [r.q for r in recs],
        "labels": [r.label for r in recs],
        "events": [event_time(r) for r in recs],
        "ids": [r.id for r in recs],
        "channels": recs[0].channel_names if recs else (),
    }


def _folds(data: dict, split: str) -> list[np.ndarray]:
    """The held-out sets: one per placement (``placement``) or one per execution (``loo``)."""
    M = len(data["labels"])
    if split == "loo":
        return [np.array([e]) for e in range(M)]
    g = np.asarray(data.get("groups") or [None] * M, dtype=object)
    if any(v is None for v in g):
        raise SeriesError("--split placement needs executions that name their placement (a grown library)")
    return [np.where(g == v)[0] for v in sorted(set(g.tolist()))]


def _baseline_split(series: Sequence[np.ndarray], fail: np.ndarray, folds, window: int | None = 20) -> tuple:
    """Plain 1-NN (z-normalised over the set, ``window`` samples) with each fold's executions classified against
    the others. Returns (called failed (M,) bool, accuracy)."""
    raw = [np.asarray(x, dtype=np.float64) for x in series]
    nz = Normaliser.fit(raw, "zscore-global")
    D = distance_matrix([nz(x) for x in raw], window=window, parallel=True)
    for f in folds:
        D[np.ix_(f, f)] = np.inf
    called = fail[np.argmin(D, axis=1)]
    return called, float(np.mean(called == fail))


@dataclass
class _SplitRun:
    """What the held-out folds of :func:`run_split_bench` found, per execution (M,) and per classification."""

    called: np.ndarray
    unknown: np.ndarray
    flag_t: list
    ms: list = field(default_factory=list)
    cpu_ms: list = field(default_factory=list)
    match: list = field(default_factory=list)
    choices: list = field(default_factory=list)
    inner: list = field(default_factory=list)
    against_plain: list = field(default_factory=list)  # (plain inner accuracy, advantage z, required z) per fold
    phase_choices: list = field(default_factory=list)
    phase_bounds: list = field(default_factory=list)  # the phase rule's own false-alarm bound per fold
    records: list = field(default_factory=list)  # one monitor_executions.jsonl row per held-out execution


def run_split_bench(
    data: dict,
    *,
    split: Literal["placement", "loo"],
    settings: MonitorSettings,
    out_dir: str | Path,
    seed: int = 0,
    source: str = "sim",
    detect_within_s: float = 0.5,
    baseline_window: int | None = 20,
    online: bool = True,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Each held-out fold (a placement, or one execution) classified and streamed by the monitor fitted -- and,
    with ``settings.tune``, tuned -- on every other fold (:meth:`Monitor.fit`, the product's path), against the
    plain 1-NN baselines on joint positions and on the task channels; writes ``monitor_bench.json`` (keys in
    docs/monitoring.md) and the pictures. ``data``: :func:`load_task_set` (or any set with ``groups``)."""
    from .tuning import MatrixCache, default_grid

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prog = on_progress or (lambda *a: None)
    y = np.asarray(data["labels"], dtype=object)
    M = len(y)
    fail = y != settings.success_label
    folds = _folds(data, split)
    full = [represent(x, settings, select=False) for x in data["q"]]
    grid = settings.tuning_grid or default_grid(data.get("channels"), full[0].shape[1])
    cache = MatrixCache(full)
    run = _SplitRun(np.zeros(M, dtype=bool), np.zeros(M, dtype=bool), [None] * M)
    for fi, test in enumerate(folds):
        _held_out_fold(data, y, test, settings, grid, cache, full, run, online)
        prog(f"held-out {split}", fi + 1, len(folds))
    base_joint = None
    if data.get("joint") is not None:
        base_joint = _baseline_split(data["joint"], fail, folds, baseline_window)
    base_task = _baseline_split(data["q"], fail, folds, baseline_window)
    prog("baselines", 1, 1)
    res = _split_summary(data, split, source, seed, settings, fail, run, base_joint, base_task, detect_within_s, online)
    res["online_phase_reach"] = _phase_reach(data, settings, fail) if split == "placement" and online else None
    prog("phase-term reach", 1, 1)
    _split_plots(out, data, fail, run.called, run.flag_t)
    write_json(out / "monitor_bench.json", res)
    write_jsonl(out / "monitor_executions.jsonl", sorted(run.records, key=lambda r: r["index"]))
    return res


def _held_out_fold(data, y, test, settings, grid, cache, full, run: _SplitRun, online: bool) -> None:
    """Fit (and tune) the monitor on every execution outside ``test`` and classify and stream each of ``test``
    with it, into ``run``."""
    M = len(y)
    groups = data.get("groups")
    train = np.setdiff1d(np.arange(M), test)
    g_train = None if groups is None else [groups[i] for i in train]
    tuning = None
    if settings.tune:
        from .tuning import tune

        tuning = tune([full[i] for i in train], y[train], grid=grid, groups=g_train, cache=cache, rows=train)
        run.choices.append(tuning.chosen.label())
        run.inner.append(tuning.inner_accuracy)
        run.against_plain.append((tuning.reference_accuracy, tuning.advantage_z, tuning.required_z))
    mon = Monitor.fit(
        [data["q"][i] for i in train],
        y[train],
        settings=settings,
        ids=[int(i) for i in train],
        channel_names=data.get("channels"),
        event_times=[data["events"][i] for i in train],
        times=[data["t"][i] for i in train],
        groups=g_train,
        tuning=tuning,
        spans=None if data.get("spans") is None else [data["spans"][i] for i in train],
    )
    if mon.phase_rule is not None:
        run.phase_choices.append(mon.phase_rule.label)
        if mon.phase_rule.false_alarm_bound is not None:
            run.phase_bounds.append(mon.phase_rule.false_alarm_bound)
    spans = data.get("spans") or [None] * M
    for e in test:
        t1, c1 = time.perf_counter(), time.thread_time()
        v = mon.classify(data["q"][e], times=data["t"][e], spans=spans[e])
        run.ms.append((time.perf_counter() - t1) * 1e3)
        run.cpu_ms.append((time.thread_time() - c1) * 1e3)
        run.called[e] = v.status != "ok"
        run.unknown[e] = v.status == "unknown"
        run.match.append(_matches_brute(mon, data["q"][e], v))
        if online:
            run.flag_t[e] = _stream_flag(mon, data["t"][e], data["q"][e], spans[e])
        run.records.append(_execution_record(data, y, e, v, run.flag_t[e]))


def _execution_record(data: dict, y: np.ndarray, e: int, v, flag_s: float | None) -> dict:
    """One held-out execution's row of ``monitor_executions.jsonl``: who it is (index in the library's load
    order, library id, placement, label, failure kind and physical event), the offline verdict with its nearest
    library executions (each by library ``id`` and load-order ``index``), and the online flag's time (seconds
    from its start, None: never flagged)."""
    groups, outcomes, events, ids = data.get("groups"), data.get("outcomes"), data.get("events"), data.get("ids")
    ev = None if events is None else events[e]
    verdict = v.to_dict()
    for m in verdict["nearest"]:  # the fold's monitor names its rows by load-order index (``ids=train``)
        m["index"] = int(m["id"])
        m["id"] = m["index"] if ids is None else ids[m["index"]]
    return {
        "index": int(e),
        "id": None if ids is None else ids[e],
        "placement": None if groups is None else groups[e],
        "label": str(y[e]),
        "outcome": None if outcomes is None else outcomes[e],
        "event_s": None if ev is None else float(ev),
        "verdict": verdict,
        "online_flag_s": flag_s,
    }


def _matches_brute(mon: Monitor, q: np.ndarray, v) -> bool:
    """Whether the pruned search's neighbours equal brute-force DTW over the monitor's library."""
    from .dtw import knn_brute

    x = mon.classifier.normaliser_(represent(q, mon.settings))
    b = knn_brute(x, mon.classifier.index_.series, mon.settings.n_neighbors, window=mon.settings.window)
    got = [m.id for m in v.nearest]
    want = [mon.ids[i] for i in b.index]
    return got == want and np.allclose([m.distance for m in v.nearest], b.distance, rtol=1e-9, atol=1e-9)


def _stream_flag(mon: Monitor, t: np.ndarray, q: np.ndarray, spans=None, chunk: int = 5) -> float | None:
    """Stream one execution through the monitor's online rules, ``chunk`` samples at a time (as the simulation's
    step monitor feeds it), with its plan's phase ``spans`` when known (the phase-envelope rule); the time of
    the first flag (seconds from the start) or None."""
    s = mon.stream(spans)
    t = np.asarray(t, dtype=np.float64)
    for i in range(0, len(t), chunk):
        v = s.update(t[i : i + chunk], q[i : i + chunk])
        if v.flagged:
            return float(v.flagged_at_s - t[0])
    return None


def _phase_reach(data: dict, settings: MonitorSettings, fail: np.ndarray) -> dict | None:
    """What the phase rule's candidate terms can reach at all (:func:`monitoring.phase.phase_term_reach`, every
    execution judged against the successes of the other placements, no false-alarm budget): the failures and
    the share of each kind that one candidate or more flags within ``online_phase_within_s`` of the event.
    None when the phase rule does not apply (off, no phases, not the task channels, successes in fewer than two
    placements)."""
    from .phase import default_phase_grid, phase_term_reach

    grid = default_phase_grid(data.get("channels"))
    spans = data.get("spans")
    if not settings.online_phase or not grid or spans is None or any(s is None for s in spans):
        return None
    if len({g for g, f in zip(data["groups"], fail) if not f}) < 2:
        return None  # as for the rule itself (Monitor.fit): no placement's successes to judge another's against
    outcomes = data.get("outcomes") or [("failure" if f else "success") for f in fail]
    reach = phase_term_reach(
        data["q"],
        data["t"],
        spans,
        ~fail,
        data["groups"],
        data["events"],
        grid=grid,
        within_s=settings.online_phase_within_s,
        windows=settings.online_phase_windows,
    )
    kinds = sorted({o for o, f in zip(outcomes, fail) if f})
    return {
        "detected": int(reach.sum()),
        "failures": int(fail.sum()),
        "detected_rate": float(reach.sum() / max(1, int(fail.sum()))),
        "within_s": settings.online_phase_within_s,
        "by_failure_kind": {k: float(np.mean([reach[e] for e in range(len(fail)) if outcomes[e] == k])) for k in kinds},
    }


def _by_failure_kind(outcomes, fail, called, det, flag_t, events, online: bool) -> dict:
    """Per failure kind: its count and share, the offline detection rate, the online rate within the budget and
    the online median delay from the physical event."""
    M = len(fail)
    out = {}
    for k in sorted({o for o, f in zip(outcomes, fail) if f}):
        idx = [e for e in range(M) if outcomes[e] == k]
        delays = [flag_t[e] - float(events[e]) for e in idx if flag_t[e] is not None and events[e] is not None]
        out[k] = {
            "count": len(idx),
            "share": len(idx) / M,
            "detected_rate": float(np.mean(called[idx])),
            "online_detected_rate": float(sum(det[e] for e in idx) / len(idx)) if online else None,
            "online_median_delay_s": float(np.median(delays)) if online and delays else None,
        }
    return out


def _split_summary(
    data, split, source, seed, settings, fail, run: _SplitRun, base_joint, base_task, within, online
) -> dict:
    """The ``monitor_bench.json`` document of a split run."""
    M = len(fail)
    called, flag_t = run.called, run.flag_t
    correct = called == fail
    outcomes = data.get("outcomes") or [("failure" if f else "success") for f in fail]
    events = data["events"]
    known = [e for e in range(M) if fail[e] and flag_t[e] is not None and events[e] is not None]
    delays = [flag_t[e] - float(events[e]) for e in known]
    det = [e in known and flag_t[e] - float(events[e]) <= within for e in range(M)]
    fa = [(not fail[e]) and flag_t[e] is not None for e in range(M)]
    n_called_ok, n_called_fail, n_fail = int((~called).sum()), int(called.sum()), int(fail.sum())

    def base(b, i):
        return None if b is None else (b[1] if i else int((b[0] != fail).sum()))

    return {
        "source": source,
        "skill": None,
        "n": M,
        "split": split,
        "accuracy": float(correct.mean()),
        "loo_accuracy": float(correct.mean()),
        "missed_failure_rate": float((fail & ~called).sum() / n_fail) if n_fail else 0.0,
        "called_success_but_failed": float((fail & ~called).sum() / n_called_ok) if n_called_ok else 0.0,
        "called_failure_but_succeeded": float((~fail & called).sum() / n_called_fail) if n_called_fail else 0.0,
        "classify_ms": {"median": float(np.median(run.ms)), "p95": float(np.percentile(run.ms, 95))},
        "matches_brute_force": bool(all(run.match)),
        "classify_cpu_ms": {"median": float(np.median(run.cpu_ms)), "p95": float(np.percentile(run.cpu_ms, 95))},
        "baseline_1nn_accuracy": {"joint": base(base_joint, 1), "task": base(base_task, 1)},
        "online": {
            "detected_rate": float(np.sum(det) / n_fail) if online and n_fail else None,
            "median_delay_s": float(np.median(delays)) if delays else None,
            "false_alarm_rate": float(np.sum(fa) / max(1, int((~fail).sum()))) if online else None,
        },
        "n_success": int((~fail).sum()),
        "n_failure": n_fail,
        "outcomes": {k: int(v) for k, v in zip(*np.unique(outcomes, return_counts=True))},
        "success_share": float((~fail).mean()),
        "by_failure_kind": _by_failure_kind(outcomes, fail, called, det, flag_t, events, online),
        "loo_errors": int((~correct).sum()),
        "loo_flagged_unknown": int(run.unknown.sum()),
        "baseline_1nn_errors": {"joint": base(base_joint, 0), "task": base(base_task, 0)},
        "online_detected": int(np.sum(det)),
        "online_false_alarms": int(np.sum(fa)),
        "detect_within_s": within,
        "online_detected_within_s": {f"{w:g}": int(sum(d <= w for d in delays)) for w in DELAYS_REPORTED_S},
        "matches_brute_force_fraction": float(np.mean(run.match)),
        "n_placements": len({g for g in (data.get("groups") or []) if g is not None}) or None,
        "tuned_choice": _counts(run.choices),
        "tuned_inner_accuracy": {"median": float(np.median(run.inner))} if run.inner else {},
        "tuned_against_plain": _against_plain(run.against_plain),
        "online_phase_chosen": _counts(run.phase_choices),
        "online_false_alarm_bound": (
            {"median": float(np.median(run.phase_bounds)), "max": float(np.max(run.phase_bounds))}
            if run.phase_bounds
            else None
        ),
        "seed": seed,
        "settings": asdict(settings),
    }


def _split_plots(out: Path, data: dict, fail: np.ndarray, called: np.ndarray, flag_t) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cm = np.array([[np.sum(~fail & ~called), np.sum(~fail & called)], [np.sum(fail & ~called), np.sum(fail & called)]])
    fig, ax = plt.subplots(figsize=(4, 3.6))
    ax.imshow(cm, cmap="Blues")
    for (i, j), v in np.ndenumerate(cm):
        ax.text(j, i, str(v), ha="center", va="center", fontsize=14)
    ax.set_xticks([0, 1], ["called success", "called failure"])
    ax.set_yticks([0, 1], ["success", "failure"])
    ax.set_title("held-out confusion")
    fig.tight_layout()
    fig.savefig(out / "confusion.png", dpi=110)
    plt.close(fig)
    cand = [e for e in range(len(fail)) if fail[e] and flag_t[e] is not None] or list(range(len(fail)))
    e = cand[0]
    names = list(data.get("channels") or [])
    x = np.asarray(data["q"][e])
    show = [
        c
        for c in (names.index(n) for n in ("gripper_width_m", "force_x_n", "track_x_m", "turn_progress") if n in names)
    ] or list(range(min(4, x.shape[1])))
    fig, axes = plt.subplots(len(show), 1, figsize=(7, 1.8 * len(show)), sharex=True)
    axes = np.atleast_1d(axes)
    t = np.asarray(data["t"][e]) - data["t"][e][0]
    for a, c in zip(axes, show):
        a.plot(t, x[:, c], label=f"#{e} ({(data.get('outcomes') or data['labels'])[e]})")
        if data["events"][e] is not None:
            a.axvline(float(data["events"][e]), color="r", lw=0.8, label="physical event")
        if flag_t[e] is not None:
            a.axvline(flag_t[e], color="k", lw=0.8, ls=":", label="online flag")
        a.set_ylabel(names[c][:18] if c < len(names) else f"ch{c}", fontsize=7)
    axes[0].legend(fontsize=7, loc="best")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(out / "flagged_example.png", dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------- held-out real recordings
def load_uci_set(root: str | Path, lp: int) -> dict:
    """One UCI "Robot Execution Failures" task (LP1-LP5): 15 wrist force/torque samples per instance, the label
    ``success`` (classes normal / ok) or ``failure``, and the original class in ``classes``."""
    from datasets.recorded import load_uci_failures

    trs = load_uci_failures(root, lp)
    return {
        "t": [tr.t for tr in trs],
        "q": [tr.q for tr in trs],
        "labels": [tr.label for tr in trs],
        "classes": [tr.meta["class"] for tr in trs],
        "events": [None] * len(trs),
        "ids": [tr.meta["line"] for tr in trs],
        "channels": trs[0].joint_names if trs else (),
    }


def _nn_votes(D: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
    from .tuning import cv_predictions

    return cv_predictions(D, y, [k])[k]


def run_uci_bench(
    data: dict,
    *,
    lp: int,
    out_dir: str | Path,
    seed: int = 0,
    on_progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Nested leave-one-out on one held-out UCI task: each instance classified by the classifier tuned
    (:func:`monitoring.tuning.tune`, inner leave-one-out) on the other instances, against plain DTW 1-NN (raw
    values, unconstrained window) and the classifier's defaults (``DTWKNNClassifier()``), on the binary label and
    on the original classes. Nothing here chooses any setting of the product: these recordings only check it."""
    from .classifier import DTWKNNClassifier
    from .tuning import MatrixCache, default_grid, tune

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prog = on_progress or (lambda *a: None)
    X = [np.ascontiguousarray(x, dtype=np.float64) for x in data["q"]]
    M = len(X)
    res: dict[str, Any] = {"source": "uci", "skill": None, "lp": lp, "n": M, "split": "loo", "seed": seed}
    for target in ("binary", "classes"):
        y = np.asarray(data["labels"] if target == "binary" else data["classes"], dtype=object)
        grid = default_grid(data.get("channels"), X[0].shape[1])
        cache = MatrixCache(X)
        pred = np.empty(M, dtype=object)
        choices, against = [], []
        for e in range(M):
            train = np.setdiff1d(np.arange(M), [e])
            r = tune([X[i] for i in train], y[train], grid=grid, cache=cache, rows=train)
            c = r.chosen
            choices.append(c.label())
            against.append((r.reference_accuracy, r.advantage_z, r.required_z))
            sub = [X[i] if c.channels is None else np.ascontiguousarray(X[i][:, list(c.channels)]) for i in range(M)]
            nz = Normaliser.fit([sub[i] for i in train], c.normalisation)
            from .dtw import dtw_distance

            d = np.array([dtw_distance(nz(sub[e]), nz(sub[i]), window=c.window) for i in train])
            order = np.lexsort((np.arange(len(d)), d))[: c.n_neighbors]
            classes = np.unique(y[train])
            votes = np.zeros(len(classes))
            for j in order:
                votes[np.searchsorted(classes, y[train][j])] += 1
            pred[e] = classes[int(np.argmax(votes))]
            prog(f"nested leave-one-out ({target})", e + 1, M)
        Dplain = distance_matrix(X, window=None, parallel=True)
        plain = _nn_votes(Dplain, y, 1)
        default = np.empty(M, dtype=object)
        for e in range(M):
            train = np.setdiff1d(np.arange(M), [e])
            clf = DTWKNNClassifier().fit([X[i] for i in train], y[train])
            default[e] = clf.predict([X[e]])[0]
        res[target] = {
            "accuracy": float(np.mean(pred == y)),
            "plain_dtw_1nn_accuracy": float(np.mean(plain == y)),
            "defaults_accuracy": float(np.mean(default == y)),
            "never_worse_than_plain": bool(np.mean(pred == y) >= np.mean(plain == y)),
            "n_classes": int(len(np.unique(y))),
            "tuned_choice": _counts(choices),
            "tuned_against_plain": _against_plain(against),
        }
    write_json(out / "monitor_bench.json", res)
    return res
