//! One training session: its replay windows, key accumulators, smoothing state and schedule.
//!
//! Ticks. Tick T (a positive multiple of `h`) is evaluated as soon as the stream reaches step T:
//! before a transition with a later step is applied, or right after the first transition whose
//! step is T. So transitions with step ≤ T count at T (later ones wait in the ring), and the
//! result depends only on the stream, never on how it was cut into batches. A transition that
//! arrives with step exactly T after tick T was evaluated counts from tick T + h on.
//!
//! Q snapshots count at the tick that closes their period (step in (T−h, T]); a snapshot whose
//! step is at or before the last evaluated tick counts at the next tick. A snapshot carried by a
//! batch (taken at its last step) is registered before the batch is applied, so it counts at the
//! tick that step closes even when the batch itself evaluates that tick.
//!
//! CONTRACT (skeleton): public types and method signatures are fixed; fields and methods may be
//! added.

use std::collections::{BTreeMap, VecDeque};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::online::batch::{self, Position, Prepared, MAX_STEP};
use crate::online::config::{GapScale, KeyAggregate, Policy};
use crate::online::features::{encoder_for, VectorEncoder};
use crate::online::gap::{self, quantile};
use crate::online::schedule::{self, Params, ProxyReport, RawProxies, SmoothedProxies};
use crate::online::smoothing::Smoother;
use crate::online::tracking::{self, Tracker};
use crate::online::window::Windows;
use crate::online::{HistoryEntry, OnlineError, Result, Schedule, SessionConfig};

/// History entries kept when the store does not say otherwise.
pub const DEFAULT_HISTORY_LEN: usize = 4096;
/// Distinct future periods that may hold pending snapshots.
const MAX_PENDING_PERIODS: usize = 4096;
/// Bytes the labels hold: their text plus two `String`s and a B-tree slot per label.
pub fn labels_bytes(labels: &BTreeMap<String, String>) -> u64 {
    labels
        .iter()
        .map(|(k, v)| (k.len() + v.len()) as u64 + 2 * 24 + 16)
        .sum()
}

/// Approximate bytes of one history entry (a schedule object), for `memory_bytes`.
pub const HISTORY_ENTRY_BYTES: u64 = std::mem::size_of::<HistoryEntry>() as u64;

/// A columnar batch of transitions (SPEC §1.6), as the HTTP layer hands it over (it decodes
/// `crate::wire::ingest::TransitionBatch` or the protobuf message and converts). Which columns
/// are required depends on the session's `features`: `tabular` needs `s`, `a`, `r`, `s_next`;
/// `vector` needs `r`, `phi_next` and either `key` or `state` (with `state`, `a` too: integer
/// actions, or action vectors when `action_dim` is configured). `t` is optional everywhere: when
/// omitted, transitions are numbered consecutively after the session's current step.
///
/// The serde derives are the journal's CBOR encoding (`online::journal`), not an HTTP body:
/// changing a field's name or attributes changes the format of existing data directories.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TransitionBatch {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s: Option<Vec<u64>>,
    /// Integer actions, or (vector sessions with continuous actions) action vectors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<ActionColumn>,
    /// Rewards: the one column every batch needs (the others depend on the features).
    #[serde(default)]
    pub r: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s_next: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phi_next: Option<Vec<Vec<f64>>>,
    /// The Q snapshot taken at the batch's last step (the combined request of a trainer loop):
    /// it counts at the tick that step closes, even when that tick is evaluated by this very
    /// batch. Its `t`, if sent, must be that step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub snapshot: Option<QSnapshot>,
}

/// The `a` column: integer ids or action vectors, or (from JSON) anything else, kept as JSON
/// values so that validation, which knows what the session takes, can name the element at
/// fault (`a[3]`). The JSON decoder that sorts elements into these forms is the wire's
/// (`crate::wire::ingest::Actions`).
///
/// Serde (the journal's CBOR): every form is written as its bare contents, so `Ids` and
/// `Vectors` are plain arrays, and read back in the order of the variants. Only accepted batches
/// are logged, and validation accepts only `Ids` and `Vectors`, which read back as themselves.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ActionColumn {
    Ids(Vec<u64>),
    Vectors(Vec<Vec<f64>>),
    /// Mixed or wrong element types.
    Values(Vec<serde_json::Value>),
    /// Not an array at all.
    NotArray(serde_json::Value),
}

