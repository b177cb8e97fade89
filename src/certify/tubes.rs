//! Feasible tubes (Thms 4.5–4.6), their coverage and efficiency against the solved truth, and
//! the gap-safe regions (Def. 4.7, Lemma 4.6), all over the evaluation nodes of the walk.
//!
//! Radii are conservative inside a quadrature cell: between two nodes the integrand is taken at
//! the larger of its two end values (an upper Riemann sum), so a radius never rests on the
//! trapezoid rule's under-estimate on a concave stretch. Reported integrals (∫v per segment) use
//! the trapezoid rule plus its Lipschitz remainder ([`cumulative_upper`]).

/// Which integrand a tube uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Order {
    /// ∫v ≤ ε with the exact speed
    First,
    /// ∫v̄ ≤ ε with the Lemma 4.2 speed bound
    FirstBound,
    /// ∫v + ½|τ−τ0|∫κ ≤ ε
    Second,
}

impl Order {
    pub fn as_str(&self) -> &'static str {
        match self {
            Order::First => "first",
            Order::FirstBound => "first_bound",
            Order::Second => "second",
        }
    }
}

/// Composite trapezoid cumulative integral over the nodes.
pub fn cumulative(tau: &[f64], f: &[f64]) -> Vec<f64> {
    let mut c = vec![0.0; tau.len()];
    for j in 1..tau.len() {
        c[j] = c[j - 1] + 0.5 * (f[j - 1] + f[j]) * (tau[j] - tau[j - 1]);
    }
    c
}

/// Cumulative upper estimate of ∫f: per cell the trapezoid plus ¼·L·h², L = max(lip_a, lip_b).
/// If |f'| ≤ L on the cell, the trapezoid's error is at most L·h²/4 (the worst case is the tent
/// between the end values), so this never falls below ∫f; for f = v = ‖Q'‖∞, |v'| ≤ κ = ‖Q''‖∞.
/// The remainder is O(h²) per cell: relative excess ≈ h·κ/(4v) on the refined grid.
///
/// A cell flagged in `jump` (a kink bracket: the policy, hence v, jumps somewhere inside) is
/// charged max(f_a, f_b)·h instead, since the switch may sit anywhere in it.
pub fn cumulative_upper(tau: &[f64], f: &[f64], lip: &[f64], jump: &[bool]) -> Vec<f64> {
    let mut c = vec![0.0; tau.len()];
    for j in 1..tau.len() {
        let h = tau[j] - tau[j - 1];
        let inc = if jump[j] {
            f[j - 1].max(f[j]) * h
        } else {
            0.5 * (f[j - 1] + f[j]) * h + 0.25 * lip[j - 1].max(lip[j]) * h * h
        };
        c[j] = c[j - 1] + inc;
    }
    c
}

/// How far from node `o` (going `dir` = +1 or −1) the conservative integral stays ≤ ε, stopping
/// at `limit`. `kappa` is `Some` for the second-order tube.
pub fn reach(
    tau: &[f64],
    v: &[f64],
    kappa: Option<&[f64]>,
    o: usize,
    dir: i32,
    eps: f64,
    limit: f64,
) -> f64 {
    let n = tau.len();
    let t_o = tau[o];
    let (mut cv, mut ck) = (0.0f64, 0.0f64);
    let mut j = o;
    loop {
        let next = if dir > 0 {
            if j + 1 >= n {
                return limit_clip(tau[n - 1], limit, dir);
            }
            j + 1
        } else {
            if j == 0 {
                return limit_clip(tau[0], limit, dir);
            }
            j - 1
        };
        let (t0, t1) = (tau[j], tau[next]);
        if (dir > 0 && t0 >= limit) || (dir < 0 && t0 <= limit) {
            return limit;
        }
        let dt = (t1 - t0).abs();
        let d0 = (t0 - t_o).abs();
        let vmax = v[j].max(v[next]);
        let kmax = kappa.map_or(0.0, |k| k[j].max(k[next]));
        let f_end = cv + vmax * dt + 0.5 * (d0 + dt) * (ck + kmax * dt);
        if f_end > eps {
            // solve cv + vmax x + ½(d0 + x)(ck + kmax x) = eps for x ∈ [0, dt]
            let a = 0.5 * kmax;
            let b = vmax + 0.5 * ck + 0.5 * d0 * kmax;
            let c = cv + 0.5 * d0 * ck - eps;
            let x = if a > 0.0 {
                (-b + (b * b - 4.0 * a * c).max(0.0).sqrt()) / (2.0 * a)
            } else if b > 0.0 {
                -c / b
            } else {
                dt
            };
            let x = x.clamp(0.0, dt);
            let t = if dir > 0 { t0 + x } else { t0 - x };
            return limit_clip(t, limit, dir);
        }
        cv += vmax * dt;
        ck += kmax * dt;
        j = next;
    }
}

