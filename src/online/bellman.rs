//! The drift of the action values, not of the rewards (docs/tracking.md, "The Bellman
//! magnitude"): what a tabular Q-learner tracks is Q, and Q moves by its rewards' drift carried
//! through the Bellman operator — more than the rewards do when the drift is coherent across
//! states, the more so the longer the horizon 1/(1 − γ).
//!
//! Per window W (the recent R and the old O) the transitions give an empirical model: each key's
//! mean reward r̄_k and its next-state frequencies P̂(s'|k). Both windows' models are evaluated
//! under one policy, the actions' frequencies μ(a|s) over both windows, so that ΔQ is the
//! world's change and not the learner's own change of behaviour. The action values solve
//!
//!   Q_W = r̄_W + γ·P̂_W·V_W,   V_W(s) = Σ_a μ_W(a|s)·Q_W(s, a),
//!
//! where a next state with no transition of its own in W is valued at the visit-weighted mean of
//! V_W (every row of the operator stays stochastic, so shifting all rewards by b shifts Q by
//! b/(1 − γ) exactly and leaves every difference alone). The key's change is ΔQ_k = Q_R − Q_O.
//!
//! Its noise. Each key's empirical backup r̄ + γ·P̂·V has the per-sample variance of the
//! TD target, σ²_y = s²_r + γ²·Var_{P̂(·|k)} V (reward and next value taken as uncorrelated:
//! the windows keep no reward per next state), so Q̂ = Q + M·ε with M = (I − γ·P̂_μ)⁻¹ and
//! Var ε_j = σ²_y,j/n_j. The expected square that noise adds to ΔQ_k, Σ_j M²_kj·σ²_y,j/n_j over
//! both windows, is estimated without forming M: for random signs ξ,
//! E[(M·(ξ∘u))_k²] = Σ_j M²_kj·u_j² (Hutchinson), averaged over `PROBES` sign vectors drawn
//! from (seed, tick), so the result does not depend on how the stream was cut into batches.
//!
//! Then, over the eligible keys with visit weights w = n_R + n_O and n̄ = w/2,
//!
//!   ρ_Q = max(0, Σ_k w_k·(ΔQ_k² − N_k)/n̄_k²) / Σ_k w_k·σ²_y,k
//!
//! is (drift of Q per visit)² over the TD target's noise per sample: the quantity the tracking
//! gain (4ρ)^{1/3} is about, in the units the learner's step acts on. It has no units (rewards
//! ×c scale numerator and denominator by c²). With γ = 0 it is the rewards' ρ.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rustc_hash::FxHashMap;

use crate::online::window::{KeyStats, ModelView};

/// Sign vectors of the noise estimate (its relative spread is about √(2/PROBES) per key, and
/// pooling over keys averages it further).
pub const PROBES: usize = 8;
/// Larger models are not solved (the magnitude then comes from the windows' ρ): the solve costs
/// about pairs × iterations × (1 + PROBES) multiply-adds per window and tick.
pub const MAX_PAIRS: usize = 8192;
/// Iterations stop when the largest change is below this share of the largest value (which
/// leaves an error of at most TOLERANCE·γ/(1 − γ) of it: 1 % at γ = 0.99, a third of that in
/// the gain's cube root), or at `MAX_ITERATIONS` (γ = 0.99 needs about 900).
const TOLERANCE: f64 = 1e-4;
const MAX_ITERATIONS: usize = 1000;
/// Below this (against the targets' squared level) the targets count as deterministic.
const DETERMINISTIC: f64 = 1e-12;

