//! The `tracking` drift-response policy (docs/tracking.md): a unitless drift signal read
//! against its own sampling noise, a dead band that leaves the schedule exactly at base while
//! the signal is within that noise, and a step size taken from classical tracking theory inside
//! a fixed safe range around the trainer's base.
//!
//! Signal. For every eligible key k the windows give the change of its mean reward
//! d = r̄_R − r̄_O and the variance of that change s² = s²_R/n_R + s²_O/n_O. The ratio
//! q = d²/s² has no units: rewards scaled by c or shifted by b leave it unchanged. Under a
//! stationary stream q follows (approximately, by the CLT on the window means) an F(1, ν)
//! law with ν = n_R + n_O − 2, whose mean and variance are known, so
//!   z = Σ_k (q_k − E q) / √(Σ_k Var q)
//! is the excess of drift over noise in units of its own null standard deviation. The same is
//! done for the next-state features with ‖μ_R − μ_O‖² against tr Σ_R/n_R + tr Σ_O/n_O (there
//! the F(1, ν) variance over-states the null variance of a multi-dimensional φ, so that part is
//! conservative). The tick's z is the larger of the two.
//!
//! Magnitude. Per visit the key's mean moves by v = d/n̄ (n̄ visits per window separate the
//! windows' centres); its unbiased square is max(0, d² − s²)/n̄². Pooled over keys by visits
//! against the pooled per-sample variance σ² this is ρ = v²/σ², again unitless, and the gain of
//! a constant-gain tracker that balances lag against noise is g = (4ρ)^{1/3} (SPEC §1.5).
//!
//! Noise. Drift calls for a larger step, more noise for a smaller one: at a fixed drift the
//! tracking gain falls as σ^{-2/3}. Each key's pooled reward variance is remembered the first
//! time the key is eligible; the noise ratio k = Σ w·σ²_now / Σ w·σ²_ref (visit weights, keys
//! with a reference) is unitless and 1 on a stream whose noise did not change.
//!
//! Response. While the smoothed z̃ is below `drift_z_on` (and, once on, until it falls below
//! `drift_z_off`) and the smoothed k̃ is at most `noise_ratio_on`, every parameter is exactly
//! its base. Detected drift asks for η_d = max(η0, κ·g̃); more noise multiplies it by
//! m = (noise_ratio_on/k̃)^{1/3}; η = clip(η_d·m, η_min, η_max) with the bounds derived from the
//! base (η0/2 and `eta_range`·η0 by default). The budget B follows the drift's multiplier
//! η_d/η0; ν, λ and the depth D stay at base, so no two responses can compound (a larger step
//! with a heavier regulariser diverged when measured).

use std::collections::BTreeMap;

use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::online::bellman::QReading;
use crate::online::config::{Features, SessionConfig};
use crate::online::schedule::Params;
use crate::online::window::KeyStats;

/// Keys whose windows give fewer degrees of freedom have no finite F variance (ν > 4).
const MIN_DOF: f64 = 5.0;
/// One key's standardised drift is capped, so one deterministic key that moved cannot make the
/// statistic infinite (it still reads as overwhelming evidence).
const MAX_KEY_RATIO: f64 = 1e4;
/// A window variance this small against the key's own mean² counts as a deterministic reward.
const DETERMINISTIC: f64 = 1e-12;
/// Noise that appeared where the rewards were deterministic reads as this ratio (the floor of η
/// then decides the step).
const MAX_NOISE_RATIO: f64 = 1e6;
/// The smallest ρ reference of a vector session (a deterministic start reads ρ = 0).
const MIN_RATIO_REFERENCE: f64 = 1e-12;
/// Keys whose reference variance is remembered; later keys enter no noise ratio (memory bound).
pub const MAX_REFERENCE_KEYS: usize = 65_536;

/// What the tracking signal read at one tick (all unitless).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq, ToSchema)]
pub struct DriftSignal {
    /// Drift evidence at this tick in null standard deviations (max of the two parts); null
    /// without an eligible key.
    pub z: Option<f64>,
    pub z_reward: Option<f64>,
    pub z_transition: Option<f64>,
    /// ρ = (drift per visit)² / per-sample variance at this tick: ρ_Q for a tabular session
    /// whose model was solved (`q_ratio`), else the larger of the rewards' and the next states'.
    pub ratio: Option<f64>,
    /// Tabular sessions: ρ_Q, the drift of the action values per visit against the TD target's
    /// noise (module `bellman`); null for vector sessions, models above `bellman::MAX_PAIRS`
    /// pairs, or no eligible key.
    #[serde(default)]
    pub q_ratio: Option<f64>,
    /// Its upper end, the largest drift the windows cannot rule out (`bellman::QReading`), and
    /// that upper end's EMA: the noise response of a tabular session reads it.
    #[serde(default)]
    pub q_ratio_upper: Option<f64>,
    #[serde(default)]
    pub smoothed_q_ratio_upper: f64,
    /// The EMA of z and of ρ over the ticks where they were defined.
    pub smoothed_z: f64,
    pub smoothed_ratio: f64,
    /// Tracking gain (4ρ̃)^{1/3}, capped at 1.
    pub gain: f64,
    /// Whether the dead band has been left (the schedule then tracks the drift).
    pub detected: bool,
    /// Keys that entered the statistic.
    pub keys: u64,
    /// k = Σ w·σ²_now / Σ w·σ²_ref: the rewards' noise against the noise each key showed when it
    /// first became eligible (1: unchanged); null without an eligible key.
    pub noise_ratio: Option<f64>,
    /// Its EMA over the ticks where it was defined (1 before).
    pub smoothed_noise_ratio: f64,
    /// The step's multiplier for the added noise, (noise_ratio_on/k̃)^{1/3} above the band, else 1.
    pub noise_multiplier: f64,
    /// Vector sessions: ρ̃ at the first tick after `hold_steps`, against which the drift's step
    /// is scaled (a network's η is not a per-visit gain); null for tabular sessions.
    pub ratio_reference: Option<f64>,
}