impl ActionColumn {
    /// The elements as JSON values (the slow path of refused or unusual columns).
    pub fn to_values(&self) -> Option<Vec<serde_json::Value>> {
        match self {
            ActionColumn::Ids(ids) => Some(ids.iter().map(|&id| id.into()).collect()),
            ActionColumn::Vectors(rows) => {
                Some(rows.iter().map(|row| row.clone().into()).collect())
            }
            ActionColumn::Values(values) => Some(values.clone()),
            ActionColumn::NotArray(_) => None,
        }
    }
}

impl From<serde_json::Value> for ActionColumn {
    /// The column as the untagged serde form reads a value (ids, vectors, other values, not an
    /// array); every JSON value is one of them.
    fn from(value: serde_json::Value) -> Self {
        ActionColumn::deserialize(value).expect("every JSON value is an action column")
    }
}

/// A Q-value snapshot (SPEC §1.3, §1.6): a B×A matrix `q` for discrete actions, or per state the
/// values of a few candidate actions (`candidates`, ragged allowed). Exactly one is given. Its
/// serde derives are the journal's, as [`TransitionBatch`]'s.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QSnapshot {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidates: Option<Vec<Vec<f64>>>,
    /// Optional per-state weights (e.g. visit counts, ≥ 0, one per row): the quantile gap is
    /// then the weighted quantile, and states of weight 0 are left out of every aggregate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<Vec<f64>>,
}

/// What an accepted batch did.
#[derive(Clone, Debug, Serialize, PartialEq, ToSchema)]
pub struct IngestOutcome {
    /// Transitions applied (the whole batch).
    pub accepted: usize,
    /// The session's step after the batch.
    pub step: u64,
    /// Ticks evaluated while applying this batch.
    pub ticks: u64,
    /// Of those ticks, how many changed the schedule, and how many were held by hysteresis.
    pub updates: u64,
    pub holds: u64,
    pub schedule: Schedule,
    /// What the batch's snapshot measured, when it carried one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub snapshot: Option<SnapshotReading>,
    /// Wall time of each tick evaluated, for the `tick_duration_seconds` histogram.
    #[serde(skip)]
    pub tick_seconds: Vec<f64>,
    /// The journal record of this batch (0 when the sessions are not durable): the answer
    /// waits for it to be durable.
    #[serde(skip)]
    pub lsn: u64,
}

/// What an accepted Q snapshot did.
#[derive(Clone, Debug, Serialize, PartialEq, ToSchema)]
pub struct SnapshotOutcome {
    /// min over the snapshot's states (or the configured aggregate) of best − second best.
    pub gap: f64,
    /// The kink indicator for this snapshot alone.
    pub kink: bool,
    /// The tick at which this snapshot's gap counts.
    pub tick: u64,
    pub schedule: Schedule,
    /// The journal record of this snapshot (0 when the sessions are not durable).
    #[serde(skip)]
    pub lsn: u64,
}

/// The snapshot part of a combined request's answer.
#[derive(Clone, Copy, Debug, Serialize, PartialEq, ToSchema)]
pub struct SnapshotReading {
    pub gap: f64,
    pub kink: bool,
    /// The tick at which the gap counts (the tick the batch's last step closes).
    pub tick: u64,
}

/// One line of `GET /v1/sessions`.
#[derive(Clone, Debug, Serialize, PartialEq, ToSchema)]
pub struct SessionSummary {
    pub id: String,
    pub step: u64,
    pub regime: crate::online::Regime,
    pub version: u64,
    /// Unix milliseconds of the last accepted request.
    pub last_activity_ms: u64,
}

/// `GET /v1/sessions/{id}`: config, counters, window fill, proxies and schedule.
#[derive(Clone, Debug, Serialize, PartialEq, ToSchema)]
pub struct SessionDetail {
    pub id: String,
    pub labels: BTreeMap<String, String>,
    pub config: SessionConfig,
    pub created_ms: u64,
    pub last_activity_ms: u64,
    pub transitions_total: u64,
    pub snapshots_total: u64,
    pub ticks_total: u64,
    pub schedule_updates_total: u64,
    pub hysteresis_holds_total: u64,
    /// Transitions currently held in the 2·w1 window, and keys with accumulators.
    pub window_transitions: u64,
    pub window_keys: u64,
    pub memory_bytes: u64,
    pub schedule: Schedule,
}

