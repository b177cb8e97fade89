//! Temporary stand-in for `dual_norm.rs` (owned by the certify-aux branch) with the same
//! interface, so the engine compiles before that branch is merged. Closed form ½‖ξ‖₁ for the
//! discrete metric (exact) and the valid surrogate ½·min(d_max,2)·‖ξ‖₁ otherwise.

use super::error::Result;
use super::input::Metric;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum W1Method {
    Exact,
    Surrogate,
}

impl W1Method {
    pub fn as_str(&self) -> &'static str {
        match self {
            W1Method::Exact => "exact",
            W1Method::Surrogate => "surrogate",
        }
    }
}

pub struct DualNorm {
    method: W1Method,
    factor: f64,
    metric: Metric,
    n: usize,
}

impl DualNorm {
    pub fn new(metric: &Metric, n_states: usize) -> Result<DualNorm> {
        let n = n_states;
        let d_max = match metric {
            Metric::Discrete => 1.0,
            Metric::Line => (n.saturating_sub(1)) as f64,
            Metric::Ring => (n / 2) as f64,
            Metric::Matrix(m) => m.iter().flatten().fold(0.0f64, |a, &b| a.max(b)),
        };
        let method = if matches!(metric, Metric::Discrete) {
            W1Method::Exact
        } else {
            W1Method::Surrogate
        };
        Ok(DualNorm {
            method,
            factor: 0.5 * d_max.min(2.0),
            metric: metric.clone(),
            n,
        })
    }

    pub fn method(&self) -> W1Method {
        self.method
    }

    pub fn norm(&self, xi: &[f64]) -> f64 {
        self.factor * xi.iter().map(|x| x.abs()).sum::<f64>()
    }

    pub fn norm_sparse(&self, _indices: &[usize], values: &[f64]) -> f64 {
        self.norm(values)
    }

    fn d(&self, i: usize, j: usize) -> f64 {
        match &self.metric {
            Metric::Discrete => 1.0,
            Metric::Line => (i as f64 - j as f64).abs(),
            Metric::Ring => {
                let k = i.abs_diff(j);
                k.min(self.n - k) as f64
            }
            Metric::Matrix(m) => m[i][j],
        }
    }

    pub fn lipschitz(&self, v: &[f64]) -> f64 {
        if matches!(self.metric, Metric::Discrete) {
            return oscillation(v);
        }
        let mut l = 0.0f64;
        for i in 0..v.len() {
            for j in 0..i {
                l = l.max((v[i] - v[j]).abs() / self.d(i, j));
            }
        }
        l
    }
}

pub fn oscillation(v: &[f64]) -> f64 {
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        });
    if v.is_empty() {
        0.0
    } else {
        hi - lo
    }
}
