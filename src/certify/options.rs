//! Resolved, validated certificate options (SPEC §2.1 `options`) and the directions of the
//! multi-parameter embedding (SPEC §2.4).

#![allow(non_snake_case)]

use super::error::{CertifyError, Result};
use super::input::PathInput;
use super::path::Model;

/// Options with every default filled in.
#[derive(Clone, Debug)]
pub struct Options {
    pub grid: usize,
    pub refine: usize,
    /// Why `refine` has its value (`"option"` or the default rule that chose it).
    pub refine_source: String,
    pub xi: f64,
    pub delta: f64,
    pub kink_window: f64,
    pub tube_epsilons: Vec<f64>,
    pub tube_origins: Vec<f64>,
    pub lipschitz_scale: Option<f64>,
    pub include_q: bool,
    pub cone_tolerance: f64,
}

/// Default `refine` by problem size: 16 sub-cells per cell (SPEC §2.1) while S ≤ 1000, fewer
/// above so that a large certificate stays within minutes; the certificate records which rule
/// applied. At S = 1000, A = 4, 11 knots, refine 16 costs 2.5 s against 1.4 s at refine 1.
pub fn default_refine(n_states: usize) -> (usize, &'static str) {
    if n_states <= 1000 {
        (16, "default (S ≤ 1000)")
    } else if n_states <= 5000 {
        (4, "default lowered for 1000 < S ≤ 5000")
    } else {
        (2, "default lowered for S > 5000")
    }
}

fn invalid(field: &str, message: String) -> CertifyError {
    CertifyError::InvalidInput {
        field: field.to_string(),
        message,
    }
}

fn positive(field: &str, x: f64) -> Result<f64> {
    if x.is_finite() && x > 0.0 {
        Ok(x)
    } else {
        Err(invalid(
            field,
            format!("must be a positive finite number, got {x}"),
        ))
    }
}

/// Validates the options (and directions) against the model.
pub fn resolve(input: &PathInput, model: &Model) -> Result<Options> {
    let o = &input.options;
    let grid = o.grid.unwrap_or(8);
    if !(1..=10_000).contains(&grid) {
        return Err(invalid(
            "options.grid",
            format!("grid must lie in 1..=10000, got {grid}"),
        ));
    }
    let (refine, refine_source) = match o.refine {
        Some(r) => {
            if !(1..=1024).contains(&r) {
                return Err(invalid(
                    "options.refine",
                    format!("refine must lie in 1..=1024, got {r}"),
                ));
            }
            (r, "option".to_string())
        }
        None => {
            let (r, why) = default_refine(model.n_states);
            (r, why.to_string())
        }
    };
    let xi = positive("options.xi", o.xi.unwrap_or(0.01))?;
    let delta = positive("options.delta", o.delta.unwrap_or(1e-3))?;
    let kink_window = positive("options.kink_window", o.kink_window.unwrap_or(0.01))?;
    let tube_epsilons = o.tube_epsilons.clone().unwrap_or_else(|| vec![0.1, 0.5]);
    if tube_epsilons.is_empty() {
        return Err(invalid(
            "options.tube_epsilons",
            "give at least one ε".into(),
        ));
    }
    for (i, &e) in tube_epsilons.iter().enumerate() {
        positive(&format!("options.tube_epsilons[{i}]"), e)?;
    }
    let tube_origins = match &o.tube_origins {
        Some(v) => {
            for (i, &t) in v.iter().enumerate() {
                if !(t.is_finite() && t >= model.tau_min() && t <= model.tau_max()) {
                    return Err(invalid(
                        &format!("options.tube_origins[{i}]"),
                        format!(
                            "origin τ={t} lies outside the path [{}, {}]",
                            model.tau_min(),
                            model.tau_max()
                        ),
                    ));
                }
            }
            let mut v = v.clone();
            v.sort_by(f64::total_cmp);
            v.dedup();
            v
        }
        None => model.taus.clone(),
    };
    let lipschitz_scale = match o.lipschitz_scale {
        Some(l) => Some(positive("options.lipschitz_scale", l)?),
        None => None,
    };
    let cone_tolerance = match o.cone_tolerance {
        Some(t) => positive("options.cone_tolerance", t)?,
        None => xi,
    };
    if let Some(dirs) = &o.directions {
        validate_directions(dirs, model)?;
    }
    Ok(Options {
        grid,
        refine,
        refine_source,
        xi,
        delta,
        kink_window,
        tube_epsilons,
        tube_origins,
        lipschitz_scale,
        include_q: o.include_q,
        cone_tolerance,
    })
}

fn validate_directions(dirs: &[super::input::DirectionInput], model: &Model) -> Result<()> {
    let (S, A) = (model.n_states, model.n_actions);
    if dirs.is_empty() {
        return Err(invalid(
            "options.directions",
            "give at least one direction or omit the field".into(),
        ));
    }
    for (d, dir) in dirs.iter().enumerate() {
        let base = format!("options.directions[{d}]");
        let t = dir.at_tau;
        if !(t.is_finite() && t >= model.tau_min() && t <= model.tau_max()) {
            return Err(invalid(
                &format!("{base}.at_tau"),
                format!("τ={t} lies outside the path"),
            ));
        }
        if t != dirs[0].at_tau {
            return Err(invalid(
                &format!("{base}.at_tau"),
                format!(
                    "all directions share one base point: τ={t} differs from τ={}",
                    dirs[0].at_tau
                ),
            ));
        }
        if dir.d_rewards.len() != S || dir.d_rewards.iter().any(|r| r.len() != A) {
            return Err(invalid(
                &format!("{base}.d_rewards"),
                format!("must be S×A = {S}×{A}"),
            ));
        }
        for (s, row) in dir.d_rewards.iter().enumerate() {
            for (a, &x) in row.iter().enumerate() {
                if !x.is_finite() {
                    return Err(invalid(
                        &format!("{base}.d_rewards[{s}][{a}]"),
                        format!("state {s}, action {a}: must be finite, got {x}"),
                    ));
                }
            }
        }
        if dir.d_transitions.len() != S {
            return Err(invalid(
                &format!("{base}.d_transitions"),
                format!("must be S×A×S with S = {S}"),
            ));
        }
        for (s, per_a) in dir.d_transitions.iter().enumerate() {
            if per_a.len() != A {
                return Err(invalid(
                    &format!("{base}.d_transitions[{s}]"),
                    format!("state {s}: expected {A} actions, got {}", per_a.len()),
                ));
            }
            for (a, row) in per_a.iter().enumerate() {
                let f = format!("{base}.d_transitions[{s}][{a}]");
                if row.len() != S {
                    return Err(invalid(
                        &f,
                        format!("state {s}, action {a}: row must have {S} entries"),
                    ));
                }
                if let Some(x) = row.iter().find(|x| !x.is_finite()) {
                    return Err(invalid(
                        &f,
                        format!("state {s}, action {a}: entries must be finite, got {x}"),
                    ));
                }
                let sum: f64 = row.iter().sum();
                if sum.abs() > super::path::ROW_SUM_TOL {
                    return Err(invalid(
                        &f,
                        format!(
                            "state {s}, action {a}: a direction's rows must sum to 0, got {sum}"
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}
