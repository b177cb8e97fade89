//! The paper's synthetic ring MDPs (App. F, lines 1367–1425; SPEC §2.5) as certificate inputs.
//!
//! States 0..n on a ring, actions L, N, R (indices 0, 1, 2) that move −1, 0, +1. A move succeeds
//! with probability `P_MOVE` (else the agent stays); with probability `bias(τ)` the outcome is
//! then shifted one step clockwise (the "transition bias" of the paper's Fig. 2); finally the
//! paper's ε-uniform mixing: P = (1 − ε)·K + ε/n. Every row is a probability vector with all
//! entries ≥ ε/n > 0, renormalised so it sums to 1 to the last ulp.
//!
//! The reward bump is the smooth von Mises profile b(s; c) = exp(κ(cos(2π(s − c)/n) − 1)) with
//! a continuous centre c (SPEC §2.5: the paper's wrap-around Gaussian with a floored centre is
//! not differentiable at the antipode and makes Curv a grid artefact). The paper gives no
//! numbers; ours are `KAPPA` = 2 (a bump ≈ n/(2π√2) ≈ 2.3 states wide at n = 20), ε = 0.1,
//! `P_MOVE` = 0.9, γ = 0.9, metric `ring` (the paper's d_ring). The three regimes:
//!
//! * `length`: r(s,a) = w_a(τ)·b(s; c(τ)), c(τ) = n(¼ + ½τ) (half a turn of
//!   steady drift), w(τ) linear from (0.8, 1, 0.9) to (0.9, 1, 0.8), no bias.
//! * `curvature`: the same endpoints reparametrised by the paper's S-curve σ(τ) = 3τ² − 2τ³
//!   (c(τ) = n(¼ + ½σ(τ)), w along σ too), so the reward path is the same set of MDPs traversed
//!   with acceleration, plus a bias 0.3·sin(πτ) that rises and falls back with no net change.
//! * `kink`: two fixed bumps at 3n/8 and 5n/8 compete, as in the paper's kink-prone path:
//!   r(s,L) = α(τ)·b(s; 3n/8), r(s,R) = (1 − α(τ))·b(s; 5n/8), r(s,N) = their mean, with
//!   α(τ) = 0.3 + 0.4τ crossing ½ at τ = ½. Nothing moves; the optimal action switches.
//!
//! Knots τ_j = j/(k − 1), `interpolation: linear`, so between knots the path is the straight
//! line between the knot MDPs. Expect kinks on the moving-bump paths too (the paper says "no
//! gap crossings" for `length`, but a bump that moves across the states makes the best action
//! at the antipode and beside the peak change; SPEC §2.5 warns about it).

use super::error::{CertifyError, Result};
use super::input::{
    CertifyOptions, Interpolation, KnotInput, Metric, PathInput, PathSpec, TransitionsInput,
};
use super::RingRegime;

/// Discount of the example paths.
pub const GAMMA: f64 = 0.9;
/// von Mises concentration of the reward bump.
pub const KAPPA: f64 = 2.0;
/// ε of the uniform mixing.
pub const EPSILON: f64 = 0.1;
/// Probability that an L or R move succeeds.
pub const P_MOVE: f64 = 0.9;
/// Smallest and largest ring accepted (L and R coincide below 3 states; a dense n×3×n kernel
/// per knot past 2000 states is no longer an example).
pub const MIN_STATES: usize = 3;
pub const MAX_STATES: usize = 2000;
/// Knot count bounds.
pub const MIN_KNOTS: usize = 2;
pub const MAX_KNOTS: usize = 201;

/// The paper's ring path: see the module header.
pub fn ring_example(regime: RingRegime, n: usize, k: usize) -> Result<PathInput> {
    if !(MIN_STATES..=MAX_STATES).contains(&n) {
        return Err(CertifyError::InvalidInput {
            field: "n".into(),
            message: format!("ring size must be in [{MIN_STATES}, {MAX_STATES}], got {n}"),
        });
    }
    if !(MIN_KNOTS..=MAX_KNOTS).contains(&k) {
        return Err(CertifyError::InvalidInput {
            field: "k".into(),
            message: format!("knot count must be in [{MIN_KNOTS}, {MAX_KNOTS}], got {k}"),
        });
    }
    let knots = (0..k)
        .map(|j| {
            let tau = j as f64 / (k - 1) as f64;
            let point = ring_point(regime, n, tau);
            KnotInput {
                tau,
                rewards: point.rewards,
                transitions: TransitionsInput::Dense(point.transitions),
            }
        })
        .collect();
    Ok(PathInput {
        gamma: GAMMA,
        n_states: n,
        n_actions: 3,
        metric: Metric::Ring,
        path: PathSpec::Knots {
            knots,
            interpolation: Interpolation::Linear,
        },
        options: CertifyOptions::default(),
    })
}