/// The gap a period's snapshots measured (the smallest one, with its scale).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct GapState {
    pub gap: f64,
    pub scale: f64,
    /// The latest step among the snapshots of that period (for `gap_age`).
    pub step: u64,
}

/// The session state. Plain data: serde-serialisable so it can be snapshotted.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Session {
    pub id: String,
    pub labels: BTreeMap<String, String>,
    pub config: SessionConfig,
    pub created_ms: u64,
    pub last_activity_ms: u64,
    /// The session's step: the latest step applied (0 before any transition).
    step: u64,
    /// Transitions applied at `step`.
    at_step: u64,
    any_transition: bool,
    /// The latest evaluated tick (0 before the first).
    last_tick: u64,
    windows: Windows,
    encoder: Option<VectorEncoder>,
    /// (tick, ΔPL) at the ticks where ΔPL was defined, as far back as the curvature lag needs.
    pl_lag: VecDeque<(u64, f64)>,
    smoother: Smoother,
    /// The `tracking` policy's drift signal (updated at every tick under every policy).
    #[serde(default)]
    tracker: Tracker,
    gap: Option<GapState>,
    /// Snapshots waiting for the tick that closes their period, by that tick.
    pending_gaps: BTreeMap<u64, GapState>,
    raw: RawProxies,
    applied: Params,
    version: u64,
    schedule: Schedule,
    history: VecDeque<HistoryEntry>,
    history_len: usize,
    transitions_total: u64,
    snapshots_total: u64,
    ticks_total: u64,
    updates_total: u64,
    holds_total: u64,
}

/// A combined request's snapshot errors name their field under `snapshot.`.
fn in_snapshot(error: OnlineError) -> OnlineError {
    match error {
        OnlineError::InvalidInput { field, message } => OnlineError::InvalidInput {
            field: format!("snapshot.{field}"),
            message,
        },
        other => other,
    }
}

pub(crate) fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// Aggregate per-key values (SPEC §1.1 `key_aggregate`); `None` without keys.
fn aggregate(values: &mut [f64], weights: &[f64], how: KeyAggregate, q: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    Some(match how {
        KeyAggregate::Max => values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        KeyAggregate::Mean => {
            let total: f64 = weights.iter().sum();
            values.iter().zip(weights).map(|(v, w)| v * w).sum::<f64>() / total
        }
        KeyAggregate::Quantile => quantile(values, q),
    })
}

impl Session {
    pub fn new(id: String, labels: BTreeMap<String, String>, config: SessionConfig) -> Self {
        let encoder = encoder_for(&config.features, config.seed);
        let width = encoder.as_ref().map_or(0, |e| e.spec.phi_dim());
        let applied = match config.policy {
            Policy::Paper => schedule::compute_params(&config, &SmoothedProxies::default(), None),
            Policy::Tracking => tracking::base_params(&config),
        };
        let now = now_ms();
        let mut session = Session {
            id,
            labels,
            windows: Windows::new(
                encoder.is_none(),
                width,
                config.window_capacity(),
                config.block_steps,
            ),
            encoder,
            created_ms: now,
            last_activity_ms: now,
            step: 0,
            at_step: 0,
            any_transition: false,
            last_tick: 0,
            pl_lag: VecDeque::new(),
            smoother: Smoother::default(),
            tracker: Tracker::default(),
            gap: None,
            pending_gaps: BTreeMap::new(),
            raw: RawProxies::default(),
            applied,
            version: 0,
            // Replaced right below, once the session can build it.
            schedule: Schedule {
                version: 0,
                step: 0,
                next_tick: 0,
                eta: 0.0,
                nu: 0.0,
                lambda: 0.0,
                depth: 0,
                budget: 0,
                multipliers: schedule::Multipliers {
                    eta: 1.0,
                    nu: 1.0,
                    lambda: 1.0,
                },
                proxies: ProxyReport {
                    raw: RawProxies::default(),
                    smoothed: SmoothedProxies::default(),
                    drift: Default::default(),
                },
                geometric_load: 0.0,
                regime: schedule::Regime::Stationary,
                warming_up: true,
                gap_age: None,
            },
            history: VecDeque::new(),
            history_len: DEFAULT_HISTORY_LEN,
            transitions_total: 0,
            snapshots_total: 0,
            ticks_total: 0,
            updates_total: 0,
            holds_total: 0,
            config,
        };
        session.schedule = session.build_schedule(0);
        session
    }

