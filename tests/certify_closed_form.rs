//! The engine against hand-derived values on 2-state, 2-action paths with self-loops, where
//! V*(s) = max_a r(s,a)/(1−γ) and Q*(s,a) = r(s,a) + γV*(s) in closed form.

#![allow(clippy::needless_range_loop)]

use htsched::certify::{
    certify, Certificate, CertifyOptions, Interpolation, KnotInput, Metric, NoProgress, PathInput,
    PathSpec, TransitionsInput,
};

const G: f64 = 0.9;

fn self_loops() -> TransitionsInput {
    TransitionsInput::Dense(vec![
        vec![vec![1.0, 0.0], vec![1.0, 0.0]],
        vec![vec![0.0, 1.0], vec![0.0, 1.0]],
    ])
}

fn path(
    rewards: &[(f64, [[f64; 2]; 2])],
    interpolation: Interpolation,
    options: CertifyOptions,
) -> PathInput {
    PathInput {
        gamma: G,
        n_states: 2,
        n_actions: 2,
        metric: Metric::Discrete,
        path: PathSpec::Knots {
            knots: rewards
                .iter()
                .map(|(tau, r)| KnotInput {
                    tau: *tau,
                    rewards: r.iter().map(|row| row.to_vec()).collect(),
                    transitions: self_loops(),
                })
                .collect(),
            interpolation,
        },
        options,
    }
}

/// r_0 = [[1,0],[0,2]], r_1 = [[2,½],[½,1]]: action 0 best in state 0 (gap 1+τ/2), action 1 in
/// state 1 (gap 2−3τ/2); no switch.
const R0: [[f64; 2]; 2] = [[1.0, 0.0], [0.0, 2.0]];
const R1: [[f64; 2]; 2] = [[2.0, 0.5], [0.5, 1.0]];

