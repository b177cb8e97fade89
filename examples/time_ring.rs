//! Times the full certificate of the paper's ring regimes (n = 20, K = 101, default refine 16):
//! `cargo run --release --example time_ring`

use htsched::certify::{certify, ring_example, NoProgress, RingRegime};

fn main() {
    for regime in [RingRegime::Length, RingRegime::Curvature, RingRegime::Kink] {
        let p = ring_example(regime, 20, 101).expect("ring");
        let t = std::time::Instant::now();
        let c = certify(&p, &NoProgress).expect("certificate");
        println!(
            "{regime:?}: {:.3} s, nodes {}, solves {}, factorizations {}, kinks {}, PL {:.4}, Curv {:.4}, Φ {:.4}, theorem {:.4e}, resolvent {:.4}, ∫v {:.4}, true {:.4}, findings {}",
            t.elapsed().as_secs_f64(),
            c.meta.solver.nodes,
            c.meta.solver.solves,
            c.meta.solver.factorizations,
            c.summary.n_kinks,
            c.summary.pl,
            c.summary.curv,
            c.summary.phi,
            c.summary.theorem_bound,
            c.summary.resolvent_bound,
            c.summary.speed_integral,
            c.summary.true_drift,
            c.findings.len()
        );
    }
}