fn limit_clip(t: f64, limit: f64, dir: i32) -> f64 {
    if dir > 0 {
        t.min(limit)
    } else {
        t.max(limit)
    }
}

/// The largest interval around node `o` on which the solved deviation stays ≤ ε (linear
/// interpolation of the deviation at the first violating node).
pub fn true_extent(tau: &[f64], dev: &[f64], o: usize, eps: f64) -> (f64, f64) {
    let n = tau.len();
    let mut hi = tau[n - 1];
    for j in o + 1..n {
        if dev[j] > eps {
            let (d0, d1) = (dev[j - 1], dev[j]);
            let f = if d1 > d0 { (eps - d0) / (d1 - d0) } else { 0.0 };
            hi = tau[j - 1] + f.clamp(0.0, 1.0) * (tau[j] - tau[j - 1]);
            break;
        }
    }
    let mut lo = tau[0];
    for j in (0..o).rev() {
        if dev[j] > eps {
            let (d0, d1) = (dev[j + 1], dev[j]);
            let f = if d1 > d0 { (eps - d0) / (d1 - d0) } else { 0.0 };
            lo = tau[j + 1] - f.clamp(0.0, 1.0) * (tau[j + 1] - tau[j]);
            break;
        }
    }
    (lo, hi)
}

/// Fraction of nodes inside [lo, hi] whose solved deviation is ≤ ε.
pub fn coverage(tau: &[f64], dev: &[f64], lo: f64, hi: f64, eps: f64) -> f64 {
    let (mut inside, mut ok) = (0usize, 0usize);
    for (t, d) in tau.iter().zip(dev) {
        if *t >= lo && *t <= hi {
            inside += 1;
            if *d <= eps * (1.0 + 1e-9) + 1e-12 {
                ok += 1;
            }
        }
    }
    if inside == 0 {
        1.0
    } else {
        ok as f64 / inside as f64
    }
}

/// The verified Safe set: the connected run of nodes around `o` with deviation ≤ ε and gap ≥ ξ.
pub fn verified_safe(
    tau: &[f64],
    dev: &[f64],
    gap: &[f64],
    o: usize,
    eps: f64,
    xi: f64,
) -> Option<[f64; 2]> {
    if gap[o] < xi {
        return None;
    }
    let good = |j: usize| dev[j] <= eps && gap[j] >= xi;
    let mut hi = o;
    while hi + 1 < tau.len() && good(hi + 1) {
        hi += 1;
    }
    let mut lo = o;
    while lo > 0 && good(lo - 1) {
        lo -= 1;
    }
    Some([tau[lo], tau[hi]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_constant_speed_tube_has_radius_epsilon_over_speed() {
        let tau: Vec<f64> = (0..=100).map(|i| i as f64 / 100.0).collect();
        let v = vec![2.0; tau.len()];
        let hi = reach(&tau, &v, None, 50, 1, 0.3, 1.0);
        let lo = reach(&tau, &v, None, 50, -1, 0.3, 0.0);
        assert!((hi - 0.65).abs() < 1e-12, "{hi}");
        assert!((lo - 0.35).abs() < 1e-12, "{lo}");
    }

    #[test]
    fn the_second_order_tube_solves_its_quadratic() {
        // v = 0, κ = 1: ½ x · x = ε ⇒ x = √(2ε)
        let tau: Vec<f64> = (0..=1000).map(|i| i as f64 / 1000.0).collect();
        let v = vec![0.0; tau.len()];
        let k = vec![1.0; tau.len()];
        let hi = reach(&tau, &v, Some(&k), 0, 1, 0.02, 1.0);
        assert!((hi - 0.2).abs() < 1e-9, "{hi}");
    }

    #[test]
    fn a_tube_stops_at_its_limit() {
        let tau: Vec<f64> = (0..=10).map(|i| i as f64 / 10.0).collect();
        let v = vec![0.0; tau.len()];
        assert_eq!(reach(&tau, &v, None, 2, 1, 1.0, 0.55), 0.55);
        assert_eq!(reach(&tau, &v, None, 2, -1, 1.0, 0.1), 0.1);
    }

    #[test]
    fn the_true_extent_interpolates_the_first_violation() {
        let tau = [0.0, 1.0, 2.0, 3.0];
        let dev = [1.0, 0.0, 1.0, 3.0];
        assert_eq!(true_extent(&tau, &dev, 1, 0.5), (0.5, 1.5));
        assert_eq!(true_extent(&tau, &dev, 1, 2.0), (0.0, 2.5));
    }
}
