//! EMA, normalisation, clipping and hysteresis (SPEC §1.4 steps 1–2, paper App. "EMA,
//! normalization, clipping, and hysteresis").
//!
//! The EMA state x̃ is kept on the raw scale; normalisation and the clip to [0, clip_max] are
//! applied when the smoothed value is read, so they never feed back into the EMA. Normalisation
//! applies to PL and Curv; Kink is an indicator whose EMA already lies in [0, 1], and dividing it
//! by its (often zero) warm-up mean would only manufacture spikes, so it is only clipped.

use serde::{Deserialize, Serialize};

use crate::online::config::{HysteresisReference, Normalize, SessionConfig};
use crate::online::schedule::SmoothedProxies;

/// Running statistics of one raw proxy over the ticks where it was defined.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Normaliser {
    /// Welford's running mean and sum of squared deviations.
    pub count: u64,
    pub mean: f64,
    pub m2: f64,
    /// Sum and count over the first `warmup_ticks` defined ticks.
    pub warm_count: u64,
    pub warm_sum: f64,
}

impl Normaliser {
    pub fn observe(&mut self, raw: f64, warmup_ticks: u64) {
        self.count += 1;
        let delta = raw - self.mean;
        self.mean += delta / self.count as f64;
        self.m2 += delta * (raw - self.mean);
        if self.warm_count < warmup_ticks {
            self.warm_count += 1;
            self.warm_sum += raw;
        }
    }

    /// True while `warmup` normalisation still reads 0 for lack of warm-up ticks.
    pub fn warming(&self, config: &SessionConfig) -> bool {
        self.warm_count < config.warmup_ticks
    }

    /// The normalised (not yet clipped) value of the EMA `ema`.
    pub fn apply(&self, ema: f64, config: &SessionConfig) -> f64 {
        let floor = config.warmup_floor;
        match config.normalize {
            Normalize::None => ema,
            Normalize::Zscore => {
                if self.count == 0 {
                    return 0.0;
                }
                let std = if self.count >= 2 {
                    (self.m2.max(0.0) / (self.count - 1) as f64).sqrt()
                } else {
                    0.0
                };
                ((ema - self.mean) / std.max(floor)).max(0.0)
            }
            Normalize::Scale => {
                if self.count == 0 {
                    return 0.0;
                }
                ema / self.mean.max(floor)
            }
            Normalize::Warmup => {
                if self.warming(config) {
                    return 0.0;
                }
                let m = self.warm_sum / self.warm_count as f64;
                (ema / m.max(floor) - 1.0).max(0.0)
            }
        }
    }
}

/// Clip to [0, hi]; NaN (impossible with validated inputs, but never let it through) reads 0.
pub fn clip_unit(x: f64, hi: f64) -> f64 {
    if x.is_nan() {
        0.0
    } else {
        x.clamp(0.0, hi)
    }
}

/// The smoothing state of a session.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Smoother {
    pub ema_pl: f64,
    pub ema_curv: f64,
    pub ema_kink: f64,
    pub norm_pl: Normaliser,
    pub norm_curv: Normaliser,
    /// The smoothed proxies after the latest tick.
    pub current: SmoothedProxies,
    /// What hysteresis compares with (SPEC §1.1 `hysteresis_reference`).
    pub reference: SmoothedProxies,
}

impl Smoother {
    /// SPEC §1.4 step 1: update the EMAs with the defined raw proxies, then normalise and clip.
    pub fn update(
        &mut self,
        pl: Option<f64>,
        curv: Option<f64>,
        kink: f64,
        config: &SessionConfig,
    ) -> SmoothedProxies {
        let beta = config.ema_beta;
        if let Some(pl) = pl {
            self.ema_pl = beta * self.ema_pl + (1.0 - beta) * pl;
            self.norm_pl.observe(pl, config.warmup_ticks);
        }
        if let Some(curv) = curv {
            self.ema_curv = beta * self.ema_curv + (1.0 - beta) * curv;
            self.norm_curv.observe(curv, config.warmup_ticks);
        }
        self.ema_kink = beta * self.ema_kink + (1.0 - beta) * kink;
        self.current = SmoothedProxies {
            pl: clip_unit(self.norm_pl.apply(self.ema_pl, config), config.clip_max),
            curv: clip_unit(self.norm_curv.apply(self.ema_curv, config), config.clip_max),
            kink: clip_unit(self.ema_kink, config.clip_max),
        };
        self.current.clone()
    }

