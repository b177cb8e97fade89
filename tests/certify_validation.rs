//! Validation refuses bad inputs with a message and field naming τ (knot), state, action.

use htsched::certify::input::{Metric, PathSpec, TransitionsInput};
use htsched::certify::testing::{random_dense_path, random_sparse_ring_path};
use htsched::certify::{validate, CertifyError, PathInput};

fn knots(p: &mut PathInput) -> &mut Vec<htsched::certify::KnotInput> {
    match &mut p.path {
        PathSpec::Knots { knots, .. } | PathSpec::Samples { knots } => knots,
    }
}

fn dense(p: &mut PathInput, k: usize) -> &mut Vec<Vec<Vec<f64>>> {
    match &mut knots(p)[k].transitions {
        TransitionsInput::Dense(d) => d,
        TransitionsInput::Sparse(_) => panic!("dense expected"),
    }
}

fn refused(p: &PathInput) -> (String, String) {
    match validate(p) {
        Err(CertifyError::InvalidInput { field, message }) => (field, message),
        other => panic!("expected InvalidInput, got {other:?}"),
    }
}

fn base() -> PathInput {
    random_dense_path(7, 4, 3, 3)
}

#[test]
fn the_base_path_is_valid() {
    validate(&base()).unwrap();
}

#[test]
fn a_non_stochastic_row_names_its_knot_state_and_action() {
    let mut p = base();
    dense(&mut p, 1)[2][1][0] += 0.01;
    let (field, msg) = refused(&p);
    assert_eq!(field, "path.knots[1].transitions[2][1]");
    assert!(
        msg.contains("knot 1")
            && msg.contains("τ=0.5")
            && msg.contains("state 2")
            && msg.contains("action 1"),
        "{msg}"
    );
    assert!(msg.contains("sum"), "{msg}");
}

#[test]
fn a_negative_probability_is_refused() {
    let mut p = base();
    dense(&mut p, 0)[3][0] = vec![0.5, -0.1, 0.6, 0.0];
    let (field, msg) = refused(&p);
    assert_eq!(field, "path.knots[0].transitions[3][0]");
    assert!(msg.contains("negative"), "{msg}");
}

#[test]
fn a_nan_reward_is_refused() {
    let mut p = base();
    knots(&mut p)[2].rewards[1][2] = f64::NAN;
    let (field, msg) = refused(&p);
    assert_eq!(field, "path.knots[2].rewards[1][2]");
    assert!(msg.contains("finite") && msg.contains("τ=1"), "{msg}");
}

#[test]
fn wrong_shapes_are_refused() {
    let mut p = base();
    knots(&mut p)[1].rewards[0].pop();
    assert_eq!(refused(&p).0, "path.knots[1].rewards[0]");
    let mut p = base();
    dense(&mut p, 2)[1].pop();
    assert_eq!(refused(&p).0, "path.knots[2].transitions[1]");
    let mut p = base();
    dense(&mut p, 0)[0][0].push(0.0);
    assert_eq!(refused(&p).0, "path.knots[0].transitions[0][0]");
    let mut p = base();
    p.n_states = 5;
    assert_eq!(refused(&p).0, "path.knots[0].rewards");
}

#[test]
fn gamma_outside_the_open_unit_interval_is_refused() {
    for g in [0.0, 1.0, -0.5, 1.5, f64::NAN] {
        let mut p = base();
        p.gamma = g;
        assert_eq!(refused(&p).0, "gamma", "γ={g}");
    }
}

#[test]
fn tau_must_increase_strictly() {
    let mut p = base();
    knots(&mut p)[2].tau = 0.5;
    let (field, msg) = refused(&p);
    assert_eq!(field, "path.knots[2].tau");
    assert!(msg.contains("strictly increasing"), "{msg}");
    let mut p = base();
    knots(&mut p).truncate(1);
    assert_eq!(refused(&p).0, "path.knots");
}

#[test]
fn an_asymmetric_metric_is_refused() {
    let mut p = base();
    let mut m = vec![vec![1.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 0.0;
    }
    m[1][3] = 2.0;
    p.metric = Metric::Matrix(m.clone());
    let (field, msg) = refused(&p);
    assert_eq!(field, "metric.matrix[3][1]");
    assert!(msg.contains("symmetric"), "{msg}");
    m[1][3] = 1.0;
    m[2][2] = 0.5;
    p.metric = Metric::Matrix(m.clone());
    assert_eq!(refused(&p).0, "metric.matrix[2][2]");
    m[2][2] = 0.0;
    m[0][1] = 0.0;
    m[1][0] = 0.0;
    p.metric = Metric::Matrix(m);
    assert!(refused(&p).1.contains("positive"));
}

#[test]
fn sparse_indices_must_be_in_range_and_unique() {
    let mut p = random_sparse_ring_path(1, 12, 3, 2);
    if let TransitionsInput::Sparse(rows) = &mut knots(&mut p)[1].transitions {
        rows[4][2][0].0 = 12;
    }
    let (field, msg) = refused(&p);
    assert_eq!(field, "path.knots[1].transitions[4][2]");
    assert!(msg.contains("out of range"), "{msg}");
    let mut p = random_sparse_ring_path(1, 12, 3, 2);
    if let TransitionsInput::Sparse(rows) = &mut knots(&mut p)[0].transitions {
        let j = rows[5][1][0].0;
        rows[5][1][1].0 = j;
    }
    assert!(refused(&p).1.contains("twice"));
}

#[test]
fn options_out_of_range_are_refused() {
    let mut p = base();
    p.options.grid = Some(0);
    assert_eq!(refused(&p).0, "options.grid");
    let mut p = base();
    p.options.xi = Some(-1.0);
    assert_eq!(refused(&p).0, "options.xi");
    let mut p = base();
    p.options.tube_epsilons = Some(vec![0.1, f64::INFINITY]);
    assert_eq!(refused(&p).0, "options.tube_epsilons[1]");
    let mut p = base();
    p.options.tube_origins = Some(vec![2.0]);
    assert_eq!(refused(&p).0, "options.tube_origins[0]");
}

#[test]
fn directions_need_zero_row_sums_and_the_right_shapes() {
    use htsched::certify::DirectionInput;
    let mut p = base();
    let mut d = DirectionInput {
        name: "x".into(),
        at_tau: 0.5,
        d_rewards: vec![vec![0.0; 3]; 4],
        d_transitions: vec![vec![vec![0.0; 4]; 3]; 4],
    };
    d.d_transitions[2][1][0] = 0.1;
    p.options.directions = Some(vec![d.clone()]);
    let (field, msg) = refused(&p);
    assert_eq!(field, "options.directions[0].d_transitions[2][1]");
    assert!(msg.contains("sum to 0"), "{msg}");
    d.d_transitions[2][1][0] = 0.0;
    d.d_rewards.pop();
    p.options.directions = Some(vec![d]);
    assert_eq!(refused(&p).0, "options.directions[0].d_rewards");
}