/// One window's empirical model in dense form.
struct Model {
    /// Per key slot: its dense index, or `ABSENT` when the key has no transition in the window.
    dense: Vec<u32>,
    /// Per dense key: visits, mean reward, reward variance (unbiased, 0 below two visits).
    n: Vec<f64>,
    mean: Vec<f64>,
    var: Vec<f64>,
    /// Per dense key, its visits in both windows: the weight of the policy both windows'
    /// models are evaluated under.
    weight: Vec<f64>,
    /// Per dense key, its state's dense index.
    state: Vec<u32>,
    /// Per dense state: Σ weight over its keys.
    state_n: Vec<f64>,
    /// Next states per dense key, as a CSR list of (dense state or `ABSENT`, frequency).
    row_start: Vec<usize>,
    next: Vec<(u32, f64)>,
    /// Σ weight over all keys.
    total: f64,
}

const ABSENT: u32 = u32::MAX;

impl Model {
    fn build(view: &ModelView, w: usize) -> Model {
        let mut dense = vec![ABSENT; view.keys.len()];
        let (mut n, mut mean, mut var, mut state) = (vec![], vec![], vec![], vec![]);
        let mut weight = vec![];
        let mut states: FxHashMap<u64, u32> = FxHashMap::default();
        let mut state_n: Vec<f64> = vec![];
        for (slot, k) in view.keys.iter().enumerate() {
            let Some(k) = k else { continue };
            let c = k.n[w] as f64;
            if c == 0.0 {
                continue;
            }
            dense[slot] = n.len() as u32;
            let m = k.sum_r[w] / c;
            n.push(c);
            mean.push(m);
            var.push(if c >= 2.0 {
                ((k.sum_rr[w] - k.sum_r[w] * m) / (c - 1.0)).max(0.0)
            } else {
                0.0
            });
            let next_id = states.len() as u32;
            let s = *states.entry(k.key >> 32).or_insert(next_id);
            if s as usize == state_n.len() {
                state_n.push(0.0);
            }
            let both = (k.n[0] + k.n[1]) as f64;
            state_n[s as usize] += both;
            weight.push(both);
            state.push(s);
        }
        // Next states, grouped by key (counting sort on the dense key).
        let mut count = vec![0usize; n.len() + 1];
        for p in &view.pairs {
            if p.c[w] > 0 && dense[p.key_slot as usize] != ABSENT {
                count[dense[p.key_slot as usize] as usize + 1] += 1;
            }
        }
        for i in 0..n.len() {
            count[i + 1] += count[i];
        }
        let row_start = count.clone();
        let mut fill = count;
        let mut next = vec![(ABSENT, 0.0); row_start[n.len()]];
        for p in &view.pairs {
            let k = dense[p.key_slot as usize];
            if p.c[w] == 0 || k == ABSENT {
                continue;
            }
            let target = states.get(&p.next).copied().unwrap_or(ABSENT);
            next[fill[k as usize]] = (target, p.c[w] as f64 / n[k as usize]);
            fill[k as usize] += 1;
        }
        let total = weight.iter().sum();
        Model {
            dense,
            n,
            mean,
            var,
            weight,
            state,
            state_n,
            row_start,
            next,
            total,
        }
    }

    fn keys(&self) -> usize {
        self.n.len()
    }

    /// V(s) = Σ_a μ(a|s)·x(s, a) for `cols` right-hand sides at once, and the visit-weighted
    /// mean V̄ (the value of a next state without transitions of its own).
    fn values(&self, x: &[f64], cols: usize, v: &mut [f64], vbar: &mut [f64]) {
        v.fill(0.0);
        vbar.fill(0.0);
        for k in 0..self.keys() {
            let s = self.state[k] as usize;
            let (ws, wt) = (
                self.weight[k] / self.state_n[s],
                self.weight[k] / self.total,
            );
            for j in 0..cols {
                v[s * cols + j] += ws * x[k * cols + j];
                vbar[j] += wt * x[k * cols + j];
            }
        }
    }

