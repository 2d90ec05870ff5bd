"""The execution monitor: a library of labelled executions, a kNN + threshold classifier for whole executions
and an online (streaming) flag, behind one object.

``Monitor.fit(series, labels)`` (or :meth:`Monitor.from_library`) takes raw recorded series ``(N_i, C)``
(joint positions in radians at the recording rate, or any channels); the *representation* compared is each
series decimated by ``settings.decimate`` with ``log1p`` applied to ``settings.log1p_channels`` (for force norms
spanning orders of magnitude), then normalised as ``settings.normalisation``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .classifier import DTWKNNClassifier, MonitorVerdict
from .dtw import Normalisation, check_series
from .errors import EmptyLibraryError, SeriesError
from .novelty import NoveltyCalibration, NoveltyFeatures, allowed_false_alarms, select_novelty
from .online import (
    BreakawayCalibration,
    BreakawayFeatures,
    OnlineCalibration,
    OnlineMonitor,
    StreamingDTW,
    calibrate_online,
    select_breakaway,
)

__all__ = ["MonitorSettings", "Monitor", "represent", "local_rules", "LocalRules", "event_index"]


@dataclass(frozen=True)
class MonitorSettings:
    """How executions are compared. ``window`` is in decimated samples; see :mod:`monitoring.online` for the
    online rule and :class:`monitoring.classifier.DTWKNNClassifier` for the offline one."""

    decimate: int = 10
    window: int | None = 3
    normalisation: Normalisation = "none"
    n_neighbors: int = 1
    log1p_channels: tuple[int, ...] = ()
    threshold_quantile: float = 0.99
    threshold_margin: float = 1.5
    online_quantile: float = 1.0
    online_margin: float = 1.2
    online_persist: int = 2
    online_vote_k: int = 3
    online_vote_need: int = 2
    #: The vote counts a neighbour failure whose event is at most this far in the future (0: already happened;
    #: inf: any failure neighbour votes, for anomalies visible before their labelled time).
    online_vote_lead_s: float = 0.0
    #: Active online rules (see :mod:`monitoring.online`).
    online_rules: tuple[str, ...] = ("unlike-success", "failed-neighbours")
    #: Channel break-away rule: change over ``lag`` decimated samples, envelope widened by ``band`` samples in
    #: time (the one candidate when ``online_breakaway_grid`` is empty), false-alarm budget of the leave-one-out
    #: that chooses the candidate and its factor, smallest limit (scale units).
    online_breakaway_lag: int = 2
    online_breakaway_band: int = 10
    online_breakaway_budget: float = 0.01
    online_breakaway_min_limit: float = 0.25
    #: Channel break-away: the library successes' critical factors are multiplied by this before the budget is
    #: applied (a held-out execution is none of them, and 17-111 successes show only the bulk of their spread).
    online_breakaway_margin: float = 2.0
    #: Candidates the break-away rule chooses from, by leave-one-out on the library (:func:`select_breakaway`).
    online_breakaway_grid: tuple[BreakawayFeatures, ...] = ()
    #: Sample-novelty rule (:mod:`monitoring.novelty`): candidates chosen from by leave-one-out on the library,
    #: the false-alarm budget that sets its limit, and the margin on that limit.
    online_novelty_grid: tuple[NoveltyFeatures, ...] = (NoveltyFeatures(),)
    online_novelty_budget: float = 0.02
    online_novelty_margin: float = 1.2
    #: The library successes' critical factors are multiplied by this before the novelty budget is applied (as
    #: the break-away margin; 1.5 cost skill 4 five detections, docs/monitoring.md).
    online_novelty_safety: float = 1.0
    #: With both local rules (channel-breakaway, sample-novelty) in ``online_rules``: the library keeps one of
    #: them or both, whichever detects most of its failures at or before their event in the leave-one-out while
    #: at most ``allowed_false_alarms(online_choice_budget, S)`` of its S successes are flagged
    #: (:func:`local_rules`). A library with fewer than ``1 / online_choice_budget`` successes cannot resolve that
    #: budget (one false alarm is already more), so it keeps the first local rule of ``online_rules`` alone.
    online_choose_rules: bool = False
    online_choice_budget: float = 0.02
    success_label: str = "success"
    outlier_label: str = "failure"

    @classmethod
    def from_config(cls, cfg: Any) -> MonitorSettings:
        """From a ``MonitorSettingsConfig`` section."""
        return cls(
            decimate=cfg.decimate,
            window=cfg.window_samples,
            normalisation=cfg.normalisation,
            n_neighbors=cfg.n_neighbors,
            threshold_quantile=cfg.threshold_quantile,
            threshold_margin=cfg.threshold_margin,
            online_quantile=cfg.online_quantile,
            online_margin=cfg.online_margin,
            online_persist=cfg.online_persist_samples,
            online_vote_k=cfg.online_vote_k,
            online_vote_need=cfg.online_vote_need,
            online_vote_lead_s=cfg.online_vote_lead_s,
            online_rules=tuple(cfg.online_rules),
            online_breakaway_lag=cfg.online_breakaway_lag,
            online_breakaway_band=cfg.online_breakaway_band,
            online_breakaway_budget=cfg.online_breakaway_budget,
            online_breakaway_min_limit=cfg.online_breakaway_min_limit,
            online_breakaway_margin=cfg.online_breakaway_margin,
            online_breakaway_grid=tuple(
                BreakawayFeatures(tuple((sp, int(lag)) for sp, lag in c.terms), int(c.band))
                for c in cfg.online_breakaway_grid
            ),
            online_novelty_grid=tuple(
                NoveltyFeatures(
                    None if c.channels is None else tuple(c.channels), tuple(c.lags), int(c.band), local=c.local
                )
                for c in cfg.online_novelty_grid
            )
            or (NoveltyFeatures(),),
            online_novelty_budget=cfg.online_novelty_budget,
            online_novelty_margin=cfg.online_novelty_margin,
            online_choose_rules=cfg.online_choose_rules,
            online_choice_budget=cfg.online_choice_budget,
        )

    def breakaway_grid(self) -> tuple[BreakawayFeatures, ...]:
        """The break-away candidates: the grid, or the single (``lag``, ``band``) one."""
        return self.online_breakaway_grid or (
            BreakawayFeatures((("repr", self.online_breakaway_lag),), self.online_breakaway_band),
        )


def event_time(rec) -> float | None:
    """When a library failure happened, seconds from its start: the slip time, else the end of the turn segment
    (the valve did not turn far enough), else the end of the recording. None for successes."""
    if rec.label == "success":
        return None
    if rec.slip_time_s is not None:
        return float(rec.slip_time_s)
    turn = rec.meta.get("segment_times_s", {}).get("turn")
    if turn:
        return float(turn[1])
    return float(rec.meta.get("anomaly_time_s", rec.t[-1] - rec.t[0]))


def event_index(t: np.ndarray | None, event_s: float | None, decimate: int) -> int | None:
    """The last decimated sample index at or before an event ``event_s`` seconds from the start of a series
    with sample times ``t`` (N,); None when the time or the event is unknown (-1 if the event precedes the
    first sample)."""
    if t is None or event_s is None:
        return None
    td = np.asarray(t, dtype=np.float64)[::decimate]
    return int(np.searchsorted(td - td[0], float(event_s), side="right")) - 1


@dataclass(frozen=True)
class LocalRules:
    """The local online rules a library keeps: ``rules`` (the settings' rules, less a local rule the choice
    dropped), their calibrations (None when inactive), and ``choice``: per option the choice measured (empty
    without a choice)."""

    rules: tuple[str, ...]
    breakaway: BreakawayCalibration | None
    novelty: NoveltyCalibration | None
    choice: tuple[dict, ...] = ()

    @property
    def label(self) -> str:
        return "+".join(r for r in self.rules if r in ("channel-breakaway", "sample-novelty")) or "none"


def local_rules(
    refs: Sequence[np.ndarray],
    labels: Sequence[Any],
    settings: MonitorSettings,
    *,
    event_idx: Sequence[int | None] | None = None,
    rows: Sequence[int] | None = None,
    novelty_cache: dict | None = None,
) -> LocalRules:
    """Calibrate the local online rules (channel break-away, sample novelty) that ``settings.online_rules`` names
    on the library executions ``rows`` of ``refs`` (all when None; un-normalised representations), and, with
    ``online_choose_rules``, keep the option -- one rule or both -- that the leave-one-out over the library
    says detects most failures at or before their event within the false-alarm budget (ties: fewer false alarms,
    then fewer rules, break-away first). ``novelty_cache`` keeps the novelty distances of the whole ``refs``
    between calls on subsets (a benchmark's folds); give the grid a fixed ``scale`` then, so that every subset
    scales as the whole does."""
    labels = np.asarray(list(labels), dtype=object)
    rows = np.arange(len(refs)) if rows is None else np.asarray(list(rows), dtype=int)
    ok = labels[rows] == settings.success_label
    ev = list(event_idx) if event_idx is not None else [None] * len(refs)
    rules = tuple(settings.online_rules)
    local = [r for r in rules if r in ("channel-breakaway", "sample-novelty")]
    choose = settings.online_choose_rules and len(local) == 2
    if choose and int(ok.sum()) * settings.online_choice_budget < 1.0 - 1e-9:
        # Too few successes to measure the choice's false alarms against its budget: the first local rule alone.
        rules = tuple(r for r in rules if r not in local[1:])
        choose = False
    ba = nov = None
    flags: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if "channel-breakaway" in rules:
        succ = [refs[m] for m, k in zip(rows, ok) if k]
        fail = [refs[m] for m, k in zip(rows, ok) if not k]
        fev = [ev[m] for m, k in zip(rows, ok) if not k]
        ba, sf, fd = select_breakaway(
            succ,
            fail,
            fev,
            grid=settings.breakaway_grid(),
            log1p_channels=settings.log1p_channels,
            budget=settings.online_breakaway_budget,
            min_limit=settings.online_breakaway_min_limit,
            margin=settings.online_breakaway_margin,
            with_flags=True,
        )
        flags["channel-breakaway"] = (sf, fd)
    if "sample-novelty" in rules:
        nov, sf, fd = select_novelty(
            refs,
            labels == settings.success_label,
            ev,
            grid=settings.online_novelty_grid,
            budget=settings.online_novelty_budget,
            margin=settings.online_novelty_margin,
            safety=settings.online_novelty_safety,
            rows=rows,
            cache=novelty_cache,
        )
        flags["sample-novelty"] = (sf, fd)
    if not choose:
        return LocalRules(rules, ba, nov)
    allow = allowed_false_alarms(settings.online_choice_budget, int(ok.sum()))
    options = [("channel-breakaway",), ("sample-novelty",), ("channel-breakaway", "sample-novelty")]
    best, report = None, []
    for oi, opt in enumerate(options):
        sf = np.any([flags[r][0] for r in opt], axis=0)
        fd = np.any([flags[r][1] for r in opt], axis=0)
        fa, det = int(sf.sum()), int(fd.sum())
        report.append(
            {
                "rules": "+".join(opt),
                "inner_detected": det,
                "inner_failures": len(fd),
                "inner_false_alarms": fa,
                "inner_successes": len(sf),
            }
        )
        key = (fa <= allow, det if fa <= allow else -fa, -fa, -len(opt), -oi)
        if best is None or key > best[0]:
            best = (key, opt)
    keep = best[1]
    kept = tuple(r for r in rules if r not in flags or r in keep)
    return LocalRules(
        kept, ba if "channel-breakaway" in keep else None, nov if "sample-novelty" in keep else None, tuple(report)
    )


def represent(q: np.ndarray, settings: MonitorSettings) -> np.ndarray:
    """The compared representation of one raw series ``(N, C)``: decimated ``(ceil(N / decimate), C)``."""
    x = np.asarray(q, dtype=np.float64)[:: settings.decimate]
    if settings.log1p_channels:
        x = x.copy()
        idx = list(settings.log1p_channels)
        x[:, idx] = np.log1p(np.maximum(x[:, idx], 0.0))
    return np.ascontiguousarray(x)


class Monitor:
    """Classify finished executions and stream running ones against a fitted library.

    Attributes: ``settings``, ``classifier`` (fitted :class:`DTWKNNClassifier` on the representation),
    ``refs`` (representations), ``labels``, ``ids``, ``channel_names``, ``online_calibration``, ``skipped``
    (the library records :meth:`from_library` left out, empty otherwise).
    """

    def __init__(
        self,
        settings: MonitorSettings,
        classifier: DTWKNNClassifier,
        refs: list[np.ndarray],
        labels: np.ndarray,
        ids: list[Any],
        channel_names: tuple[str, ...] | None,
        online_calibration: OnlineCalibration,
        event_times: list[float | None] | None = None,
    ):
        self.settings = settings
        self.classifier = classifier
        self.refs = refs
        self.labels = labels
        self.ids = ids
        self.channel_names = channel_names
        self.online_calibration = online_calibration
        self.event_times = event_times
        self.skipped: tuple = ()

    @property
    def n_channels(self) -> int:
        return self.refs[0].shape[1]

    def __len__(self) -> int:
        return len(self.refs)

    # ------------------------------------------------------------------ building
    @classmethod
    def fit(
        cls,
        series: Sequence[np.ndarray],
        labels: Sequence[Any],
        *,
        settings: MonitorSettings = MonitorSettings(),
        ids: Sequence[Any] | None = None,
        channel_names: Sequence[str] | None = None,
        event_times: Sequence[float | None] | None = None,
        times: Sequence[np.ndarray] | None = None,
    ) -> Monitor:
        """Fit on raw series ``(N_i, C)`` with their labels and, for failures, when they failed (``event_times``,
        seconds from the start; used by the online rules; ``times`` (N_i,) the sample times, which place each
        event on its series for the break-away rule's choice of settings -- without them a failure counts as
        detected if flagged anywhere). Raises :class:`EmptyLibraryError` for no series,
        no successful execution or a single class, :class:`SeriesError` for unusable series."""
        if len(series) == 0:
            raise EmptyLibraryError("the library is empty: record or grow executions first")
        labels = np.asarray(list(labels), dtype=object)
        if len(labels) != len(series):
            raise SeriesError(f"{len(labels)} labels for {len(series)} series")
        if not np.any(labels == settings.success_label):
            raise EmptyLibraryError(f"the library has no '{settings.success_label}' execution to compare against")
        if len(set(labels.tolist())) < 2:
            raise EmptyLibraryError(f"the library holds only '{labels[0]}' executions; need at least two labels")
        raw = [check_series(s, what=f"library execution {i}") for i, s in enumerate(series)]
        refs = [represent(s, settings) for s in raw]
        ids = list(range(len(refs))) if ids is None else list(ids)
        clf = DTWKNNClassifier(
            settings.n_neighbors,
            window=settings.window,
            length=None,
            normalisation=settings.normalisation,
            threshold="cv",
            threshold_quantile=settings.threshold_quantile,
            threshold_margin=settings.threshold_margin,
            outlier_label=settings.outlier_label,
            success_label=settings.success_label,
        )
        clf.fit(refs, labels.astype(str), ids=ids)
        ev_idx = None
        if event_times is not None and times is not None:
            ev_idx = [
                None
                if labels[m] == settings.success_label
                else event_index(times[m], event_times[m], settings.decimate)
                for m in range(len(refs))
            ]
        cal = cls._calibrate_online(clf, refs, labels, settings, ev_idx)
        return cls(
            settings,
            clf,
            refs,
            labels,
            ids,
            tuple(channel_names) if channel_names else None,
            cal,
            None if event_times is None else list(event_times),
        )

    @staticmethod
    def _calibrate_online(
        clf: DTWKNNClassifier,
        refs: list[np.ndarray],
        labels: np.ndarray,
        settings: MonitorSettings,
        event_idx: list[int | None] | None,
    ) -> OnlineCalibration:
        refs_n = clf.index_.series  # normalised representations
        succ = np.where(labels == settings.success_label)[0]
        L = max(len(r) for r in refs_n)
        dS = np.full((len(succ), L), np.nan)
        others = [refs_n[m] for m in succ]
        cost_rules = {"unlike-success", "failed-neighbours"} & set(settings.online_rules)
        stream_all = StreamingDTW(others, window=settings.window) if len(succ) > 1 and cost_rules else None
        for row, s in enumerate(succ):
            if stream_all is None:
                break
            stream_all.reset()
            x = refs_n[s]
            for i in range(len(x)):
                c = stream_all.push(x[i])
                c[row] = np.inf  # leave itself out
                dS[row, i] = c.min()
        loc = local_rules(refs, labels, settings, event_idx=event_idx)
        return calibrate_online(
            dS,
            quantile=settings.online_quantile,
            margin=settings.online_margin,
            persist=settings.online_persist,
            vote_k=settings.online_vote_k,
            vote_need=settings.online_vote_need,
            rules=loc.rules,
            breakaway=loc.breakaway,
            novelty=loc.novelty,
        )

    @classmethod
    def from_library(cls, library, robot: str, task: str, *, settings: MonitorSettings = MonitorSettings()) -> Monitor:
        """Fit on every usable execution of ``robot``/``task`` in a :class:`monitoring.library.Library`.

        A record that cannot be read back (corrupt) or whose samples the limits refuse
        (:mod:`monitoring.limits`: stored by other software or an older ugm) is left out and listed in the
        monitor's ``skipped`` (:class:`monitoring.library.SkippedRecord`), so one bad record never blocks the
        monitor. Raises :class:`EmptyLibraryError` when nothing usable is left."""
        from .library import SkippedRecord
        from .limits import sample_limits

        scan = library.scan(robot, task, arrays=True)
        skipped = list(scan.skipped)
        recs = []
        for r in scan.items:
            try:
                sample_limits(robot, r.channel_names).check(r.q, r.t, what=f"record {r.id}")
            except SeriesError as e:
                skipped.append(SkippedRecord(r.id, r.robot, r.task, str(e)))
                continue
            recs.append(r)
        skipped.sort(key=lambda k: k.id)
        if not recs:
            why = f" ({len(skipped)} unusable records skipped)" if skipped else ""
            raise EmptyLibraryError(f"{library.path}: no {robot}/{task} executions in the library{why}")
        names = {r.channel_names for r in recs}
        if len(names) > 1:
            raise SeriesError(f"{library.path}: {robot}/{task} executions disagree on channel names: {sorted(names)}")
        mon = cls.fit(
            [r.q for r in recs],
            [r.label for r in recs],
            settings=settings,
            ids=[r.id for r in recs],
            channel_names=recs[0].channel_names,
            event_times=[event_time(r) for r in recs],
            times=[r.t for r in recs],
        )
        mon.skipped = tuple(skipped)
        return mon

    # ------------------------------------------------------------------ use
    def classify(self, q: np.ndarray, *, exclude: int | None = None) -> MonitorVerdict:
        """Verdict on one finished execution, raw ``(N, C)`` as recorded. ``exclude`` leaves out one library row
        (leave-one-out evaluation)."""
        x = represent(check_series(q, n_channels=self.n_channels, what="execution"), self.settings)
        xn = self.classifier.normaliser_(x)
        r = self.classifier.index_.knn(xn, self.settings.n_neighbors, exclude=exclude)
        if len(r.index) == 0:
            raise EmptyLibraryError("no library execution to compare against")
        return self.classifier.verdict_from_neighbours(r.distance, r.index)

    def stream(self) -> OnlineMonitor:
        """A fresh online monitor for one running execution (feed raw samples at the recording rate)."""
        s = self.settings
        return OnlineMonitor(
            self.refs,
            self.labels,
            window=s.window,
            normaliser=self.classifier.normaliser_,
            calibration=self.online_calibration,
            ids=self.ids,
            decimate=s.decimate,
            success_label=s.success_label,
            log1p_channels=s.log1p_channels,
            event_times=self.event_times,
            vote_lead_s=s.online_vote_lead_s,
        )