/// One MDP of a ring path, at any τ ∈ [0, 1] (the knots sample these).
#[derive(Clone, Debug)]
pub struct RingPoint {
    /// n×3
    pub rewards: Vec<Vec<f64>>,
    /// n×3×n, rows exactly stochastic and strictly positive
    pub transitions: Vec<Vec<Vec<f64>>>,
}

/// The regime's MDP at τ: the continuous path the knots are taken from.
pub fn ring_point(regime: RingRegime, n: usize, tau: f64) -> RingPoint {
    let nf = n as f64;
    let lerp3 = |w0: [f64; 3], w1: [f64; 3], t: f64| -> [f64; 3] {
        [0, 1, 2].map(|a| (1.0 - t) * w0[a] + t * w1[a])
    };
    const W0: [f64; 3] = [0.8, 1.0, 0.9];
    const W1: [f64; 3] = [0.9, 1.0, 0.8];
    let (rewards, bias) = match regime {
        RingRegime::Length => {
            let c = nf * (0.25 + 0.5 * tau);
            let w = lerp3(W0, W1, tau);
            (moving_bump_rewards(n, c, w), 0.0)
        }
        RingRegime::Curvature => {
            let sigma = 3.0 * tau * tau - 2.0 * tau * tau * tau;
            let c = nf * (0.25 + 0.5 * sigma);
            let w = lerp3(W0, W1, sigma);
            let bias = 0.3 * (std::f64::consts::PI * tau).sin();
            (moving_bump_rewards(n, c, w), bias)
        }
        RingRegime::Kink => {
            let alpha = 0.3 + 0.4 * tau;
            let rewards = (0..n)
                .map(|s| {
                    let l = alpha * bump(n, s, 0.375 * nf);
                    let r = (1.0 - alpha) * bump(n, s, 0.625 * nf);
                    vec![l, 0.5 * (l + r), r]
                })
                .collect();
            (rewards, 0.0)
        }
    };
    RingPoint {
        rewards,
        transitions: ring_kernel(n, bias),
    }
}

/// b(s; c) = exp(κ(cos(2π(s − c)/n) − 1)): smooth and periodic in s and in c, peak 1 at s = c.
fn bump(n: usize, s: usize, c: f64) -> f64 {
    let angle = 2.0 * std::f64::consts::PI * (s as f64 - c) / n as f64;
    (KAPPA * (angle.cos() - 1.0)).exp()
}

fn moving_bump_rewards(n: usize, c: f64, w: [f64; 3]) -> Vec<Vec<f64>> {
    (0..n)
        .map(|s| {
            let b = bump(n, s, c);
            w.iter().map(|wa| wa * b).collect()
        })
        .collect()
}

