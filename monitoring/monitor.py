"""The execution monitor: a library of labelled executions, a kNN + threshold classifier for whole executions
and an online (streaming) flag, behind one object.

``Monitor.fit(series, labels)`` (or :meth:`Monitor.from_library`) takes recorded series ``(N_i, C)`` (the
library's representation, :mod:`monitoring.representation`: joint positions in radians, the task channels, or
any recorded channels) at the recording rate; what is compared is each series decimated by
``settings.decimate`` with ``log1p`` applied to ``settings.log1p_channels`` (for force norms spanning orders of
magnitude), restricted to ``settings.channels``, then normalised as ``settings.normalisation``. With
``settings.tune`` the classifier's k, window, normalisation and channels are chosen on the library itself
(:mod:`monitoring.tuning`) before it is fitted.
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
from .phase import PhaseRule, default_phase_grid, select_phase_rule
from .tuning import TuningGrid, TuningResult, default_grid, grid_key, tune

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
    #: The channels compared (indices into the recorded channels, after log1p); None: all.
    channels: tuple[int, ...] | None = None
    #: Choose n_neighbors, window, normalisation and channels on the library (:func:`monitoring.tuning.tune`)
    #: from ``tuning_grid`` (None: :func:`monitoring.tuning.default_grid` for the library's channels).
    tune: bool = False
    tuning_grid: TuningGrid | None = None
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
    #: The phase-envelope rule (:mod:`monitoring.phase`): calibrated when the library's executions carry their
    #: phase spans and task channels; a stream given its plan's spans (:meth:`Monitor.stream`) then flags with it
    #: instead of the cost rules. Budget on new successes' false alarms; detection counted within ``within_s``.
    online_phase: bool = False
    online_phase_budget: float = 0.01
    online_phase_within_s: float = 0.5
    #: The windows of phases in which each phase term is judged, each its own candidate (``()``: all phases).
    online_phase_windows: tuple[tuple[str, ...], ...] = ((),)
    success_label: str = "success"
    outlier_label: str = "failure"

    @classmethod
    def from_config(cls, cfg: Any) -> MonitorSettings:
        """From a ``MonitorSettingsConfig`` section."""
        return cls(
            decimate=cfg.decimate,
            tune=cfg.tune,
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
            online_phase=cfg.online_phase,
            online_phase_budget=cfg.online_phase_budget,
            online_phase_within_s=cfg.online_phase_within_s,
            online_phase_windows=tuple(tuple(w) for w in cfg.online_phase_windows),
        )

    def log1p_compared(self) -> tuple[int, ...]:
        """``log1p_channels`` as indices into the compared channels (after the ``channels`` selection)."""
        if self.channels is None:
            return tuple(self.log1p_channels)
        return tuple(i for i, c in enumerate(self.channels) if c in set(self.log1p_channels))

    def with_choice(self, c) -> MonitorSettings:
        """These settings with a :class:`monitoring.tuning.Candidate`'s choice."""
        from dataclasses import replace

        return replace(
            self, n_neighbors=c.n_neighbors, window=c.window, normalisation=c.normalisation, channels=c.channels
        )

    def breakaway_grid(self) -> tuple[BreakawayFeatures, ...]:
        """The break-away candidates: the grid, or the single (``lag``, ``band``) one."""
        return self.online_breakaway_grid or (
            BreakawayFeatures((("repr", self.online_breakaway_lag),), self.online_breakaway_band),
        )


def _fit_key(digest: str, ids: Sequence[int], grid: TuningGrid, settings: MonitorSettings) -> str:
    """The fit cache key: the library version, the records used (corrupt or refused ones are left out) and what
    the choice depends on (the grid, the decimation and log1p channels)."""
    import hashlib

    extra = {"ids": list(ids), "decimate": settings.decimate, "log1p": list(settings.log1p_channels)}
    return hashlib.sha256((digest + grid_key(grid, extra)).encode()).hexdigest()


def event_time(rec) -> float | None:
    """When a library failure happened, seconds from its start: the recorded physical event, else the end of the
    turn segment (the valve did not turn far enough), else the end of the recording. None for successes."""
    if rec.label == "success":
        return None
    if rec.event_time_s is not None:
        return float(rec.event_time_s)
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
            log1p_channels=settings.log1p_compared(),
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
    keep, report = _choose_local(flags, allowed_false_alarms(settings.online_choice_budget, int(ok.sum())))
    kept = tuple(r for r in rules if r not in flags or r in keep)
    return LocalRules(
        kept, ba if "channel-breakaway" in keep else None, nov if "sample-novelty" in keep else None, tuple(report)
    )