impl Default for DriftSignal {
    /// Nothing measured yet: no drift, the noise as it was (ratio and multiplier 1).
    fn default() -> Self {
        DriftSignal {
            z: None,
            z_reward: None,
            z_transition: None,
            ratio: None,
            q_ratio: None,
            q_ratio_upper: None,
            smoothed_q_ratio_upper: 0.0,
            smoothed_z: 0.0,
            smoothed_ratio: 0.0,
            gain: 0.0,
            detected: false,
            keys: 0,
            noise_ratio: None,
            smoothed_noise_ratio: 1.0,
            noise_multiplier: 1.0,
            ratio_reference: None,
        }
    }
}

/// One part (reward or transitions) of the statistic, accumulated over keys.
#[derive(Default)]
struct Part {
    excess: f64,
    null_var: f64,
    keys: u64,
    /// Σ w·max(0, D − s²)/n̄² and Σ w·σ² for ρ.
    drift2: f64,
    noise: f64,
}

/// One key's squared change `d2` with its variance `s2`, the per-sample variance `sigma2`, and
/// `scale2`, the key's own squared level against which a variance counts as zero.
struct Change {
    d2: f64,
    s2: f64,
    sigma2: f64,
    scale2: f64,
}

/// The mean and variance of q under the null, F(1, ν) with ν = `dof` > 4: ν/(ν−2) and
/// 2ν²(ν−1)/((ν−2)²(ν−4)). Both parts of a key share them, so they are computed once a key.
#[derive(Clone, Copy)]
struct NullMoments {
    mean: f64,
    var: f64,
}

impl NullMoments {
    fn of(dof: f64) -> NullMoments {
        NullMoments {
            mean: dof / (dof - 2.0),
            var: 2.0 * dof * dof * (dof - 1.0) / ((dof - 2.0) * (dof - 2.0) * (dof - 4.0)),
        }
    }
}

impl Part {
    /// Add a key with the null moments of its degrees of freedom, `nbar` visits per window and
    /// weight `w`.
    fn add(&mut self, change: Change, null: NullMoments, nbar: f64, w: f64) {
        let Change {
            d2,
            s2,
            sigma2,
            scale2,
        } = change;
        let tiny = DETERMINISTIC * scale2.max(f64::MIN_POSITIVE);
        let q = if s2 > tiny {
            (d2 / s2).min(MAX_KEY_RATIO)
        } else if d2 > tiny {
            MAX_KEY_RATIO
        } else {
            // Deterministic and unchanged: no information either way.
            return;
        };
        self.excess += q - null.mean;
        self.null_var += null.var;
        self.keys += 1;
        self.drift2 += w * (d2 - s2).max(0.0) / (nbar * nbar);
        self.noise += w * sigma2;
    }

    fn z(&self) -> Option<f64> {
        (self.keys > 0).then(|| self.excess / self.null_var.sqrt())
    }

    fn ratio(&self) -> Option<f64> {
        if self.keys == 0 {
            None
        } else if self.noise > 0.0 {
            Some(self.drift2 / self.noise)
        } else if self.drift2 > 0.0 {
            Some(f64::INFINITY)
        } else {
            Some(0.0)
        }
    }
}

/// z and ρ of both parts at one tick, before smoothing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reading {
    pub z_reward: Option<f64>,
    pub z_transition: Option<f64>,
    pub ratio_reward: Option<f64>,
    pub ratio_transition: Option<f64>,
    pub keys: u64,
}

