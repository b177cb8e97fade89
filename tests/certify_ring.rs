//! The paper's ring regimes (App. F; n = 20, γ = 0.9, K = 101 knots) through the whole engine.

use htsched::certify::output::IntervalReport;
use htsched::certify::path::Model;
use htsched::certify::solver::Solver;
use htsched::certify::{certify, ring_example, Certificate, NoProgress, RingRegime};

const REGIMES: [RingRegime; 3] = [RingRegime::Length, RingRegime::Curvature, RingRegime::Kink];

fn ring(regime: RingRegime, k: usize) -> Certificate {
    certify(&ring_example(regime, 20, k).unwrap(), &NoProgress).unwrap()
}

fn assert_bounds_hold(name: &str, r: &IntervalReport) {
    let t = r.true_drift;
    for (what, b) in [
        ("Theorem 4.4", r.theorem_bound),
        ("resolvent", r.resolvent_bound),
        ("∫v", r.speed_integral),
    ] {
        assert!(
            b >= t * (1.0 - 1e-9),
            "{name} [{}, {}]: {what} bound {b} < true drift {t}",
            r.tau0,
            r.tau1
        );
    }
}

#[test]
fn every_bound_holds_on_the_whole_path_every_segment_and_every_prefix() {
    for regime in REGIMES {
        let c = ring(regime, 101);
        let name = format!("{regime:?}");
        assert_eq!(c.segments.len(), 100);
        assert_eq!(c.prefixes.len(), 100);
        for r in c.segments.iter().chain(&c.prefixes) {
            assert_bounds_hold(&name, r);
        }
        let s = &c.summary;
        assert!(s.theorem_bound >= s.resolvent_bound && s.resolvent_bound >= s.speed_integral);
        assert!(
            s.speed_integral >= s.true_drift,
            "{name}: {} < {}",
            s.speed_integral,
            s.true_drift
        );
        assert!(c.findings.is_empty(), "{name}: {:?}", c.findings);
    }
}

#[test]
fn a_single_segment_linear_path_has_no_curvature() {
    for regime in REGIMES {
        let c = ring(regime, 2);
        assert_eq!(c.summary.curv, 0.0, "{regime:?}");
        assert!(c.summary.pl > 0.0);
    }
}

#[test]
fn the_curvature_regime_bends_more_per_unit_length_than_the_length_regime() {
    // Matched by rescaling: Curv and PL are both 1-homogeneous in the reward scale (L_s scales
    // with V*), so comparing Curv/PL is comparing Curv at equal PL.
    let l = ring(RingRegime::Length, 101).summary;
    let c = ring(RingRegime::Curvature, 101).summary;
    let (rl, rc) = (l.curv / l.pl, c.curv / c.pl);
    assert!(
        rc > rl,
        "Curv/PL: curvature regime {rc} vs length regime {rl}"
    );
}

#[test]
fn every_kink_sits_on_a_switch_of_the_optimal_policy() {
    for regime in REGIMES {
        let input = ring_example(regime, 20, 101).unwrap();
        let c = certify(&input, &NoProgress).unwrap();
        let model = Model::new(&input).unwrap();
        let mut solver = Solver::new(&model);
        if regime == RingRegime::Kink {
            assert!(!c.kinks.is_empty(), "the kink regime must switch");
        }
        for k in &c.kinks {
            let left = solver.solve(&model.locus(k.tau - 1e-9), None).unwrap();
            let right = solver.solve(&model.locus(k.tau + 1e-9), None).unwrap();
            assert_ne!(
                left.pi, right.pi,
                "{regime:?}: no switch across τ={} ± 1e-9",
                k.tau
            );
            for &s in &k.states {
                assert_ne!(
                    left.pi[s], right.pi[s],
                    "{regime:?}: state {s} does not switch at τ={}",
                    k.tau
                );
            }
            assert!(k.phi > 0.0, "{regime:?}: Φ = {} at τ={}", k.phi, k.tau);
        }
        // the tie: the gap vanishes at the kink (to the bisection width times the gap's slope)
        for k in &c.kinks {
            let s = solver.solve(&model.locus(k.tau), None).unwrap();
            assert!(
                s.gap < 1e-6,
                "{regime:?}: gap {} at the kink τ={}",
                s.gap,
                k.tau
            );
        }
    }
}

#[test]
fn tubes_cover_every_evaluated_point_with_exact_derivatives() {
    for regime in REGIMES {
        let c = ring(regime, 101);
        assert!(!c.tubes.is_empty());
        for t in &c.tubes {
            assert_eq!(t.coverage, 1.0, "{regime:?}: {t:?}");
            assert!(t.lower <= t.origin && t.origin <= t.upper);
            if t.regular_origin {
                assert!(
                    t.efficiency > 0.0 && t.efficiency <= 1.0 + 1e-9,
                    "{regime:?}: {t:?}"
                );
            }
        }
        // Tube₂ ⊆ Tube₁ (the curvature correction is ≥ 0)
        for pair in c.tubes.chunks(3) {
            let (first, second) = (&pair[0], &pair[2]);
            assert_eq!(
                (first.order.as_str(), second.order.as_str()),
                ("first", "second")
            );
            assert!(second.lower >= first.lower - 1e-12 && second.upper <= first.upper + 1e-12);
        }
    }
}