def _choose_local(flags: dict[str, tuple[np.ndarray, np.ndarray]], allow: int) -> tuple[tuple[str, ...], list]:
    """The local rules to keep -- one or both -- from each rule's leave-one-out flags ``(success flagged (S,),
    failure detected (F,))`` and the false alarms allowed: most detections within the budget (ties: fewer false
    alarms, fewer rules, break-away first); and per option what it measured."""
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
    return best[1], report


def represent(q: np.ndarray, settings: MonitorSettings, *, select: bool = True) -> np.ndarray:
    """The compared representation of one recorded series ``(N, C)``: decimated, ``log1p`` where the settings
    take it and (``select``) restricted to ``settings.channels``: ``(ceil(N / decimate), C')``."""
    x = np.asarray(q, dtype=np.float64)[:: settings.decimate]
    if settings.log1p_channels:
        x = x.copy()
        idx = list(settings.log1p_channels)
        x[:, idx] = np.log1p(np.maximum(x[:, idx], 0.0))
    if select and settings.channels is not None:
        x = x[:, list(settings.channels)]
    return np.ascontiguousarray(x)


class Monitor:
    """Classify finished executions and stream running ones against a fitted library.

    Attributes: ``settings`` (with the tuned choice when it tuned), ``classifier`` (fitted
    :class:`DTWKNNClassifier` on the representation), ``refs`` (representations), ``labels``, ``ids``,
    ``channel_names`` (of the recorded series it takes), ``representation`` (``joint``, ``task`` or None),
    ``rate_hz`` (the library's recording rate, None when not known), ``tuning`` (the
    :class:`~monitoring.tuning.TuningResult`, None without tuning), ``online_calibration``, ``phase_rule`` (the
    calibrated :class:`~monitoring.phase.PhaseRule`, None when not calibrated), ``skipped`` (the library records
    :meth:`from_library` left out, empty otherwise).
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
        self.representation: str | None = None
        self.rate_hz: float | None = None
        self.tuning: TuningResult | None = None
        self.phase_rule: PhaseRule | None = None
        self.n_input_channels = refs[0].shape[1] if settings.channels is None else None

    @property
    def n_channels(self) -> int:
        """Channels of the recorded series it takes (before the ``channels`` selection)."""
        if self.n_input_channels is not None:
            return self.n_input_channels
        return len(self.channel_names) if self.channel_names else self.refs[0].shape[1]

    def check_query(
        self,
        *,
        representation: str | None = None,
        channel_names: Sequence[str] | None = None,
        rate_hz: float | None = None,
        rate_tolerance: float = 0.2,
    ) -> None:
        """Refuse (:class:`SeriesError` naming the difference) a query in another representation, with other
        channels, or recorded at another rate (more than ``rate_tolerance`` relative) than the library."""
        if representation is not None and self.representation is not None and representation != self.representation:
            raise SeriesError(
                f"the query is in the '{representation}' representation, the library's executions in "
                f"'{self.representation}'"
            )
        if channel_names is not None and self.channel_names is not None:
            got, have = tuple(channel_names), tuple(self.channel_names)
            if got != have:
                extra = [c for c in got if c not in have]
                missing = [c for c in have if c not in got]
                why = (f"missing {missing}" if missing else "") + (
                    f"{'; ' if missing else ''}not in the library {extra}" if extra else ""
                )
                raise SeriesError(
                    f"the query's channels {list(got)} differ from the library's {list(have)}"
                    + (f" ({why})" if why else " (other order)")
                )
        if rate_hz is not None and self.rate_hz is not None:
            if abs(rate_hz - self.rate_hz) > rate_tolerance * self.rate_hz:
                raise SeriesError(
                    f"the query is sampled at {rate_hz:.3g} Hz, the library's executions at {self.rate_hz:.3g} Hz"
                )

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
        groups: Sequence[Any] | None = None,
        tuning: TuningResult | None = None,
        spans: Sequence[dict | None] | None = None,
    ) -> Monitor:
        """Fit on raw series ``(N_i, C)`` with their labels and, for failures, when they failed (``event_times``,
        seconds from the start; used by the online rules; ``times`` (N_i,) the sample times, which place each
        event on its series for the break-away rule's choice of settings -- without them a failure counts as
        detected if flagged anywhere). ``groups`` (one per series, e.g. the valve placement) make the tuning and
        the outlier threshold leave-one-group-out. With ``settings.tune`` the classifier's settings are chosen
        first (:func:`monitoring.tuning.tune`), or taken from ``tuning`` (a cached choice). ``spans`` (one per
        series: phase name -> (start, end) s, the recording's ``segment_times_s``) with ``settings.online_phase``
        calibrate the phase-envelope rule when every series has them and the channels are the task ones. Raises
        :class:`EmptyLibraryError` for no series, no successful execution or a single class, :class:`SeriesError`
        for unusable series."""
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
        C = raw[0].shape[1]
        if settings.tune:
            if tuning is None:
                full = [represent(s, settings, select=False) for s in raw]
                grid = settings.tuning_grid or default_grid(channel_names, C)
                tuning = tune(full, labels, grid=grid, groups=groups)
            settings = settings.with_choice(tuning.chosen)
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
        clf.fit(refs, labels.astype(str), ids=ids, groups=groups)
        ev_idx = None
        if event_times is not None and times is not None:
            ev_idx = [
                None
                if labels[m] == settings.success_label
                else event_index(times[m], event_times[m], settings.decimate)
                for m in range(len(refs))
            ]
        cal = cls._calibrate_online(clf, refs, labels, settings, ev_idx)
        mon = cls(
            settings,
            clf,
            refs,
            labels,
            ids,
            tuple(channel_names) if channel_names else None,
            cal,
            None if event_times is None else list(event_times),
        )
        mon.n_input_channels = C
        mon.tuning = tuning if settings.tune else None
        mon.phase_rule = cls._calibrate_phase(raw, labels, settings, channel_names, times, spans, groups, event_times)
        return mon

    @staticmethod
    def _calibrate_phase(raw, labels, settings, channel_names, times, spans, groups, event_times) -> PhaseRule | None:
        """The phase-envelope rule on the raw series, or None when it does not apply (off, no spans or times,
        not the task channels, successes in fewer than two placements)."""
        if not settings.online_phase or spans is None or times is None or any(s is None for s in spans):
            return None
        grid = default_phase_grid(channel_names)
        if not grid:
            return None
        ok = labels == settings.success_label
        g = list(groups) if groups is not None else list(range(len(raw)))
        if len({g[m] for m in np.flatnonzero(ok)}) < 2:
            return None
        return select_phase_rule(
            raw,
            times,
            spans,
            ok,
            list(groups) if groups is not None else [None] * len(raw),
            list(event_times) if event_times is not None else [None] * len(raw),
            grid=grid,
            budget=settings.online_phase_budget,
            within_s=settings.online_phase_within_s,
            windows=settings.online_phase_windows,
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
        groups = getattr(clf, "groups_", None)
        for row, s in enumerate(succ):
            if stream_all is None:
                break
            stream_all.reset()
            x = refs_n[s]
            # leave itself out, and with groups (placements) every success of its own group: a new placement's
            # success is compared with other placements only
            out = np.array([row]) if groups is None else np.where(groups[succ] == groups[s])[0]
            if len(out) == len(succ):
                out = np.array([row])
            for i in range(len(x)):
                c = stream_all.push(x[i])
                c[out] = np.inf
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
    def from_library(
        cls,
        library,
        robot: str,
        task: str,
        *,
        representation: str = "joint",
        settings: MonitorSettings = MonitorSettings(),
    ) -> Monitor:
        """Fit on every usable ``robot``/``task`` execution of ``representation`` in a
        :class:`monitoring.library.Library`.

        A record that cannot be read back (corrupt) or whose samples the limits refuse
        (:mod:`monitoring.limits`: stored by other software or an older ugm) is left out and listed in the
        monitor's ``skipped`` (:class:`monitoring.library.SkippedRecord`), so one bad record never blocks the
        monitor. Records that all name a placement are grouped by it (leave-one-placement-out tuning and
        threshold). With ``settings.tune`` the choice is cached in the library per library version
        (:meth:`~monitoring.library.Library.digest`) and settings, so it is made once. Raises
        :class:`EmptyLibraryError` when nothing usable is left (naming the representations the library does
        hold)."""
        from .library import SkippedRecord
        from .limits import sample_limits
        from .representation import check_representation

        check_representation(representation)
        scan = library.scan(robot, task, arrays=True, representation=representation)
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
            others = {k: v for k, v in library.representations(robot, task).items() if k != representation}
            held = f"; it holds {', '.join(f'{v} in {k}' for k, v in sorted(others.items()))}" if others else ""
            raise EmptyLibraryError(
                f"{library.path}: no {robot}/{task} executions in the '{representation}' representation{why}{held}"
            )
        names = {r.channel_names for r in recs}
        if len(names) > 1:
            raise SeriesError(f"{library.path}: {robot}/{task} executions disagree on channel names: {sorted(names)}")
        rates = [r.rate_hz for r in recs if r.rate_hz is not None]
        groups = [r.placement for r in recs] if all(r.placement is not None for r in recs) else None
        tuning = None
        key = None
        if settings.tune:
            grid = settings.tuning_grid or default_grid(recs[0].channel_names, recs[0].q.shape[1])
            key = _fit_key(library.digest(robot, task, representation), [r.id for r in recs], grid, settings)
            cached = library.get_fit(robot, task, representation, key)
            if cached is not None:
                try:
                    tuning = TuningResult.from_dict(cached)
                except (KeyError, TypeError, ValueError):  # a cache entry of another shape: tune again
                    tuning = None
        mon = cls.fit(
            [r.q for r in recs],
            [r.label for r in recs],
            settings=settings,
            ids=[r.id for r in recs],
            channel_names=recs[0].channel_names,
            event_times=[event_time(r) for r in recs],
            times=[r.t for r in recs],
            groups=groups,
            tuning=tuning,
            spans=[r.meta.get("segment_times_s") if isinstance(r.meta, dict) else None for r in recs],
        )
        if settings.tune and tuning is None and mon.tuning is not None:
            library.put_fit(robot, task, representation, key, mon.tuning.to_dict())
        mon.skipped = tuple(skipped)
        mon.representation = representation
        mon.rate_hz = float(np.median(rates)) if rates else None
        return mon

    # ------------------------------------------------------------------ use
    def classify(
        self,
        q: np.ndarray,
        *,
        exclude: int | None = None,
        times: np.ndarray | None = None,
        spans: dict | None = None,
    ) -> MonitorVerdict:
        """Verdict on one finished execution, raw ``(N, C)`` as recorded. ``exclude`` leaves out one library row
        (leave-one-out evaluation). With its sample ``times`` (N,) s and its plan's phase ``spans`` and a
        calibrated phase rule, an execution the kNN calls a success is called failed when the phase-envelope
        rule hits anywhere on it (a physical channel left every success's band at that point of the plan)."""
        q = check_series(q, n_channels=self.n_channels, what="execution")
        x = represent(q, self.settings)
        xn = self.classifier.normaliser_(x)
        r = self.classifier.index_.knn(xn, self.settings.n_neighbors, exclude=exclude)
        if len(r.index) == 0:
            raise EmptyLibraryError("no library execution to compare against")
        v = self.classifier.verdict_from_neighbours(r.distance, r.index)
        if v.status == "ok" and self.phase_rule is not None and times is not None and spans is not None:
            t = np.asarray(times, dtype=np.float64).reshape(-1)
            if len(t) != len(q):
                raise SeriesError(f"execution: {len(t)} sample times for {len(q)} samples")
            if self.phase_rule.first_hit(q, t - t[0], spans) is not None:
                from dataclasses import replace

                v = replace(v, status="failed", label=self.settings.outlier_label)
        return v

    def stream(self, spans: dict | None = None) -> OnlineMonitor:
        """A fresh online monitor for one running execution (feed raw samples at the recording rate, times from
        its start). With the execution's phase ``spans`` (its plan's, ``TaskFrame.spans``: phase name ->
        (start, end) s) and a calibrated phase rule, the phase-envelope rule flags instead of the cost rules
        (unlike-success, failed-neighbours); the local rules stay."""
        from dataclasses import replace

        s = self.settings
        cal, phase = self.online_calibration, None
        if spans is not None and self.phase_rule is not None:
            phase = self.phase_rule.stream(spans)
            cal = replace(cal, rules=tuple(r for r in cal.rules if r not in ("unlike-success", "failed-neighbours")))
        return OnlineMonitor(
            self.refs,
            self.labels,
            window=s.window,
            normaliser=self.classifier.normaliser_,
            calibration=cal,
            ids=self.ids,
            decimate=s.decimate,
            success_label=s.success_label,
            log1p_channels=s.log1p_channels,
            event_times=self.event_times,
            vote_lead_s=s.online_vote_lead_s,
            channels=s.channels,
            n_input_channels=self.n_channels,
            phase=phase,
        )