    /// SPEC §1.4 step 2: does the current X̃ move at least Δ_hys away from the reference in some
    /// coordinate? Updates the reference as `hysteresis_reference` says.
    pub fn passes_hysteresis(&mut self, config: &SessionConfig) -> bool {
        let (x, r) = (&self.current, &self.reference);
        let d = config.hysteresis;
        let changed = (x.pl - r.pl).abs() >= d
            || (x.curv - r.curv).abs() >= d
            || (x.kink - r.kink).abs() >= d;
        match config.hysteresis_reference {
            HysteresisReference::LastApplied => {
                if changed {
                    self.reference = self.current.clone();
                }
            }
            HysteresisReference::PreviousTick => self.reference = self.current.clone(),
        }
        changed
    }

    /// True while some normalised proxy still reads 0 for lack of warm-up data.
    pub fn warming_up(&self, config: &SessionConfig) -> bool {
        config.normalize == Normalize::Warmup
            && (self.norm_pl.warming(config) || self.norm_curv.warming(config))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::online::config::SessionConfigInput;

    fn config(json: &str) -> SessionConfig {
        SessionConfig::resolve(&serde_json::from_str::<SessionConfigInput>(json).unwrap()).unwrap()
    }

    #[test]
    fn the_ema_follows_its_recursion_and_skips_undefined_ticks() {
        let c = config(r#"{"ema_beta":0.5}"#);
        let mut s = Smoother::default();
        s.update(Some(1.0), None, 1.0, &c);
        assert_eq!((s.ema_pl, s.ema_curv, s.ema_kink), (0.5, 0.0, 0.5));
        s.update(None, Some(2.0), 0.0, &c);
        assert_eq!((s.ema_pl, s.ema_curv, s.ema_kink), (0.5, 1.0, 0.25));
        let x = s.update(Some(3.0), Some(0.0), 0.0, &c);
        assert_eq!((x.pl, x.curv, x.kink), (1.75, 0.5, 0.125));
    }

    #[test]
    fn normalisations_match_their_definitions() {
        // Raw PL 1, 2, 3 with β = 0.5: EMA 0.5, 1.25, 2.125; mean 2, std 1.
        let run = |mode: &str, extra: &str| {
            let c = config(&format!(
                r#"{{"ema_beta":0.5,"normalize":"{mode}"{extra}}}"#
            ));
            let mut s = Smoother::default();
            let mut last = SmoothedProxies::default();
            for pl in [1.0, 2.0, 3.0] {
                last = s.update(Some(pl), None, 0.0, &c);
            }
            (last.pl, s.warming_up(&c))
        };
        assert_eq!(run("none", ""), (2.125, false));
        assert_eq!(run("zscore", ""), (0.125, false));
        assert_eq!(run("scale", ""), (2.125 / 2.0, false));
        // Warm-up over 2 ticks: m = 1.5, then max(0, 2.125/1.5 − 1); Curv never defined, so the
        // session still reports warming_up.
        let (pl, warming) = run("warmup", r#","warmup_ticks":2"#);
        assert!((pl - (2.125 / 1.5 - 1.0)).abs() < 1e-15);
        assert!(warming);
        // Until the warm-up completes the proxy reads 0.
        assert_eq!(run("warmup", r#","warmup_ticks":5"#).0, 0.0);
    }

    #[test]
    fn a_zero_warmup_mean_is_floored_and_the_result_clipped() {
        let c = config(r#"{"normalize":"warmup","warmup_ticks":2,"clip_max":10}"#);
        let mut s = Smoother::default();
        s.update(Some(0.0), None, 0.0, &c);
        s.update(Some(0.0), None, 0.0, &c);
        let x = s.update(Some(1.0), None, 0.0, &c);
        // EMA 0.1, floor 1e-3 → 99, clipped to 10.
        assert_eq!(x.pl, 10.0);
    }

    #[test]
    fn hysteresis_holds_small_moves_and_fires_on_large_ones() {
        let c = config(r#"{"ema_beta":0.0,"hysteresis":0.1}"#);
        let mut s = Smoother::default();
        s.update(Some(0.05), None, 0.0, &c);
        assert!(!s.passes_hysteresis(&c));
        s.update(Some(0.1), None, 0.0, &c);
        assert!(s.passes_hysteresis(&c));
        assert_eq!(s.reference.pl, 0.1);
        s.update(Some(0.15), None, 0.0, &c);
        assert!(!s.passes_hysteresis(&c));
        assert_eq!(s.reference.pl, 0.1);
    }
}