/// P(·|s,a) = (1 − ε)·[(1 − bias)·K_a(s) + bias·shift₊₁(K_a(s))] + ε/n, renormalised.
fn ring_kernel(n: usize, bias: f64) -> Vec<Vec<Vec<f64>>> {
    (0..n)
        .map(|s| {
            [n - 1, 0, 1]
                .iter()
                .map(|&step| {
                    // The move before bias: `step` ∈ {n−1, 0, 1} is −1, 0, +1 modulo n.
                    let mut k = vec![0.0; n];
                    if step == 0 {
                        k[s] = 1.0;
                    } else {
                        k[(s + step) % n] += P_MOVE;
                        k[s] += 1.0 - P_MOVE;
                    }
                    let mut row = vec![EPSILON / n as f64; n];
                    for (t, &m) in k.iter().enumerate() {
                        if m != 0.0 {
                            row[t] += (1.0 - EPSILON) * (1.0 - bias) * m;
                            row[(t + 1) % n] += (1.0 - EPSILON) * bias * m;
                        }
                    }
                    let total: f64 = row.iter().sum();
                    row.iter_mut().for_each(|p| *p /= total);
                    row
                })
                .collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    type DenseKnot<'a> = (f64, &'a Vec<Vec<f64>>, &'a Vec<Vec<Vec<f64>>>);

    fn dense(input: &PathInput) -> Vec<DenseKnot<'_>> {
        let PathSpec::Knots { knots, .. } = &input.path else {
            panic!("ring examples are knot paths")
        };
        knots
            .iter()
            .map(|k| match &k.transitions {
                TransitionsInput::Dense(p) => (k.tau, &k.rewards, p),
                TransitionsInput::Sparse(_) => panic!("ring examples are dense"),
            })
            .collect()
    }

    #[test]
    fn every_row_of_every_regime_is_a_strictly_positive_probability_vector() {
        for regime in [RingRegime::Length, RingRegime::Curvature, RingRegime::Kink] {
            for n in [3, 7, 20] {
                let input = ring_example(regime, n, 6).unwrap();
                for (tau, r, p) in dense(&input) {
                    assert_eq!(r.len(), n);
                    assert_eq!(p.len(), n);
                    for (s, rows) in p.iter().enumerate() {
                        assert_eq!(rows.len(), 3);
                        for (a, row) in rows.iter().enumerate() {
                            let sum: f64 = row.iter().sum();
                            assert!((sum - 1.0).abs() <= 4.0 * f64::EPSILON * n as f64);
                            assert!(
                                row.iter().all(|&x| x >= EPSILON / n as f64 * (1.0 - 1e-12)),
                                "{regime:?} τ={tau} s={s} a={a}"
                            );
                            assert!(r[s][a].is_finite() && r[s][a] >= 0.0);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn knots_are_equally_spaced_on_the_unit_interval() {
        let input = ring_example(RingRegime::Kink, 20, 5).unwrap();
        let taus: Vec<f64> = dense(&input).iter().map(|k| k.0).collect();
        assert_eq!(taus, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        assert_eq!(input.gamma, GAMMA);
        assert!(matches!(input.metric, Metric::Ring));
    }

    #[test]
    fn the_bump_peaks_at_its_continuous_centre() {
        // n = 20 at τ = 0.5 on `length`: c = 20·(¼ + ¼) = 10, so state 10 gets w_N = 1 exactly
        // and states 9 and 11 agree by symmetry.
        let p = ring_point(RingRegime::Length, 20, 0.5);
        assert_eq!(p.rewards[10][1], 1.0);
        assert!((p.rewards[9][1] - p.rewards[11][1]).abs() < 1e-15);
        // κ = 2: one state away is exp(2(cos(2π/20) − 1)).
        let want = (2.0 * ((2.0 * std::f64::consts::PI / 20.0).cos() - 1.0)).exp();
        assert!((p.rewards[9][1] - want).abs() < 1e-15);
        // A centre between two states (τ = 0.525 → c = 10.25) is not floored.
        let q = ring_point(RingRegime::Length, 20, 0.525);
        assert!(q.rewards[10][1] < 1.0 && q.rewards[10][1] > q.rewards[11][1]);
    }

    #[test]
    fn moves_go_where_the_action_says() {
        let p = ring_point(RingRegime::Length, 10, 0.0).transitions;
        let floor = EPSILON / 10.0;
        // From state 0: L lands mostly on 9, N on 0, R on 1.
        assert!((p[0][0][9] - ((1.0 - EPSILON) * P_MOVE + floor)).abs() < 1e-15);
        assert!((p[0][1][0] - ((1.0 - EPSILON) + floor)).abs() < 1e-15);
        assert!((p[0][2][1] - ((1.0 - EPSILON) * P_MOVE + floor)).abs() < 1e-15);
        // The bias of `curvature` at τ = ½ (0.3) shifts a fraction clockwise: N from 0 → 1.
        let q = ring_point(RingRegime::Curvature, 10, 0.5).transitions;
        assert!((q[0][1][1] - ((1.0 - EPSILON) * 0.3 + floor)).abs() < 1e-14);
    }

    #[test]
    fn the_curvature_path_visits_the_same_endpoints_as_the_length_path() {
        for tau in [0.0, 1.0] {
            let a = ring_point(RingRegime::Length, 20, tau);
            let b = ring_point(RingRegime::Curvature, 20, tau);
            for s in 0..20 {
                for act in 0..3 {
                    assert!((a.rewards[s][act] - b.rewards[s][act]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn out_of_range_sizes_are_refused_naming_the_parameter() {
        let field = |r: Result<PathInput>| match r {
            Err(CertifyError::InvalidInput { field, .. }) => field,
            other => panic!("expected InvalidInput, got {other:?}"),
        };
        assert_eq!(field(ring_example(RingRegime::Length, 2, 5)), "n");
        assert_eq!(field(ring_example(RingRegime::Length, 20, 1)), "k");
        assert_eq!(field(ring_example(RingRegime::Length, 20, 1000)), "k");
    }
}