fn q_exact(tau: f64) -> [[f64; 2]; 2] {
    let v0 = (1.0 + tau) / (1.0 - G);
    let v1 = (2.0 - tau) / (1.0 - G);
    [[v0, 0.5 * tau + G * v0], [0.5 * tau + G * v1, v1]]
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

fn run(p: &PathInput) -> Certificate {
    certify(p, &NoProgress).expect("certificate")
}

#[test]
fn a_linear_self_loop_path_matches_its_closed_form() {
    let opts = CertifyOptions {
        include_q: true,
        grid: Some(4),
        refine: Some(4),
        ..Default::default()
    };
    let c = run(&path(&[(0.0, R0), (1.0, R1)], Interpolation::Linear, opts));
    assert_eq!(c.points.len(), 5);
    let q = c.q.as_ref().expect("include_q");
    for (p, qp) in c.points.iter().zip(q) {
        let e = q_exact(p.tau);
        for s in 0..2 {
            for a in 0..2 {
                assert!(
                    close(qp[s][a], e[s][a], 1e-12),
                    "Q at τ={} ({s},{a}): {} vs {}",
                    p.tau,
                    qp[s][a],
                    e[s][a]
                );
            }
        }
        // Q' = [[1/(1−γ), ½+γ/(1−γ)], [½−γ/(1−γ), −1/(1−γ)]] ⇒ v = 10, κ = 0
        assert!(close(p.speed, 10.0, 1e-10), "speed {}", p.speed);
        assert!(p.curvature.abs() < 1e-9, "curvature {}", p.curvature);
        let gap = (1.0 + 0.5 * p.tau).min(2.0 - 1.5 * p.tau);
        assert!(close(p.gap, gap, 1e-10), "gap {} vs {gap}", p.gap);
        // P does not move: both speed bounds are ‖r'‖∞/(1−γ) = 10
        assert!(close(p.speed_bound_resolvent, 10.0, 1e-12));
        assert!(close(p.speed_bound_lemma, 10.0, 1e-12));
    }
    let s = &c.summary;
    assert!(close(s.pl, 1.0, 1e-12), "PL {}", s.pl);
    assert_eq!(s.curv, 0.0);
    assert_eq!(s.n_kinks, 0);
    assert_eq!(s.phi, 0.0);
    assert!(
        close(s.theorem_bound, 1.0 / 0.01, 1e-12),
        "bound {}",
        s.theorem_bound
    );
    assert!(close(s.resolvent_bound, 10.0, 1e-12));
    assert!(close(s.speed_integral, 10.0, 1e-10));
    assert!(close(s.true_drift, 10.0, 1e-10));
    // L_s = sup max(Lip, ½osc) of V* = |2τ−1|/(1−γ) at the ends: 10
    assert!(close(c.meta.lipschitz_scale, 10.0, 1e-10));
    assert_eq!(s.regular_fraction, 1.0);
    assert!(c.findings.is_empty(), "{:?}", c.findings);
    // first-order tube from τ0 = 0 with ε = 0.5: v = 10 ⇒ radius 0.05
    let t = c
        .tubes
        .iter()
        .find(|t| t.origin == 0.0 && t.epsilon == 0.5 && t.order == "first")
        .unwrap();
    assert!(close(t.upper, 0.05, 1e-9) && t.lower == 0.0, "{t:?}");
    assert_eq!(t.coverage, 1.0);
    assert!(close(t.efficiency, 1.0, 1e-9), "{}", t.efficiency);
    // gap-safe at τ0 = 0: g = 1, ξ = 0.01 ⇒ ε* = min(0.5, 0.495) = 0.495, radius 0.0495
    let gs = c
        .gap_safe
        .iter()
        .find(|g| g.origin == 0.0 && g.epsilon == 0.5)
        .unwrap();
    let [lo, hi] = gs.certified.unwrap();
    assert!(lo == 0.0 && close(hi, 0.0495, 1e-9), "{gs:?}");
}

#[test]
fn a_smoothstep_self_loop_path_has_the_closed_form_speed_and_curvature() {
    let opts = CertifyOptions {
        grid: Some(8),
        refine: Some(8),
        ..Default::default()
    };
    let c = run(&path(
        &[(0.0, R0), (1.0, R1)],
        Interpolation::Smoothstep,
        opts,
    ));
    for p in &c.points {
        let u = p.tau;
        assert!(
            close(p.speed, 6.0 * u * (1.0 - u) * 10.0, 1e-9),
            "speed at {u}: {}",
            p.speed
        );
        assert!(
            close(p.curvature, (6.0 - 12.0 * u).abs() * 10.0, 1e-9),
            "κ at {u}: {}",
            p.curvature
        );
    }
    let s = &c.summary;
    // PL = ‖Δr‖∞ ∫w' = 1; Curv = ‖Δr‖∞ ∫|w''| = 3
    assert!(close(s.pl, 1.0, 1e-12));
    assert!(close(s.curv, 3.0, 1e-12), "Curv {}", s.curv);
    assert!(close(s.theorem_bound, 1.0 / 0.01 + 3.0 / 0.001, 1e-12));
    assert!(close(s.true_drift, 10.0, 1e-10));
    // ∫v = 10 exactly; the reported upper estimate (trapezoid + ¼κh² per cell, h = 1/64,
    // κ ≤ 60) lies in [10, 10 + 64·15/64²]
    assert!(
        s.speed_integral >= 10.0 && s.speed_integral <= 10.0 + 15.0 / 64.0,
        "{}",
        s.speed_integral
    );
}

#[test]
fn a_linear_path_with_an_interior_knot_has_the_jump_as_its_curvature() {
    // Δr_0 = R1−R0 over Δτ = ½, Δr_1 = R2−R1 over ½: jump ‖2(R2−R1) − 2(R1−R0)‖∞
    let r2 = [[2.5, 0.0], [0.0, 1.5]];
    let c = run(&path(
        &[(0.0, R0), (0.5, R1), (1.0, r2)],
        Interpolation::Linear,
        CertifyOptions::default(),
    ));
    let mut jump = 0.0f64;
    for s in 0..2 {
        for a in 0..2 {
            jump = jump.max((2.0 * (r2[s][a] - R1[s][a]) - 2.0 * (R1[s][a] - R0[s][a])).abs());
        }
    }
    assert!(
        close(c.summary.curv, jump, 1e-12),
        "{} vs {jump}",
        c.summary.curv
    );
    // each segment alone is linear: no curvature inside it
    assert_eq!(c.segments[0].curv, 0.0);
    assert_eq!(c.segments[1].curv, 0.0);
    assert!(close(c.prefixes[1].curv, jump, 1e-12));
}

#[test]
fn a_switch_is_located_where_the_closed_form_gaps_cross() {
    // state 0: action 0 gains 1 − 2τ over action 1, so π* switches at τ = ½ (states stay apart)
    let r0 = [[1.0, 0.0], [0.0, 1.0]];
    let r1 = [[0.0, 1.0], [0.0, 1.0]];
    let c = run(&path(
        &[(0.0, r0), (1.0, r1)],
        Interpolation::Linear,
        CertifyOptions::default(),
    ));
    assert_eq!(c.kinks.len(), 1, "{:?}", c.kinks);
    let k = &c.kinks[0];
    assert!((k.tau - 0.5).abs() <= 1e-9, "kink at {}", k.tau);
    assert_eq!(k.states, vec![0]);
    assert_eq!((k.from_action, k.to_action), (0, 1));
    // g = |1 − 2τ| near the kink; Φ = ∫ 1/max(g, δ) over [½−ε, ½+ε], ε = 0.01, δ = 1e-3
    let (eps, delta) = (0.01f64, 1e-3f64);
    let exact = 1.0 + (2.0 * eps / delta).ln();
    assert!(close(k.phi, exact, 0.05), "Φ {} vs {exact}", k.phi);
    assert!(k.phi > 0.0);
    // the regular region excludes |1−2τ| < ξ: [0, ½−ξ/2] ∪ [½+ξ/2, 1]
    assert_eq!(c.regular_intervals.len(), 2, "{:?}", c.regular_intervals);
    assert!((c.regular_intervals[0][1] - 0.495).abs() < 1e-8);
    assert!((c.regular_intervals[1][0] - 0.505).abs() < 1e-8);
    assert!(c.findings.is_empty(), "{:?}", c.findings);
}

#[test]
fn the_ellipsoid_and_cone_of_reward_directions_match_their_closed_form() {
    use htsched::certify::DirectionInput;
    // θ = rewards of (0,0), (1,1), (0,1). With self-loops and π* = (0, 1):
    // ∂Q/∂r(0,0) = 10·e(0,0) + 9·e(0,1); ∂Q/∂r(1,1) = 10·e(1,1) + 9·e(1,0); ∂Q/∂r(0,1) = e(0,1).
    let dir = |name: &str, s: usize, a: usize| {
        let mut d_rewards = vec![vec![0.0; 2]; 2];
        d_rewards[s][a] = 1.0;
        DirectionInput {
            name: name.into(),
            at_tau: 0.5,
            d_rewards,
            d_transitions: vec![vec![vec![0.0; 2]; 2]; 2],
        }
    };
    let opts = CertifyOptions {
        directions: Some(vec![dir("r00", 0, 0), dir("r11", 1, 1), dir("r01", 0, 1)]),
        cone_tolerance: Some(10.0),
        ..Default::default()
    };
    let c = run(&path(&[(0.0, R0), (1.0, R1)], Interpolation::Linear, opts));
    let e = c.ellipsoid.as_ref().expect("ellipsoid");
    let g_exact = [[181.0, 0.0, 9.0], [0.0, 181.0, 0.0], [9.0, 0.0, 1.0]];
    for i in 0..3 {
        for j in 0..3 {
            assert!(
                close(e.g[i][j], g_exact[i][j], 1e-10),
                "G[{i}][{j}] = {}",
                e.g[i][j]
            );
        }
    }
    // eigenvalues of [[181, 9], [9, 1]] and 181
    let (tr, det) = (182.0f64, 181.0 - 81.0);
    let disc = (tr * tr / 4.0 - det).sqrt();
    let mut expect = [tr / 2.0 - disc, 181.0, tr / 2.0 + disc];
    expect.sort_by(f64::total_cmp);
    for (l, x) in e.eigenvalues.iter().zip(expect) {
        assert!(close(*l, x, 1e-10), "λ {l} vs {x}");
    }
    for (r, l) in e.radii.iter().zip(&e.eigenvalues) {
        assert!(close(*r, 0.1 / l.sqrt(), 1e-12));
    }
    assert!(close(e.trace_exact, 363.0, 1e-10));
    // ‖Jz‖² = 181 + 181 + 1 + 2·9·z₀z₂: the Hutchinson mean is within 18 of 363
    assert!(
        (e.trace_hutchinson - 363.0).abs() <= 18.0,
        "{}",
        e.trace_hutchinson
    );
    let cone = c.cone.as_ref().expect("cone");
    assert_eq!(cone.active.len(), 2);
    let ok: Vec<(String, bool)> = cone
        .feasible
        .iter()
        .map(|f| (f.direction.clone(), f.ok))
        .collect();
    assert_eq!(
        ok,
        vec![
            ("r00".into(), true),
            ("r11".into(), true),
            ("r01".into(), false)
        ]
    );
}

#[test]
fn the_input_digest_follows_the_documented_encoding() {
    use sha2::{Digest, Sha256};
    let p = path(
        &[(0.0, R0), (1.0, R1)],
        Interpolation::Linear,
        CertifyOptions::default(),
    );
    // engine::input_digest's doc comment, byte by byte
    let mut bytes = b"htsched-input/2\n".to_vec();
    bytes.extend_from_slice(
        concat!(
            r#"{"gamma":0.9,"n_states":2,"n_actions":2,"metric":"discrete","#,
            r#""options":{"grid":null,"refine":null,"xi":null,"delta":null,"kink_window":null,"#,
            r#""tube_epsilons":null,"tube_origins":null,"lipschitz_scale":null,"directions":null,"#,
            r#""include_q":false},"path":{"kind":"knots","interpolation":"linear","taus":[0.0,1.0]}}"#,
            "\n"
        )
        .as_bytes(),
    );
    for r in [R0, R1] {
        for x in r.iter().flatten() {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
        bytes.push(b'D');
        for x in [1.0f64, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0] {
            bytes.extend_from_slice(&x.to_le_bytes());
        }
    }
    let expect: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    assert_eq!(htsched::certify::engine::input_digest(&p), expect);
    assert_eq!(run(&p).meta.input_sha256, expect);
}

#[test]
fn the_input_digest_ignores_json_spelling_and_sees_every_number() {
    let digest = |text: &str| {
        let p: PathInput = serde_json::from_str(text).expect("valid input");
        htsched::certify::engine::input_digest(&p)
    };
    let a = r#"{"gamma":0.9,"n_states":2,"n_actions":1,"path":{"kind":"knots","knots":[
        {"tau":0,"rewards":[[1],[0]],"transitions":[[[0.5,0.5]],[[0,1]]]},
        {"tau":1,"rewards":[[2],[1]],"transitions":[[[0.5,0.5]],[[1,0]]]}]}}"#;
    let b = r#"{ "n_actions": 1, "path": { "knots": [
        { "transitions": [[[5e-1, 0.50]], [[0.0, 1.0]]], "rewards": [[1.0], [0.0]], "tau": 0.0 },
        { "tau": 1e0, "rewards": [[2.0], [1.0]], "transitions": [[[0.5, 0.5]], [[1.0, 0.0]]] } ],
        "kind": "knots" }, "gamma": 9e-1, "n_states": 2 }"#;
    let c = a.replace("[[2],[1]]", "[[2],[1.0000000000000002]]");
    assert_eq!(digest(a), digest(b));
    assert_ne!(digest(a), digest(&c));
}