    /// Bound the per-tick history ring (the server's `limits.history_len`).
    pub fn set_history_len(&mut self, len: usize) {
        self.history_len = len;
        while self.history.len() > len {
            self.history.pop_front();
        }
    }

    /// The session's current step.
    pub fn step(&self) -> u64 {
        self.step
    }

    /// The next tick to be evaluated.
    pub fn next_tick(&self) -> u64 {
        self.last_tick + self.config.h
    }

    fn position(&self) -> Position {
        Position {
            step: self.step,
            at_step: self.at_step,
            any_transition: self.any_transition,
            last_tick: self.last_tick,
        }
    }

    /// Validate the whole batch, then apply it, evaluating every tick it crosses.
    /// On error the session is exactly as it was.
    pub fn ingest(&mut self, mut batch: TransitionBatch) -> Result<IngestOutcome> {
        let snapshot = batch.snapshot.take();
        let prepared = batch::prepare(batch, &self.config, self.encoder.as_ref(), self.position())?;
        let Some(snapshot) = snapshot else {
            return Ok(self.apply(prepared));
        };
        // Validate the snapshot too before anything is applied; it is taken at the last step.
        let last = prepared.steps.last().copied().unwrap_or(self.step);
        let reading = gap::measure(&snapshot, &self.config).map_err(in_snapshot)?;
        if let Some(t) = snapshot.t.filter(|&t| t != last) {
            return Err(OnlineError::InvalidInput {
                field: "snapshot.t".into(),
                message: format!(
                    "a combined snapshot is taken at the batch's last step {last}, got t = {t} \
                     (omit t, or post it to /q-snapshots)"
                ),
            });
        }
        // The tick that closes the last step's period, unless it was evaluated already (a batch
        // whose steps all equal the evaluated tick): then the next one.
        let h = self.config.h;
        let tick = (last.div_ceil(h) * h).max(self.last_tick + h);
        self.check_pending_room(tick)?;
        self.record_gap(tick, reading, last);
        let mut outcome = self.apply(prepared);
        outcome.snapshot = Some(SnapshotReading {
            gap: reading.gap,
            kink: reading.gap <= self.kink_threshold(reading.scale),
            tick,
        });
        Ok(outcome)
    }

    /// Refuse a snapshot for a new future period past the cap (before anything is applied).
    fn check_pending_room(&self, tick: u64) -> Result<()> {
        if !self.pending_gaps.contains_key(&tick) && self.pending_gaps.len() >= MAX_PENDING_PERIODS
        {
            return Err(OnlineError::InvalidInput {
                field: "t".into(),
                message: format!(
                    "snapshots are pending for {MAX_PENDING_PERIODS} future periods already"
                ),
            });
        }
        Ok(())
    }

    /// Keep the smallest gap of the period that `tick` closes.
    fn record_gap(&mut self, tick: u64, reading: gap::GapReading, t: u64) {
        let entry = self.pending_gaps.entry(tick).or_insert(GapState {
            gap: reading.gap,
            scale: reading.scale,
            step: t,
        });
        if reading.gap < entry.gap {
            entry.gap = reading.gap;
            entry.scale = reading.scale;
        }
        entry.step = entry.step.max(t);
        self.snapshots_total += 1;
    }

    fn kink_threshold(&self, scale: f64) -> f64 {
        match self.config.gap_scale {
            GapScale::Absolute => self.config.gap_epsilon,
            GapScale::Relative => self.config.gap_epsilon * scale,
        }
    }