    /// x = b + γ·P̂·V(x) for `cols` right-hand sides (key-major, `cols` values per key), by
    /// fixed-point iteration from x = b (a γ-contraction in the sup norm). Returns x and the
    /// values V(x) per state followed by V̄ (`cols` each).
    fn solve(&self, b: &[f64], cols: usize, gamma: f64) -> (Vec<f64>, Vec<f64>) {
        let mut x = b.to_vec();
        let mut v = vec![0.0; self.state_n.len() * cols];
        let mut vbar = vec![0.0; cols];
        let mut acc = vec![0.0; cols];
        for _ in 0..MAX_ITERATIONS {
            self.values(&x, cols, &mut v, &mut vbar);
            let (mut change, mut size) = (0.0f64, 0.0f64);
            for k in 0..self.keys() {
                acc.fill(0.0);
                for &(t, p) in &self.next[self.row_start[k]..self.row_start[k + 1]] {
                    let vt = if t == ABSENT {
                        &vbar[..]
                    } else {
                        &v[t as usize * cols..(t as usize + 1) * cols]
                    };
                    for j in 0..cols {
                        acc[j] += p * vt[j];
                    }
                }
                for j in 0..cols {
                    let new = b[k * cols + j] + gamma * acc[j];
                    change = change.max((new - x[k * cols + j]).abs());
                    size = size.max(new.abs());
                    x[k * cols + j] = new;
                }
            }
            if change <= TOLERANCE * size {
                break;
            }
        }
        self.values(&x, cols, &mut v, &mut vbar);
        (x, [v, vbar].concat())
    }
}

/// ρ_Q at one tick, with the upper end of what the data allow.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QReading {
    /// The estimate, max(0, X)/D (X the excess Σ w·(ΔQ² − N)/n̄², D = Σ w·σ²_y).
    pub ratio: f64,
    /// (max(0, X) + `UPPER_SDS`·sd X)/D: the largest drift the windows cannot rule out, with sd X
    /// the null spread of X, √(Σ 2·(w·N/n̄²)²) (each ΔQ_k² of a still world being N_k·χ²₁).
    pub upper: f64,
}

/// Standard deviations of the upper end (one-sided 97.7 % under a normal X).
pub const UPPER_SDS: f64 = 2.0;