/// z and ρ at one tick from the eligible keys' moments (both parts; the caller smooths).
pub fn measure(keys: impl IntoIterator<Item = KeyStats>) -> Reading {
    let (mut reward, mut transition) = (Part::default(), Part::default());
    for st in keys {
        // Tabular: n_R + n_O − 2; vector sessions: the clusters' G_R + G_O − 2.
        let dof = st.dof_r + st.dof_o;
        if dof < MIN_DOF || st.dof_r < 1.0 || st.dof_o < 1.0 {
            continue;
        }
        let nbar = 0.5 * (st.n_r + st.n_o);
        let w = st.n_r + st.n_o;
        let d = st.mean_r - st.mean_o;
        let samples = st.n_r + st.n_o - 2.0;
        let pooled = ((st.n_r - 1.0) * st.var_r + (st.n_o - 1.0) * st.var_o) / samples;
        let level = st.mean_r.abs().max(st.mean_o.abs());
        let reward_change = Change {
            d2: d * d,
            s2: st.vm_r + st.vm_o,
            sigma2: pooled,
            scale2: level * level,
        };
        let null = NullMoments::of(dof);
        reward.add(reward_change, null, nbar, w);
        // φ rows are one-hot or sent features; 1 is their scale for the deterministic test.
        let transition_change = Change {
            d2: st.dp2,
            s2: st.vmp_r + st.vmp_o,
            sigma2: ((st.n_r - 1.0) * st.tr_r + (st.n_o - 1.0) * st.tr_o) / samples,
            scale2: 1.0,
        };
        transition.add(transition_change, null, nbar, w);
    }
    Reading {
        z_reward: reward.z(),
        z_transition: transition.z(),
        ratio_reward: reward.ratio(),
        ratio_transition: transition.ratio(),
        keys: reward.keys.max(transition.keys),
    }
}

/// The policy's state across ticks: plain data, like the rest of the session.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Tracker {
    pub signal: DriftSignal,
    /// Ticks at which z was defined.
    pub defined: u64,
    /// Ticks at which the noise ratio was defined.
    pub noise_defined: u64,
    /// Each key's pooled reward variance when it was first eligible. A hash map (a B-tree
    /// search per eligible key per tick was a visible part of the tick's cost), written in key
    /// order, so a session image is the same bytes as when this was a `BTreeMap`.
    #[serde(serialize_with = "in_key_order")]
    pub reference: FxHashMap<u64, f64>,
}

fn in_key_order<S: serde::Serializer>(
    map: &FxHashMap<u64, f64>,
    out: S,
) -> Result<S::Ok, S::Error> {
    let sorted: BTreeMap<u64, f64> = map.iter().map(|(&k, &v)| (k, v)).collect();
    sorted.serialize(out)
}

/// One EMA step; the first defined value starts the average.
fn ema(previous: f64, x: f64, first: bool, beta: f64) -> f64 {
    if first {
        x
    } else {
        beta * previous + (1.0 - beta) * x
    }
}

fn max_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, None) => a,
        (None, b) => b,
    }
}

impl Tracker {
    /// Update the signal with tick `step`'s keys (and, for a tabular session, ρ_Q from
    /// `bellman::q_ratio`) and return it.
    pub fn update(
        &mut self,
        keys: &[KeyStats],
        q: Option<QReading>,
        config: &SessionConfig,
        step: u64,
    ) -> &DriftSignal {
        let noise = self.noise_ratio(keys);
        let r = measure(keys.iter().copied());
        let beta = config.drift_beta;
        let s = &mut self.signal;
        s.keys = r.keys;
        s.z_reward = r.z_reward;
        s.z_transition = r.z_transition;
        s.z = max_opt(r.z_reward, r.z_transition);
        s.q_ratio = q.map(|q| q.ratio);
        s.q_ratio_upper = q.map(|q| q.upper);
        s.ratio = s.q_ratio.or(max_opt(r.ratio_reward, r.ratio_transition));
        if let Some(z) = s.z {
            // The first defined tick starts the EMA at its value rather than at 0, so that a
            // stream that drifts from the start is not held back by an arbitrary prior.
            s.smoothed_z = ema(s.smoothed_z, z, self.defined == 0, beta);
            self.defined += 1;
        }
        if let Some(rho) = s.ratio {
            // ρ = ∞ (a deterministic reward that moved) reads as the largest gain.
            let rho = rho.min(1e6);
            s.smoothed_ratio = ema(s.smoothed_ratio, rho, self.defined <= 1, beta);
        }
        if let Some(upper) = s.q_ratio_upper {
            let first = self.defined <= 1;
            s.smoothed_q_ratio_upper = ema(s.smoothed_q_ratio_upper, upper.min(1e6), first, beta);
        }
        s.gain = (4.0 * s.smoothed_ratio).cbrt().min(1.0);
        let vector = matches!(config.features, Features::Vector(_));
        if vector && s.ratio_reference.is_none() && self.defined > 0 && step >= config.hold_steps {
            s.ratio_reference = Some(s.smoothed_ratio.max(MIN_RATIO_REFERENCE));
        }
        s.detected = if s.detected {
            s.smoothed_z >= config.drift_z_off
        } else {
            s.smoothed_z >= config.drift_z_on
        };
        s.noise_ratio = noise;
        if let Some(k) = noise {
            s.smoothed_noise_ratio = ema(s.smoothed_noise_ratio, k, self.noise_defined == 0, beta);
            self.noise_defined += 1;
        } else if self.noise_defined == 0 {
            s.smoothed_noise_ratio = 1.0;
        }
        let on = config.noise_ratio_on;
        s.noise_multiplier = if s.smoothed_noise_ratio > on {
            (on / s.smoothed_noise_ratio).cbrt()
        } else {
            1.0
        };
        &self.signal
    }