    fn apply(&mut self, p: Prepared) -> IngestOutcome {
        let (ticks0, updates0, holds0) = (self.ticks_total, self.updates_total, self.holds_total);
        let mut tick_seconds = Vec::new();
        let width = self.encoder.as_ref().map_or(0, |e| e.spec.phi_dim());
        if self.encoder.is_none() {
            // Tabular: the rows between two ticks in one run, appended together. Steps do not
            // decrease (validation), so a run is the rows before the next tick's step and, when
            // there is one, the first at that step; the ticks fall where the row-by-row loop
            // below evaluates them.
            let h = self.config.h;
            let mut i = 0;
            while i < p.len() {
                self.before_row(p.steps[i], &mut tick_seconds);
                let tick = self.last_tick + h;
                let mut j = i + p.steps[i..].partition_point(|&s| s < tick);
                let closes = j < p.len() && p.steps[j] == tick;
                if closes {
                    j += 1;
                }
                let steps = &p.steps[i..j];
                self.windows.push_tabular_rows(
                    steps,
                    &p.keys[i..j],
                    &p.rewards[i..j],
                    &p.nexts[i..j],
                );
                // The step and the transitions at it, as `after_row` leaves them row by row.
                let last = steps[steps.len() - 1];
                let at_last = (steps.len() - steps.partition_point(|&s| s < last)) as u64;
                if at_last == steps.len() as u64 && self.any_transition && self.step == last {
                    self.at_step += at_last;
                } else {
                    self.at_step = at_last;
                }
                self.any_transition = true;
                self.step = last;
                if closes {
                    self.timed_tick(tick, &mut tick_seconds);
                }
                i = j;
            }
        } else {
            for i in 0..p.len() {
                let s = p.steps[i];
                self.before_row(s, &mut tick_seconds);
                let phi = &p.phi[i * width..(i + 1) * width];
                self.windows.push_vector(s, p.keys[i], p.rewards[i], phi);
                self.after_row(s, &mut tick_seconds);
            }
        }
        self.transitions_total += p.len() as u64;
        self.last_activity_ms = now_ms();
        self.refresh_live_fields();
        IngestOutcome {
            accepted: p.len(),
            step: self.step,
            ticks: self.ticks_total - ticks0,
            updates: self.updates_total - updates0,
            holds: self.holds_total - holds0,
            schedule: self.schedule.clone(),
            snapshot: None,
            tick_seconds,
            lsn: 0,
        }
    }

    /// Before a transition of step `s` is appended: every tick strictly before `s` closes now.
    #[inline(always)]
    fn before_row(&mut self, s: u64, tick_seconds: &mut Vec<f64>) {
        let h = self.config.h;
        while self.last_tick + h < s {
            let t = self.last_tick + h;
            self.timed_tick(t, tick_seconds);
        }
    }

    /// After a transition of step `s` was appended: the session's step, and the tick `s` closes
    /// when it is one.
    #[inline(always)]
    fn after_row(&mut self, s: u64, tick_seconds: &mut Vec<f64>) {
        if self.any_transition && s == self.step {
            self.at_step += 1;
        } else {
            self.at_step = 1;
        }
        self.any_transition = true;
        self.step = s;
        if s == self.last_tick + self.config.h {
            self.timed_tick(s, tick_seconds);
        }
    }

    fn timed_tick(&mut self, t: u64, seconds: &mut Vec<f64>) {
        let start = Instant::now();
        self.tick(t);
        seconds.push(start.elapsed().as_secs_f64());
    }

    /// Raw proxies at tick `t` from the windows (SPEC §1.3): Δr∞, ΔP over the eligible keys of
    /// the seeded minibatch.
    fn drift_proxies(&mut self, t: u64) -> (Option<f64>, Option<f64>) {
        let c = &self.config;
        let n_recent = self.windows.recent_len();
        let positions: Option<Vec<u64>> = if c.minibatch == 0 {
            None
        } else if n_recent == 0 {
            Some(Vec::new())
        } else {
            // Seeded from (seed, tick): the sample does not depend on how batches were cut.
            let mut rng = ChaCha8Rng::seed_from_u64(c.seed);
            rng.set_stream(t);
            Some(
                (0..c.minibatch)
                    .map(|_| rng.random_range(0..n_recent))
                    .collect(),
            )
        };
        let keys = self
            .windows
            .eligible_keys(positions.as_deref(), c.min_samples, t);
        let debiased = c.drift_estimator == crate::online::config::DriftEstimator::Debiased;
        // Each key's moments once: both the proxies and the tracking signal read them.
        let stats: Vec<_> = keys.iter().map(|&k| self.windows.key_stats(k)).collect();
        let mut dr = Vec::with_capacity(keys.len());
        let mut dp = Vec::with_capacity(keys.len());
        let mut w = Vec::with_capacity(keys.len());
        for st in &stats {
            let d = st.drift(debiased);
            dr.push(d.dr);
            dp.push(d.dp);
            w.push(d.visits);
        }
        // The Bellman magnitude is solved only where it is read (its cost is per tick).
        let q_ratio = if self.config.policy == Policy::Tracking
            && self.config.magnitude == crate::online::config::Magnitude::Bellman
        {
            self.windows
                .model_view(crate::online::bellman::MAX_PAIRS)
                .and_then(|view| {
                    crate::online::bellman::q_ratio(
                        &view,
                        &keys,
                        &stats,
                        self.config.gamma,
                        self.config.seed,
                        t,
                    )
                })
        } else {
            None
        };
        self.tracker.update(&stats, q_ratio, &self.config, t);
        let c = &self.config;
        (
            aggregate(&mut dr, &w, c.key_aggregate, c.key_quantile),
            aggregate(&mut dp, &w, c.key_aggregate, c.key_quantile),
        )
    }