/// ρ_Q of the eligible keys `slots` (with their moments `stats`, in the same order) at tick
/// `tick`, or None when there is no eligible key or the model is too large to solve.
pub fn q_ratio(
    view: &ModelView,
    slots: &[u32],
    stats: &[KeyStats],
    gamma: f64,
    seed: u64,
    tick: u64,
) -> Option<QReading> {
    if view.pairs.len() > MAX_PAIRS || slots.is_empty() {
        return None;
    }
    let models = [Model::build(view, 0), Model::build(view, 1)];
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb311_3a4e);
    rng.set_stream(tick);
    // Per window: Q (column 0) and the probes' squares averaged, per dense key; σ²_y per key.
    let mut q = [vec![], vec![]];
    let mut noise = [vec![], vec![]];
    let mut target_var = [vec![], vec![]];
    for (w, m) in models.iter().enumerate() {
        let keys = m.keys();
        // Centre the rewards on their visit-weighted mean c: Q = Q(r̄ − c) + c/(1 − γ) exactly
        // (the operator's rows are stochastic), and the solve works at the rewards' spread.
        let c =
            (0..keys).map(|k| m.n[k] * m.mean[k]).sum::<f64>() / m.n.iter().sum::<f64>().max(1.0);
        let b: Vec<f64> = m.mean.iter().map(|r| r - c).collect();
        let (x0, vv) = m.solve(&b, 1, gamma);
        let s = m.state_n.len();
        let (v, vbar) = (&vv[..s], vv[s]);
        let sy2: Vec<f64> = (0..keys)
            .map(|k| {
                let (mut m1, mut m2) = (0.0, 0.0);
                for &(t, p) in &m.next[m.row_start[k]..m.row_start[k + 1]] {
                    let val = if t == ABSENT { vbar } else { v[t as usize] };
                    m1 += p * val;
                    m2 += p * val * val;
                }
                m.var[k] + gamma * gamma * (m2 - m1 * m1).max(0.0)
            })
            .collect();
        // Hutchinson probes of Σ_j M²_kj·σ²_y,j/n_j.
        let mut pb = vec![0.0; keys * PROBES];
        for k in 0..keys {
            let u = (sy2[k] / m.n[k]).sqrt();
            for j in 0..PROBES {
                pb[k * PROBES + j] = if rng.random::<bool>() { u } else { -u };
            }
        }
        let (xp, _) = m.solve(&pb, PROBES, gamma);
        let nk: Vec<f64> = (0..keys)
            .map(|k| {
                xp[k * PROBES..(k + 1) * PROBES]
                    .iter()
                    .map(|x| x * x)
                    .sum::<f64>()
                    / PROBES as f64
            })
            .collect();
        let shift = c / (1.0 - gamma);
        q[w] = x0.iter().map(|x| x + shift).collect::<Vec<_>>();
        noise[w] = nk;
        target_var[w] = sy2;
    }
    let (mut num, mut null_var, mut den, mut level) = (0.0, 0.0, 0.0, 0.0);
    let mut counted = 0u64;
    for (&slot, st) in slots.iter().zip(stats) {
        let (kr, ko) = (
            models[0].dense[slot as usize],
            models[1].dense[slot as usize],
        );
        if kr == ABSENT || ko == ABSENT || st.n_r < 2.0 || st.n_o < 2.0 {
            continue;
        }
        let (kr, ko) = (kr as usize, ko as usize);
        let w = st.n_r + st.n_o;
        let nbar = 0.5 * w;
        let dq = q[0][kr] - q[1][ko];
        let n = noise[0][kr] + noise[1][ko];
        let scale = w / (nbar * nbar);
        num += scale * (dq * dq - n);
        null_var += 2.0 * (scale * n) * (scale * n);
        let pooled =
            ((st.n_r - 1.0) * target_var[0][kr] + (st.n_o - 1.0) * target_var[1][ko]) / (w - 2.0);
        den += w * pooled;
        let lv = q[0][kr].abs().max(q[1][ko].abs());
        level += w * lv * lv;
        counted += 1;
    }
    if counted == 0 {
        return None;
    }
    let num = num.max(0.0);
    let upper = num + UPPER_SDS * null_var.sqrt();
    let ratio = |x: f64| {
        if den > DETERMINISTIC * level.max(f64::MIN_POSITIVE) {
            x / den
        } else if x > 0.0 {
            f64::INFINITY
        } else {
            0.0
        }
    };
    Some(QReading {
        ratio: ratio(num),
        upper: ratio(upper),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::online::window::{ModelKey, ModelPair};

    /// A model from (state, action, visits R, visits O, Σr R, Σr O, Σr² R, Σr² O) keys and
    /// (key index, next state, count R, count O) pairs.
    type KeyRow = (u64, u64, [u64; 2], [f64; 2], [f64; 2]);

    fn view(keys: &[KeyRow], pairs: &[(u32, u64, [u64; 2])]) -> ModelView {
        ModelView {
            keys: keys
                .iter()
                .map(|&(s, a, n, sum_r, sum_rr)| {
                    Some(ModelKey {
                        key: (s << 32) | a,
                        n,
                        sum_r,
                        sum_rr,
                    })
                })
                .collect(),
            pairs: pairs
                .iter()
                .map(|&(key_slot, next, c)| ModelPair { key_slot, next, c })
                .collect(),
        }
    }

    fn stats_of(v: &ModelView) -> Vec<KeyStats> {
        v.keys
            .iter()
            .map(|k| {
                let k = k.unwrap();
                let var = |w: usize| {
                    let n = k.n[w] as f64;
                    (k.sum_rr[w] - k.sum_r[w] * k.sum_r[w] / n) / (n - 1.0)
                };
                KeyStats {
                    key: k.key,
                    n_r: k.n[0] as f64,
                    n_o: k.n[1] as f64,
                    mean_r: k.sum_r[0] / k.n[0] as f64,
                    mean_o: k.sum_r[1] / k.n[1] as f64,
                    var_r: var(0),
                    var_o: var(1),
                    dp2: 0.0,
                    tr_r: 0.0,
                    tr_o: 0.0,
                    vm_r: var(0) / k.n[0] as f64,
                    vm_o: var(1) / k.n[1] as f64,
                    vmp_r: 0.0,
                    vmp_o: 0.0,
                    dof_r: k.n[0] as f64 - 1.0,
                    dof_o: k.n[1] as f64 - 1.0,
                }
            })
            .collect()
    }

    /// Three states, two actions, every key moving to two next states; rewards drift in R.
    fn ring_like() -> ModelView {
        let mut keys = vec![];
        let mut pairs = vec![];
        for s in 0..3u64 {
            for a in 0..2u64 {
                let (nr, no) = (20 + 3 * s + a, 18 + 2 * s + 2 * a);
                let (mr, mo) = (0.5 + 0.3 * s as f64 - 0.2 * a as f64, 0.4 + 0.1 * s as f64);
                let var = 0.25 + 0.05 * a as f64;
                let ss = |n: u64, m: f64| (n as f64 - 1.0) * var + n as f64 * m * m;
                keys.push((
                    s,
                    a,
                    [nr, no],
                    [nr as f64 * mr, no as f64 * mo],
                    [ss(nr, mr), ss(no, mo)],
                ));
                let slot = (2 * s + a) as u32;
                let stay = [nr / 3, no / 2];
                pairs.push((slot, s, stay));
                pairs.push((slot, (s + 1 + a) % 3, [nr - stay[0], no - stay[1]]));
            }
        }
        view(&keys, &pairs)
    }

    /// Q of window `w` by Gaussian elimination on (I − γ·P_μ) Q = r̄ over the six keys.
    fn direct_q(v: &ModelView, w: usize, gamma: f64) -> Vec<f64> {
        let keys: Vec<ModelKey> = v.keys.iter().map(|k| k.unwrap()).collect();
        let k = keys.len();
        let weight: Vec<f64> = keys.iter().map(|k| (k.n[0] + k.n[1]) as f64).collect();
        let state_weight = |s: u64| -> f64 {
            (0..k)
                .filter(|&j| keys[j].key >> 32 == s)
                .map(|j| weight[j])
                .sum()
        };
        let mut m = vec![vec![0.0; k + 1]; k];
        for i in 0..k {
            m[i][i] = 1.0;
            m[i][k] = keys[i].sum_r[w] / keys[i].n[w] as f64;
            for p in v.pairs.iter().filter(|p| p.key_slot as usize == i) {
                let prob = p.c[w] as f64 / keys[i].n[w] as f64;
                for j in (0..k).filter(|&j| keys[j].key >> 32 == p.next) {
                    m[i][j] -= gamma * prob * weight[j] / state_weight(p.next);
                }
            }
        }
        for c in 0..k {
            let piv = (c..k)
                .max_by(|&a, &b| m[a][c].abs().total_cmp(&m[b][c].abs()))
                .unwrap();
            m.swap(c, piv);
            let pivot = m[c].clone();
            for (r, row) in m.iter_mut().enumerate() {
                if r != c {
                    let f = row[c] / pivot[c];
                    for (x, p) in row[c..].iter_mut().zip(&pivot[c..]) {
                        *x -= f * p;
                    }
                }
            }
        }
        (0..k).map(|i| m[i][k] / m[i][i]).collect()
    }

    #[test]
    fn the_iterative_solve_matches_gaussian_elimination() {
        let v = ring_like();
        for (w, gamma) in [(0, 0.9), (1, 0.9), (0, 0.99)] {
            let m = Model::build(&v, w);
            let b: Vec<f64> = (0..m.keys()).map(|k| m.mean[k]).collect();
            let (x, _) = m.solve(&b, 1, gamma);
            let want = direct_q(&v, w, gamma);
            // The stopping rule leaves at most TOLERANCE·γ/(1 − γ) of the largest value.
            let size = want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            let bound = TOLERANCE * gamma / (1.0 - gamma) * size * 1.01;
            for (a, b) in x.iter().zip(&want) {
                assert!((a - b).abs() <= bound, "{a} vs {b} (γ {gamma})");
            }
        }
    }

    #[test]
    fn with_gamma_zero_it_is_the_rewards_pooled_ratio() {
        let v = ring_like();
        let stats = stats_of(&v);
        let slots: Vec<u32> = (0..6).collect();
        let q = q_ratio(&v, &slots, &stats, 0.0, 7, 1000).unwrap();
        let (mut num, mut den) = (0.0, 0.0);
        for st in &stats {
            let w = st.n_r + st.n_o;
            let d = st.mean_r - st.mean_o;
            num += w * (d * d - st.vm_r - st.vm_o) / (0.25 * w * w);
            den += w * ((st.n_r - 1.0) * st.var_r + (st.n_o - 1.0) * st.var_o) / (w - 2.0);
        }
        assert!(
            (q.ratio - num.max(0.0) / den).abs() <= 1e-12 * q.ratio,
            "{q:?}"
        );
        assert!(q.upper > q.ratio);
    }

    #[test]
    fn scaling_and_shifting_rewards_leave_it_unchanged() {
        let v = ring_like();
        let slots: Vec<u32> = (0..6).collect();
        let base = q_ratio(&v, &slots, &stats_of(&v), 0.9, 7, 1000).unwrap();
        let mut moved = v.clone();
        for k in moved.keys.iter_mut().flatten() {
            for w in 0..2 {
                let n = k.n[w] as f64;
                let (s, ss) = (k.sum_r[w], k.sum_rr[w]);
                // r → 100·r + 20: Σr → 100Σr + 20n, Σr² → 10⁴Σr² + 4000Σr + 400n.
                k.sum_r[w] = 100.0 * s + 20.0 * n;
                k.sum_rr[w] = 1e4 * ss + 4000.0 * s + 400.0 * n;
            }
        }
        let other = q_ratio(&moved, &slots, &stats_of(&moved), 0.9, 7, 1000).unwrap();
        for (a, b) in [(base.ratio, other.ratio), (base.upper, other.upper)] {
            assert!((a - b).abs() <= 1e-6 * a, "{a} vs {b}");
        }
        assert!(base.ratio > 0.0);
    }

    #[test]
    fn coherent_drift_is_carried_by_the_horizon() {
        // One state, one action, a self-loop: Q = r/(1 − γ), so ΔQ = Δr/(1 − γ) while the TD
        // target's noise is the reward's (the next value is certain): ρ_Q = ρ_r/(1 − γ)² up to
        // the noise terms, which the large visit count makes small.
        let n = 4000u64;
        let (mr, mo, var) = (1.0, 0.9, 0.25);
        let ss = |m: f64| (n as f64 - 1.0) * var + n as f64 * m * m;
        let v = view(
            &[(
                0,
                0,
                [n, n],
                [n as f64 * mr, n as f64 * mo],
                [ss(mr), ss(mo)],
            )],
            &[(0, 0, [n, n])],
        );
        let stats = stats_of(&v);
        let r0 = q_ratio(&v, &[0], &stats, 0.0, 1, 1).unwrap().ratio;
        let r9 = q_ratio(&v, &[0], &stats, 0.9, 1, 1).unwrap().ratio;
        assert!((r9 / r0 - 100.0).abs() < 1.0, "{r9} / {r0}");
    }

    #[test]
    fn a_model_too_large_or_without_eligible_keys_reads_nothing() {
        let v = ring_like();
        let stats = stats_of(&v);
        assert_eq!(q_ratio(&v, &[], &[], 0.9, 7, 1000), None);
        let mut big = v.clone();
        big.pairs = vec![big.pairs[0]; MAX_PAIRS + 1];
        assert_eq!(q_ratio(&big, &[0], &stats[..1], 0.9, 7, 1000), None);
    }
}