    /// The rewards' noise against each key's reference (recorded here the first time a key is
    /// eligible): None without an eligible key, 1 when rewards were and are deterministic.
    fn noise_ratio(&mut self, keys: &[KeyStats]) -> Option<f64> {
        let (mut now, mut reference, mut level, mut counted) = (0.0, 0.0, 0.0, 0u64);
        for st in keys {
            let dof = st.n_r + st.n_o - 2.0;
            if st.dof_r + st.dof_o < MIN_DOF || st.dof_r < 1.0 || st.dof_o < 1.0 {
                continue;
            }
            let pooled = ((st.n_r - 1.0) * st.var_r + (st.n_o - 1.0) * st.var_o) / dof;
            let r = match self.reference.get(&st.key) {
                Some(&r) => r,
                None if self.reference.len() < MAX_REFERENCE_KEYS => {
                    self.reference.insert(st.key, pooled);
                    pooled
                }
                None => continue,
            };
            let w = st.n_r + st.n_o;
            let m = st.mean_r.abs().max(st.mean_o.abs());
            now += w * pooled;
            reference += w * r;
            level += w * m * m;
            counted += 1;
        }
        if counted == 0 {
            return None;
        }
        let tiny = DETERMINISTIC * level.max(f64::MIN_POSITIVE);
        Some(if reference > tiny {
            (now / reference).min(MAX_NOISE_RATIO)
        } else if now > tiny {
            MAX_NOISE_RATIO
        } else {
            1.0
        })
    }

    /// Bytes held beyond the struct itself: the reference map, 16 bytes and a control byte a
    /// slot.
    pub fn heap_bytes(&self) -> u64 {
        17 * self.reference.capacity() as u64
    }

    /// An upper bound of [`Self::heap_bytes`] when at most `keys` keys can become eligible:
    /// the capacity of the power-of-two bucket count the map's largest count needs.
    pub fn heap_bytes_bound(keys: u64) -> u64 {
        let n = keys.clamp(1, MAX_REFERENCE_KEYS as u64);
        let buckets = (n * 8).div_ceil(7).next_power_of_two().max(4);
        let capacity = if buckets < 8 {
            buckets - 1
        } else {
            buckets / 8 * 7
        };
        17 * capacity
    }
}

/// The parameters the policy asks for: base while both dead bands hold. Otherwise, for a
/// tabular session whose model was solved: under detected drift η = κ·(4ρ̃_Q)^{1/3} inside its
/// bounds, above or below base (the TD target's noise is in ρ_Q, so the noise multiplier is not
/// applied again); under noise alone η0 times the noise multiplier, not below the step of the
/// largest drift the windows cannot rule out. For the others: η from the tracking gain (never
/// below η0) times the noise multiplier. The budget follows the drift's multiplier, never below
/// its base.
pub fn target_params(config: &SessionConfig, signal: &DriftSignal) -> Params {
    let c = config;
    let base = base_params(c);
    if !signal.detected && signal.noise_multiplier >= 1.0 {
        return base;
    }
    let bellman = signal.q_ratio.is_some() && signal.ratio_reference.is_none();
    // A per-visit gain above 1 overshoots every target, so the tracking step never asks for one.
    // Either band left means the stream is no longer the one the base was chosen on; the
    // Bellman law then gives the step for the drift and the noise it measures now.
    let (drift_eta, eta) = if bellman && signal.detected {
        let eta = (c.kappa * signal.gain).min(1.0).clamp(c.eta_min, c.eta_max);
        (eta, eta)
    } else if bellman {
        // Noise without detected drift lowers the step by the noise multiplier, as for every
        // session, but only as far as the tracking step of the largest drift the windows cannot
        // rule out; never above base (noise alone does not raise the step).
        let upper = (c.kappa * (4.0 * signal.smoothed_q_ratio_upper).cbrt()).min(1.0);
        let eta = (c.eta0 * signal.noise_multiplier)
            .max(upper)
            .min(c.eta0)
            .max(c.eta_min);
        (c.eta0, eta)
    } else {
        // Drift read from the windows alone never lowers the step (the noise multiplier does).
        let drift_eta = match (signal.detected, signal.ratio_reference) {
            (false, _) => c.eta0,
            // Tabular: η is the per-visit gain, so the tracking gain is the step itself.
            (true, None) => (c.kappa * signal.gain).min(1.0),
            // Vector: the same law relative to the stream the base was chosen on.
            (true, Some(reference)) => c.eta0 * (signal.smoothed_ratio / reference).cbrt(),
        }
        .max(c.eta0)
        .min(c.eta_max);
        // The noise response's own floor (a tabular session's η_min is the Bellman law's).
        let floor = c.eta_min.max(c.eta0 / c.eta_range_down).min(c.eta0);
        (
            drift_eta,
            (drift_eta * signal.noise_multiplier).clamp(floor, c.eta_max),
        )
    };
    let budget = (c.budget0 as f64 * drift_eta.max(c.eta0) / c.eta0)
        .round()
        .min(c.budget_max as f64) as u32;
    Params {
        eta,
        budget,
        ..base
    }
}