    /// Evaluate tick `t`: windows, proxies, smoothing, hysteresis, schedule, history.
    fn tick(&mut self, t: u64) {
        let c = self.config.clone();
        self.windows.advance(t, c.w1);
        let tick_index = t / c.h;
        if tick_index % (2 * c.w1).div_ceil(c.h).max(1) == 0 {
            self.windows.recompute_float_sums();
        }
        let (dr, dp) = self.drift_proxies(t);
        let pl = match (dr, dp) {
            (Some(dr), Some(dp)) => Some(dr + c.lipschitz_scale * dp).filter(|x| x.is_finite()),
            _ => None,
        };
        // ΔCurv against the latest tick ≤ t − w2 where ΔPL was defined.
        let curv = match (pl, t.checked_sub(c.w2)) {
            (Some(pl), Some(lag)) => {
                while self.pl_lag.len() >= 2 && self.pl_lag[1].0 <= lag {
                    self.pl_lag.pop_front();
                }
                match self.pl_lag.front() {
                    Some(&(tick, old)) if tick <= lag => Some((pl - old).abs()),
                    _ => None,
                }
            }
            _ => None,
        };
        if let Some(pl) = pl {
            self.pl_lag.push_back((t, pl));
        }
        // The gap of this period's snapshots, else the last known one.
        while let Some(entry) = self.pending_gaps.first_entry() {
            if *entry.key() > t {
                break;
            }
            let g = entry.remove();
            self.gap = Some(g);
        }
        let kink = match self.gap {
            None => 0.0,
            Some(g) => {
                let threshold = match c.gap_scale {
                    GapScale::Absolute => c.gap_epsilon,
                    GapScale::Relative => c.gap_epsilon * g.scale,
                };
                if g.gap <= threshold {
                    1.0
                } else {
                    0.0
                }
            }
        };
        self.raw = RawProxies {
            dr: if pl.is_some() { dr } else { None },
            dp: if pl.is_some() { dp } else { None },
            pl,
            curv,
            gap: self.gap.map(|g| g.gap),
            kink,
        };
        let x = self.smoother.update(pl, curv, kink, &c);
        let applied = match c.policy {
            Policy::Paper => {
                let applied = self.smoother.passes_hysteresis(&c);
                if applied {
                    self.applied = schedule::compute_params(&c, &x, self.gap.map(|g| g.gap));
                }
                applied
            }
            Policy::Tracking => {
                let target = if t < c.hold_steps {
                    tracking::base_params(&c)
                } else {
                    tracking::target_params(&c, &self.tracker.signal)
                };
                let applied = tracking::should_apply(&c, &self.applied, &target);
                if applied {
                    self.applied = target;
                }
                applied
            }
        };
        if applied {
            self.version += 1;
            self.updates_total += 1;
        } else {
            self.holds_total += 1;
        }
        self.ticks_total += 1;
        self.last_tick = t;
        let at_tick = self.build_schedule(t);
        if self.history_len > 0 {
            if self.history.len() == self.history_len {
                self.history.pop_front();
            }
            self.history.push_back(HistoryEntry {
                tick: t,
                applied,
                schedule: at_tick.clone(),
            });
        }
        self.schedule = at_tick;
    }