/// Every parameter at its base value (inside its bounds, which validation guarantees).
pub fn base_params(c: &SessionConfig) -> Params {
    Params {
        eta: c.eta0.clamp(c.eta_min, c.eta_max),
        nu: c.nu0.clamp(c.nu_min, c.nu_max),
        lambda: c.lambda0.min(c.lambda_max),
        depth: c.depth0,
        budget: c.budget0,
    }
}

/// Whether `target` differs enough from the applied parameters to change the schedule: any
/// return to base, or η moved by at least the relative `eta_hysteresis` — leaving base
/// included, since a step 2 % off base changes nothing but the learner's trajectory (measured:
/// such a one-tick move on the stationary ring changed a run's regret by +9 to +11 %, as a
/// different sample of the same learner).
pub fn should_apply(config: &SessionConfig, applied: &Params, target: &Params) -> bool {
    if target == applied {
        return false;
    }
    if *target == base_params(config) {
        return true;
    }
    (target.eta / applied.eta).ln().abs() >= (1.0 + config.eta_hysteresis).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(n: f64, mean_r: f64, mean_o: f64, var: f64) -> KeyStats {
        KeyStats {
            key: 0,
            n_r: n,
            n_o: n,
            mean_r,
            mean_o,
            var_r: var,
            var_o: var,
            dp2: 0.0,
            tr_r: 0.0,
            tr_o: 0.0,
            vm_r: var / n,
            vm_o: var / n,
            vmp_r: 0.0,
            vmp_o: 0.0,
            dof_r: n - 1.0,
            dof_o: n - 1.0,
        }
    }

    #[test]
    fn the_statistic_matches_a_hand_computation() {
        // Two keys, n = 10 per window (ν = 18): d = 1 and 0, s² = 2·1/10 = 0.2.
        let r = measure([stats(10.0, 1.0, 0.0, 1.0), stats(10.0, 0.5, 0.5, 1.0)]);
        let (z_r, z_p, rho_r, keys) = (r.z_reward, r.z_transition, r.ratio_reward, r.keys);
        let mean: f64 = 18.0 / 16.0;
        let var: f64 = 2.0 * 324.0 * 17.0 / (256.0 * 14.0);
        let z = ((5.0 - mean) + (0.0 - mean)) / (2.0 * var).sqrt();
        assert!((z_r.unwrap() - z).abs() < 1e-12);
        // Deterministic, unchanged next states carry no information.
        assert_eq!(z_p, None);
        assert_eq!(keys, 2);
        // ρ = 20·(1 − 0.2)/100 / (20·1 + 20·1).
        assert!((rho_r.unwrap() - 20.0 * 0.8 / 100.0 / 40.0).abs() < 1e-15);
    }

    #[test]
    fn scaling_and_shifting_rewards_leave_the_signal_unchanged() {
        let base = [stats(12.0, 1.0, 0.3, 0.8), stats(9.0, -0.2, 0.1, 2.0)];
        let moved = base.map(|s| KeyStats {
            mean_r: 100.0 * s.mean_r - 7.0,
            mean_o: 100.0 * s.mean_o - 7.0,
            var_r: 1e4 * s.var_r,
            var_o: 1e4 * s.var_o,
            vm_r: 1e4 * s.vm_r,
            vm_o: 1e4 * s.vm_o,
            ..s
        });
        let a = measure(base);
        let b = measure(moved);
        assert!((a.z_reward.unwrap() - b.z_reward.unwrap()).abs() < 1e-9);
        assert!((a.ratio_reward.unwrap() - b.ratio_reward.unwrap()).abs() < 1e-12);
    }

    #[test]
    fn eta_moves_only_past_its_hysteresis_and_always_returns_to_base() {
        let c = SessionConfig::resolve(
            &serde_json::from_str(r#"{"preset":"tracking","eta0":0.1,"kappa":3}"#).unwrap(),
        )
        .unwrap();
        let base = base_params(&c);
        let with_eta = |eta: f64| Params { eta, ..base };
        let detected = |gain: f64| DriftSignal {
            detected: true,
            gain,
            ..DriftSignal::default()
        };
        // Inside the band: exactly base, whatever the gain.
        let quiet = DriftSignal {
            gain: 0.9,
            ..DriftSignal::default()
        };
        assert_eq!(target_params(&c, &quiet), base);
        // κ·g = 3·0.05 = 0.15, inside [0.1, 0.4]; the budget follows the same multiplier.
        let t = target_params(&c, &detected(0.05));
        assert!((t.eta - 0.15).abs() < 1e-15);
        assert_eq!(t.budget, 96);
        assert_eq!(
            (t.nu, t.lambda, t.depth),
            (base.nu, base.lambda, base.depth)
        );
        // Capped at eta_range·η0 and never above a per-visit gain of 1.
        assert_eq!(target_params(&c, &detected(1.0)).eta, 0.4);
        assert!(should_apply(&c, &base, &t));
        // Leaving base needs the same relative move as any other change.
        assert!(!should_apply(&c, &base, &with_eta(0.103)));
        assert!(!should_apply(&c, &with_eta(0.15), &with_eta(0.17)));
        assert!(should_apply(&c, &with_eta(0.15), &with_eta(0.19)));
        assert!(should_apply(&c, &with_eta(0.105), &base));
    }

    #[test]
    fn a_deterministic_reward_that_moved_is_overwhelming_evidence() {
        let r = measure([stats(10.0, -1.0, -100.0, 0.0)]);
        assert!(r.z_reward.unwrap() > 100.0);
        assert_eq!(r.ratio_reward, Some(f64::INFINITY));
        // And one that did not move is no evidence at all.
        assert_eq!(measure([stats(10.0, -1.0, -1.0, 0.0)]).z_reward, None);
    }

    fn keyed(key: u64, var: f64) -> KeyStats {
        KeyStats {
            key,
            ..stats(10.0, 1.0, 1.0, var)
        }
    }

    #[test]
    fn the_noise_ratio_reads_each_key_against_its_first_variance() {
        let c = SessionConfig::resolve(&serde_json::from_str(r#"{"preset":"tracking"}"#).unwrap())
            .unwrap();
        let mut t = Tracker::default();
        let s = t.update(&[keyed(1, 1.0), keyed(2, 3.0)], None, &c, 0);
        assert_eq!(s.noise_ratio, Some(1.0));
        assert_eq!(s.noise_multiplier, 1.0);
        // Both variances ×4 (weights 20 each): k = 4; EMA 0.7·1 + 0.3·4 = 1.9, inside the band.
        let s = t.update(&[keyed(1, 4.0), keyed(2, 12.0)], None, &c, 0);
        assert!((s.noise_ratio.unwrap() - 4.0).abs() < 1e-12);
        assert!((s.smoothed_noise_ratio - 1.9).abs() < 1e-12);
        assert_eq!(s.noise_multiplier, 1.0);
        // A third key enters with its own reference and counts as unchanged: k = (80+80+20)/(60).
        let s = t.update(&[keyed(1, 4.0), keyed(2, 12.0), keyed(3, 1.0)], None, &c, 0);
        let k = (20.0 * 4.0 + 20.0 * 12.0 + 20.0) / (20.0 * 1.0 + 20.0 * 3.0 + 20.0);
        let smoothed = 0.7 * 1.9 + 0.3 * k;
        assert!((s.smoothed_noise_ratio - smoothed).abs() < 1e-12);
        assert!((s.noise_multiplier - (2.0 / smoothed).cbrt()).abs() < 1e-12);
        assert_eq!(t.reference.len(), 3);
        // Rewards scaled by 100: the same ratio.
        let mut u = Tracker::default();
        u.update(&[keyed(1, 1e4), keyed(2, 3e4)], None, &c, 0);
        assert!(
            (u.update(&[keyed(1, 4e4), keyed(2, 12e4)], None, &c, 0)
                .noise_ratio
                .unwrap()
                - 4.0)
                .abs()
                < 1e-12
        );
    }

    /// A tracker restored from its image (the hash map of references read left empty) reads the
    /// same signal, bit for bit, as the one that went on, and writes the same image.
    #[test]
    fn a_restored_tracker_reads_the_same_noise_ratio() {
        let c = SessionConfig::resolve(&serde_json::from_str(r#"{"preset":"tracking"}"#).unwrap())
            .unwrap();
        let mut live = Tracker::default();
        live.update(&[keyed(1, 1.0), keyed(2, 3.0)], None, &c, 0);
        live.update(&[keyed(2, 5.0), keyed(3, 0.5)], None, &c, 0);
        let mut image = Vec::new();
        ciborium::into_writer(&live, &mut image).unwrap();
        let mut back: Tracker = ciborium::from_reader(&image[..]).unwrap();
        assert_eq!(back, live);
        let mut again = Vec::new();
        ciborium::into_writer(&back, &mut again).unwrap();
        assert_eq!(again, image);
        for keys in [
            vec![keyed(1, 2.0), keyed(3, 1.5), keyed(4, 7.0)],
            vec![keyed(4, 1.0), keyed(2, 9.0), keyed(1, 0.25)],
        ] {
            let a = live.update(&keys, None, &c, 0).clone();
            let b = back.update(&keys, None, &c, 0).clone();
            assert_eq!(
                a.noise_ratio.map(f64::to_bits),
                b.noise_ratio.map(f64::to_bits)
            );
            assert_eq!(a, b);
            assert_eq!(back.reference, live.reference);
        }
        assert_eq!(live.reference.len(), 4);
    }

    /// The reference map never holds more than its bound, at any count up to the cap.
    #[test]
    fn references_stay_within_their_bound() {
        let mut t = Tracker::default();
        for k in 0..MAX_REFERENCE_KEYS as u64 {
            t.reference.insert(k * 0x9e37_79b9, 1.0);
            let n = k + 1;
            assert!(t.heap_bytes() <= Tracker::heap_bytes_bound(n), "{n} keys");
        }
        assert_eq!(
            Tracker::heap_bytes_bound(u64::MAX),
            Tracker::heap_bytes_bound(MAX_REFERENCE_KEYS as u64)
        );
    }

    /// The reference map is written in key order whatever order its keys came in: the image is
    /// the one a `BTreeMap` gave before it was a hash map.
    #[test]
    fn references_are_written_in_key_order() {
        let (mut a, mut b) = (Tracker::default(), Tracker::default());
        let keys: Vec<u64> = (0..500).map(|i| (i * 7919) % 1009).collect();
        for &k in &keys {
            a.reference.insert(k, k as f64 / 3.0);
        }
        for &k in keys.iter().rev() {
            b.reference.insert(k, k as f64 / 3.0);
        }
        let image = |t: &Tracker| {
            let mut out = Vec::new();
            ciborium::into_writer(t, &mut out).unwrap();
            out
        };
        assert_eq!(image(&a), image(&b));
        let value: ciborium::Value = ciborium::from_reader(&image(&a)[..]).unwrap();
        let fields = value.into_map().unwrap();
        let (_, reference) = fields
            .into_iter()
            .find(|(k, _)| k.as_text() == Some("reference"))
            .unwrap();
        let written: Vec<u64> = reference
            .into_map()
            .unwrap()
            .into_iter()
            .map(|(k, _)| u64::try_from(k.into_integer().unwrap()).unwrap())
            .collect();
        let mut sorted = keys.clone();
        sorted.sort_unstable();
        assert_eq!(written, sorted);
    }

    #[test]
    fn noise_lowers_eta_to_its_floor_and_leaves_the_budget() {
        let c = SessionConfig::resolve(
            &serde_json::from_str(r#"{"preset":"tracking","eta0":0.1,"kappa":3}"#).unwrap(),
        )
        .unwrap();
        // The session's floor is the Bellman law's (η0/4); the noise response keeps η0/2.
        assert!((c.eta_min - 0.025).abs() < 1e-15);
        let mut t = Tracker::default();
        // Deterministic rewards at first, noisy later: the largest ratio, η at eta0/2.
        t.update(&[keyed(1, 0.0), keyed(2, 0.0)], None, &c, 0);
        for _ in 0..3 {
            t.update(&[keyed(1, 0.5), keyed(2, 0.0)], None, &c, 0);
        }
        assert_eq!(t.signal.noise_ratio, Some(MAX_NOISE_RATIO));
        assert!(!t.signal.detected);
        let p = target_params(&c, &t.signal);
        assert!((p.eta - 0.05).abs() < 1e-15);
        assert_eq!(p.budget, c.budget0);
        // A milder rise: k̃ = 4 gives (2/4)^{1/3}; with detected drift the two multiply.
        let signal = DriftSignal {
            smoothed_noise_ratio: 4.0,
            noise_multiplier: 0.5f64.cbrt(),
            detected: true,
            gain: 0.1,
            ..DriftSignal::default()
        };
        let p = target_params(&c, &signal);
        assert!((p.eta - 0.3 * 0.5f64.cbrt()).abs() < 1e-15);
        assert_eq!(p.budget, 3 * c.budget0);
        // Drift alone never lowers the step below base.
        let slow = DriftSignal {
            detected: true,
            gain: 0.01,
            ..DriftSignal::default()
        };
        assert_eq!(target_params(&c, &slow).eta, 0.1);
    }

    #[test]
    fn a_vector_session_has_no_noise_response_unless_asked() {
        let config = |extra: &str| {
            tracking(&format!(
                r#"{{"preset":"tracking","eta0":0.001,"features":{{"vector":{{"dim":2}}}}{extra}}}"#
            ))
        };
        // A cell whose rewards were deterministic turns noisy, as when the learner first reaches
        // a goal inside it: the noise ratio reads its largest value either way.
        let noisy = |c: &SessionConfig| {
            let mut t = Tracker::default();
            t.update(&[keyed(1, 0.0), keyed(2, 0.0)], None, c, 0);
            for _ in 0..3 {
                t.update(&[keyed(1, 0.5), keyed(2, 0.0)], None, c, 0);
            }
            assert_eq!(t.signal.noise_ratio, Some(MAX_NOISE_RATIO));
            target_params(c, &t.signal).eta
        };
        assert_eq!(noisy(&config("")), 0.001);
        assert!((noisy(&config(r#","eta_range_down":2"#)) - 0.0005).abs() < 1e-15);
    }

    #[test]
    fn a_vector_session_scales_eta_by_the_drift_against_its_reference() {
        let c = tracking(
            r#"{"preset":"tracking","eta0":0.001,"eta_range":4,"features":{"vector":{"dim":2}}}"#,
        );
        let signal = |ratio: f64| DriftSignal {
            detected: true,
            smoothed_ratio: ratio,
            gain: (4.0 * ratio).cbrt().min(1.0),
            ratio_reference: Some(0.01),
            ..DriftSignal::default()
        };
        // ρ̃ 8× the reference: twice the base (the absolute target 3·(0.32)^{1/3} would be 2.0,
        // far above any Adam step, and saturate at the cap).
        assert!((target_params(&c, &signal(0.08)).eta - 0.002).abs() < 1e-15);
        assert_eq!(target_params(&c, &signal(1e3)).eta, 0.004);
        assert_eq!(target_params(&c, &signal(0.001)).eta, 0.001);
        // Without `eta_range` a vector session's detected drift leaves the step at base.
        let default =
            tracking(r#"{"preset":"tracking","eta0":0.001,"features":{"vector":{"dim":2}}}"#);
        assert_eq!(target_params(&default, &signal(1e3)), base_params(&default));
        // The reference is taken at the first defined tick at or after hold_steps.
        let held = SessionConfig::resolve(
            &serde_json::from_str(
                r#"{"preset":"tracking","hold_steps":1000,"features":{"vector":{"dim":2}}}"#,
            )
            .unwrap(),
        )
        .unwrap();
        let mut t = Tracker::default();
        let moved = || KeyStats {
            dp2: 0.5,
            tr_r: 1.0,
            tr_o: 1.0,
            vmp_r: 0.1,
            vmp_o: 0.1,
            ..stats(10.0, 1.0, 1.0, 1.0)
        };
        t.update(&[moved()], None, &held, 500);
        assert_eq!(t.signal.ratio_reference, None);
        t.update(&[moved()], None, &held, 1000);
        assert_eq!(t.signal.ratio_reference, Some(t.signal.smoothed_ratio));
    }

    fn tracking(body: &str) -> SessionConfig {
        SessionConfig::resolve(&serde_json::from_str(body).unwrap()).unwrap()
    }

    #[test]
    fn a_solved_model_moves_eta_both_ways_inside_its_range() {
        let c = tracking(r#"{"preset":"tracking","eta0":0.2,"budget0":10}"#);
        assert_eq!((c.eta_min, c.eta_max), (0.05, 0.8));
        let moved = [stats(50.0, 1.0, 0.0, 0.25)];
        let small = QReading {
            ratio: 1e-6,
            upper: 1e-5,
        };
        let mut t = Tracker::default();
        for _ in 0..3 {
            t.update(&moved, Some(small), &c, 0);
        }
        assert!(t.signal.detected);
        assert_eq!(t.signal.q_ratio, Some(1e-6));
        // κ·(4·10⁻⁶)^{1/3} = 0.032 is below η0/4: the floor, and the budget stays at base.
        let p = target_params(&c, &t.signal);
        assert_eq!((p.eta, p.budget), (0.05, 10));
        let large = QReading {
            ratio: 0.01,
            upper: 0.02,
        };
        for _ in 0..200 {
            t.update(&moved, Some(large), &c, 0);
        }
        let p = target_params(&c, &t.signal);
        let want = 2.0 * (0.04f64).cbrt();
        assert!((p.eta - want).abs() < 1e-9, "{} vs {want}", p.eta);
        assert_eq!(p.budget, (10.0 * want / 0.2).round() as u32);
        assert_eq!((p.nu, p.lambda, p.depth), (c.nu0, c.lambda0, c.depth0));
    }

    #[test]
    fn noise_alone_lowers_eta_by_its_multiplier_and_only_to_the_drift_it_cannot_rule_out() {
        let c = tracking(r#"{"preset":"tracking","eta0":0.1}"#);
        let run = |upper: f64| {
            let q = QReading { ratio: 0.0, upper };
            let mut t = Tracker::default();
            t.update(&[keyed(1, 0.0), keyed(2, 0.0)], Some(q), &c, 0);
            for _ in 0..3 {
                t.update(&[keyed(1, 0.5), keyed(2, 0.0)], Some(q), &c, 0);
            }
            assert!(!t.signal.detected);
            assert!(t.signal.noise_multiplier < 1.0);
            target_params(&c, &t.signal)
        };
        // A drift of ρ ≤ 10⁻³ cannot be ruled out: its step 2·(4·10⁻³)^{1/3} = 0.32 is above
        // base, so the step stays at base.
        assert_eq!(run(1e-3).eta, 0.1);
        // ρ ≤ 10⁻⁶: the step 2·(4·10⁻⁶)^{1/3} = 0.032, above the floor η0/4.
        let eta = run(1e-6).eta;
        assert!((eta - 2.0 * (4e-6f64).cbrt()).abs() < 1e-12, "{eta}");
        // ρ ≤ 10⁻⁹: the floor.
        assert_eq!(run(1e-9).eta, 0.025);
        // Noise just past its band lowers the step by its multiplier, not to the drift's step:
        // the response starts continuously at the band's edge.
        let mild = DriftSignal {
            q_ratio: Some(0.0),
            q_ratio_upper: Some(1e-9),
            smoothed_q_ratio_upper: 1e-9,
            smoothed_noise_ratio: 2.2,
            noise_multiplier: (2.0f64 / 2.2).cbrt(),
            ..DriftSignal::default()
        };
        let eta = target_params(&c, &mild).eta;
        assert!((eta - 0.1 * (2.0f64 / 2.2).cbrt()).abs() < 1e-15, "{eta}");
    }
}