    /// The schedule object as it stands at `step`, from the applied hyperparameters and the
    /// latest tick's proxies.
    fn build_schedule(&self, step: u64) -> Schedule {
        let c = &self.config;
        let x = &self.smoother.current;
        let gap = self.gap.map(|g| g.gap);
        Schedule {
            version: self.version,
            step,
            next_tick: self.last_tick + c.h,
            eta: self.applied.eta,
            nu: self.applied.nu,
            lambda: self.applied.lambda,
            depth: self.applied.depth,
            budget: self.applied.budget,
            multipliers: schedule::multipliers(c, &self.applied),
            proxies: ProxyReport {
                raw: self.raw.clone(),
                smoothed: x.clone(),
                drift: self.tracker.signal.clone(),
            },
            geometric_load: schedule::geometric_load(c, x, gap),
            regime: schedule::regime(c, x),
            warming_up: match c.policy {
                Policy::Paper => self.smoother.norm_pl.count == 0 || self.smoother.warming_up(c),
                Policy::Tracking => self.tracker.defined == 0,
            },
            gap_age: self.gap.map(|g| step.saturating_sub(g.step)),
        }
    }

    /// Step-dependent fields of the live schedule.
    fn refresh_live_fields(&mut self) {
        self.schedule.step = self.step;
        self.schedule.next_tick = self.next_tick();
        self.schedule.gap_age = self.gap.map(|g| self.step.saturating_sub(g.step));
    }

    /// Record a Q snapshot (its gap counts at the tick that closes its period).
    pub fn q_snapshot(&mut self, snapshot: QSnapshot) -> Result<SnapshotOutcome> {
        let reading = gap::measure(&snapshot, &self.config)?;
        let t = snapshot.t.unwrap_or(self.step);
        if t < self.step {
            return Err(OnlineError::StepConflict {
                field: "t".into(),
                message: format!("step {t} is below the session's step {}", self.step),
            });
        }
        if t >= MAX_STEP {
            return Err(OnlineError::InvalidInput {
                field: "t".into(),
                message: format!("step must be below 2^62, got {t}"),
            });
        }
        let h = self.config.h;
        let tick = (t.div_ceil(h) * h).max(self.last_tick + h);
        self.check_pending_room(tick)?;
        self.record_gap(tick, reading, t);
        self.last_activity_ms = now_ms();
        Ok(SnapshotOutcome {
            gap: reading.gap,
            kink: reading.gap <= self.kink_threshold(reading.scale),
            tick,
            schedule: self.schedule.clone(),
            lsn: 0,
        })
    }

    pub fn schedule(&self) -> &Schedule {
        &self.schedule
    }

    /// The bounded per-tick history, oldest first.
    pub fn history(&self) -> Vec<HistoryEntry> {
        self.history.iter().cloned().collect()
    }

    pub fn summary(&self) -> SessionSummary {
        SessionSummary {
            id: self.id.clone(),
            step: self.step,
            regime: self.schedule.regime,
            version: self.version,
            last_activity_ms: self.last_activity_ms,
        }
    }

    pub fn detail(&self) -> SessionDetail {
        SessionDetail {
            id: self.id.clone(),
            labels: self.labels.clone(),
            config: self.config.clone(),
            created_ms: self.created_ms,
            last_activity_ms: self.last_activity_ms,
            transitions_total: self.transitions_total,
            snapshots_total: self.snapshots_total,
            ticks_total: self.ticks_total,
            schedule_updates_total: self.updates_total,
            hysteresis_holds_total: self.holds_total,
            window_transitions: self.windows.window_len(),
            window_keys: self.windows.live_keys(),
            memory_bytes: self.memory_bytes(),
            schedule: self.schedule.clone(),
        }
    }

    /// Bytes of state currently held (windows, accumulators, history).
    pub fn memory_bytes(&self) -> u64 {
        std::mem::size_of::<Session>() as u64
            + self.windows.memory_bytes()
            + self.encoder.as_ref().map_or(0, |e| e.bytes())
            + 16 * self.pl_lag.capacity() as u64
            + 48 * self.pending_gaps.len() as u64
            + HISTORY_ENTRY_BYTES * self.history.capacity() as u64
            + self.tracker.heap_bytes()
            + labels_bytes(&self.labels)
    }

    /// Bytes of the windows and key accumulators alone (no history), for the memory target.
    pub fn window_memory_bytes(&self) -> u64 {
        self.windows.memory_bytes()
    }
}
