//! The replay windows of one session (SPEC §1.3): a flat ring of transitions ordered by step,
//! and per-key accumulators kept incrementally for the recent window R = (t−w1, t] and the old
//! window O = (t−2·w1, t−w1].
//!
//! Layout. The ring is columnar (step, key slot, reward, next-state slot or a φ row) with
//! absolute sequence numbers; `head ≤ in_o ≤ in_r ≤ tail` split it into O = [head, in_o),
//! R = [in_o, in_r) and the transitions still waiting for their tick, [in_r, tail). Ingest only
//! appends; the windows move only at ticks, in sequence order, so every floating-point operation
//! on the accumulators happens in the same order however the stream was cut into batches.
//!
//! Keys are interned to dense slots when a transition is appended (one hash lookup per
//! transition) and released when their last transition leaves the ring, so memory is bounded by
//! what the windows hold. Tabular sessions keep, per (key, next state), the counts in R and O and
//! per key the exact integer sums Σc_R², Σc_R·c_O, Σc_O², which give ‖μ_R − μ_O‖² in O(1) without
//! floating-point drift. Floating sums (rewards, φ) are reset when a window of a key empties and
//! recomputed from the ring every `recompute_every` ticks, so cancellation error cannot build up.

use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};

const RECENT: usize = 0;
const OLD: usize = 1;

/// Per-key accumulators; index 0 is the recent window R, index 1 the old window O.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct KeyAcc {
    pub key: u64,
    /// Ring entries (in a window or pending) that use this slot.
    pub refs: u64,
    /// Tick stamp that deduplicates keys while forming B_t.
    pub mark: u64,
    pub n: [u64; 2],
    pub sum_r: [f64; 2],
    pub sum_rr: [f64; 2],
    /// Vector sessions: Σ‖φ‖² per window.
    pub sum_phi2: [f64; 2],
    /// Tabular sessions: Σc_R², Σc_R·c_O, Σc_O² over the key's next states.
    pub s2: [u64; 3],
}

/// Per (key, next state) counts of a tabular session.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct NextAcc {
    pub packed: u64,
    pub refs: u64,
    pub c: [u64; 2],
}

/// One key's sample moments in the recent (R) and old (O) windows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyStats {
    /// The key itself (stable while the key is live, unlike its slot).
    pub key: u64,
    pub n_r: f64,
    pub n_o: f64,
    /// Mean reward per window.
    pub mean_r: f64,
    pub mean_o: f64,
    /// Unbiased sample variance of the reward per window (0 below two samples).
    pub var_r: f64,
    pub var_o: f64,
    /// ‖μ_R − μ_O‖² of the mean next-state features.
    pub dp2: f64,
    /// Trace of the sample covariance of φ(s') per window.
    pub tr_r: f64,
    pub tr_o: f64,
}

/// One key's drift between the windows, as the estimator reads it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyDrift {
    pub dr: f64,
    pub dp: f64,
    /// Visits in both windows (the weight of `key_aggregate = mean`).
    pub visits: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Windows {
    /// φ row width (0 for tabular sessions).
    width: usize,
    tabular: bool,
    /// Rows allocated; row of `seq` is `seq − base` wrapped once (see `slot`).
    cap: u64,
    /// Most rows the windows can ever hold (the config's window capacity): growth stops there,
    /// so the ring never over-allocates by more than doubling below that cap.
    max_rows: u64,
    base: u64,
    head: u64,
    in_o: u64,
    in_r: u64,
    tail: u64,
    steps: Vec<u64>,
    keys: Vec<u32>,
    rewards: Vec<f64>,
    nexts: Vec<u32>,
    phi: Vec<f64>,
    key_index: FxHashMap<u64, u32>,
    accs: Vec<KeyAcc>,
    free_keys: Vec<u32>,
    /// Σφ per key slot: `2·width` values, R then O.
    phi_sums: Vec<f64>,
    next_index: FxHashMap<u64, u32>,
    next_accs: Vec<NextAcc>,
    free_nexts: Vec<u32>,
}

const INITIAL_ROWS: usize = 1024;

impl Windows {
    /// `max_rows` is the config's `window_capacity()`; validation keeps the ring within it.
    pub fn new(tabular: bool, width: usize, max_rows: u64) -> Windows {
        let rows = (INITIAL_ROWS as u64).min(max_rows.max(1)) as usize;
        Windows {
            width,
            tabular,
            cap: rows as u64,
            max_rows: max_rows.max(1),
            base: 0,
            head: 0,
            in_o: 0,
            in_r: 0,
            tail: 0,
            steps: vec![0; rows],
            keys: vec![0; rows],
            rewards: vec![0.0; rows],
            nexts: if tabular { vec![0; rows] } else { Vec::new() },
            phi: vec![0.0; rows * width],
            key_index: FxHashMap::default(),
            accs: Vec::new(),
            free_keys: Vec::new(),
            phi_sums: Vec::new(),
            next_index: FxHashMap::default(),
            next_accs: Vec::new(),
            free_nexts: Vec::new(),
        }
    }

    /// Transitions in the two windows (not counting those waiting for their tick).
    pub fn window_len(&self) -> u64 {
        self.in_r - self.head
    }

    /// Transitions held in the ring, pending ones included.
    pub fn len(&self) -> u64 {
        self.tail - self.head
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Transitions in the recent window.
    pub fn recent_len(&self) -> u64 {
        self.in_r - self.in_o
    }

    pub fn live_keys(&self) -> u64 {
        self.key_index.len() as u64
    }

    /// Bytes held by the ring, the key tables and the accumulators.
    pub fn memory_bytes(&self) -> u64 {
        let rows = self.steps.len() as u64;
        let ring = rows * (8 + 4 + 8) + 4 * self.nexts.len() as u64 + 8 * self.phi.len() as u64;
        // A hashbrown entry plus its control byte.
        let map = |cap: usize, entry: usize| (cap * (entry + 1)) as u64;
        let keys = (self.accs.capacity() * std::mem::size_of::<KeyAcc>()) as u64
            + map(self.key_index.capacity(), 12)
            + 4 * self.free_keys.capacity() as u64
            + 8 * self.phi_sums.capacity() as u64;
        let nexts = (self.next_accs.capacity() * std::mem::size_of::<NextAcc>()) as u64
            + map(self.next_index.capacity(), 12)
            + 4 * self.free_nexts.capacity() as u64;
        ring + keys + nexts
    }

    #[inline]
    fn slot(&self, seq: u64) -> usize {
        // Invariant: head − base < cap and tail − head ≤ cap, so one subtraction wraps.
        let i = seq - self.base;
        (if i >= self.cap { i - self.cap } else { i }) as usize
    }

    /// Grow the ring (doubling, up to `max_rows`), moving the live rows to the front.
    fn grow(&mut self) {
        let old_rows = self.cap;
        let rows = (2 * old_rows).min(self.max_rows).max(old_rows + 1) as usize;
        let mut steps = vec![0; rows];
        let mut keys = vec![0; rows];
        let mut rewards = vec![0.0; rows];
        let mut nexts = if self.tabular {
            vec![0; rows]
        } else {
            Vec::new()
        };
        let mut phi = vec![0.0; rows * self.width];
        for seq in self.head..self.tail {
            let (o, n) = (self.slot(seq), (seq - self.head) as usize);
            steps[n] = self.steps[o];
            keys[n] = self.keys[o];
            rewards[n] = self.rewards[o];
            if self.tabular {
                nexts[n] = self.nexts[o];
            }
            let w = self.width;
            phi[n * w..(n + 1) * w].copy_from_slice(&self.phi[o * w..(o + 1) * w]);
        }
        self.steps = steps;
        self.keys = keys;
        self.rewards = rewards;
        self.nexts = nexts;
        self.phi = phi;
        self.base = self.head;
        self.cap = rows as u64;
    }

    fn intern_key(&mut self, key: u64) -> u32 {
        let slot = match self.key_index.get(&key) {
            Some(&slot) => slot,
            None => {
                let slot = match self.free_keys.pop() {
                    Some(slot) => slot,
                    None => {
                        self.accs.push(KeyAcc::default());
                        self.phi_sums
                            .extend(std::iter::repeat_n(0.0, 2 * self.width));
                        (self.accs.len() - 1) as u32
                    }
                };
                let acc = &mut self.accs[slot as usize];
                *acc = KeyAcc {
                    key,
                    ..KeyAcc::default()
                };
                let w = 2 * self.width;
                self.phi_sums[slot as usize * w..(slot as usize + 1) * w].fill(0.0);
                self.key_index.insert(key, slot);
                slot
            }
        };
        self.accs[slot as usize].refs += 1;
        slot
    }

    fn intern_next(&mut self, key_slot: u32, next: u64) -> u32 {
        let packed = ((key_slot as u64) << 32) | next;
        let slot = match self.next_index.get(&packed) {
            Some(&slot) => slot,
            None => {
                let slot = match self.free_nexts.pop() {
                    Some(slot) => slot,
                    None => {
                        self.next_accs.push(NextAcc::default());
                        (self.next_accs.len() - 1) as u32
                    }
                };
                self.next_accs[slot as usize] = NextAcc {
                    packed,
                    ..NextAcc::default()
                };
                self.next_index.insert(packed, slot);
                slot
            }
        };
        self.next_accs[slot as usize].refs += 1;
        slot
    }

    #[inline]
    fn reserve_row(&mut self) -> usize {
        if self.tail - self.head == self.cap {
            self.grow();
        }
        self.slot(self.tail)
    }

    /// Append a tabular transition (`next` < 2^32, checked by validation).
    pub fn push_tabular(&mut self, step: u64, key: u64, reward: f64, next: u64) {
        let row = self.reserve_row();
        let k = self.intern_key(key);
        let nx = self.intern_next(k, next);
        self.steps[row] = step;
        self.keys[row] = k;
        self.rewards[row] = reward;
        self.nexts[row] = nx;
        self.tail += 1;
    }

    /// Append a vector transition with its (already mapped) φ row.
    pub fn push_vector(&mut self, step: u64, key: u64, reward: f64, phi: &[f64]) {
        let row = self.reserve_row();
        let k = self.intern_key(key);
        self.steps[row] = step;
        self.keys[row] = k;
        self.rewards[row] = reward;
        let w = self.width;
        self.phi[row * w..(row + 1) * w].copy_from_slice(phi);
        self.tail += 1;
    }

    /// Add ring entry `seq` to window `w` (counts and floating sums).
    fn add(&mut self, seq: u64, w: usize) {
        let row = self.slot(seq);
        let k = self.keys[row] as usize;
        let r = self.rewards[row];
        if self.tabular {
            let nx = &mut self.next_accs[self.nexts[row] as usize];
            let old = nx.c[w];
            nx.c[w] += 1;
            let other = nx.c[1 - w];
            let acc = &mut self.accs[k];
            acc.s2[2 * w] += 2 * old + 1;
            acc.s2[1] += other;
        } else {
            let width = self.width;
            let phi = &self.phi[row * width..(row + 1) * width];
            let sums =
                &mut self.phi_sums[k * 2 * width + w * width..k * 2 * width + (w + 1) * width];
            let mut norm2 = 0.0;
            for (s, &x) in sums.iter_mut().zip(phi) {
                *s += x;
                norm2 += x * x;
            }
            self.accs[k].sum_phi2[w] += norm2;
        }
        let acc = &mut self.accs[k];
        acc.n[w] += 1;
        acc.sum_r[w] += r;
        acc.sum_rr[w] += r * r;
    }

    /// Remove ring entry `seq` from window `w`; a window that empties has its sums reset to 0.
    fn remove(&mut self, seq: u64, w: usize) {
        let row = self.slot(seq);
        let k = self.keys[row] as usize;
        let r = self.rewards[row];
        if self.tabular {
            let nx = &mut self.next_accs[self.nexts[row] as usize];
            let old = nx.c[w];
            nx.c[w] -= 1;
            let other = nx.c[1 - w];
            let acc = &mut self.accs[k];
            acc.s2[2 * w] -= 2 * old - 1;
            acc.s2[1] -= other;
        }
        let width = self.width;
        let acc = &mut self.accs[k];
        acc.n[w] -= 1;
        let base = k * 2 * width + w * width;
        if acc.n[w] == 0 {
            acc.sum_r[w] = 0.0;
            acc.sum_rr[w] = 0.0;
            acc.sum_phi2[w] = 0.0;
            self.phi_sums[base..base + width].fill(0.0);
        } else {
            acc.sum_r[w] -= r;
            acc.sum_rr[w] -= r * r;
            if !self.tabular {
                let phi = &self.phi[row * width..(row + 1) * width];
                let sums = &mut self.phi_sums[base..base + width];
                let mut norm2 = 0.0;
                for (s, &x) in sums.iter_mut().zip(phi) {
                    *s -= x;
                    norm2 += x * x;
                }
                self.accs[k].sum_phi2[w] -= norm2;
            }
        }
    }

    /// Drop the oldest ring entry and release its key (and next-state) slot.
    fn evict_head(&mut self) {
        let row = self.slot(self.head);
        let k = self.keys[row];
        if self.tabular {
            let nx = self.nexts[row];
            let acc = &mut self.next_accs[nx as usize];
            acc.refs -= 1;
            if acc.refs == 0 {
                self.next_index.remove(&acc.packed);
                self.free_nexts.push(nx);
            }
        }
        let acc = &mut self.accs[k as usize];
        acc.refs -= 1;
        if acc.refs == 0 {
            self.key_index.remove(&acc.key);
            self.free_keys.push(k);
        }
        self.head += 1;
        if self.head - self.base >= self.cap {
            self.base += self.cap;
        }
    }

    /// Move the windows to tick `t`: R = (t−w1, t], O = (t−2·w1, t−w1]. Steps are signed so the
    /// early ticks (t < 2·w1) need no special case.
    pub fn advance(&mut self, t: u64, w1: u64) {
        let t = t as i128;
        let w1 = w1 as i128;
        while self.in_r < self.tail && self.steps[self.slot(self.in_r)] as i128 <= t {
            self.add(self.in_r, RECENT);
            self.in_r += 1;
        }
        while self.in_o < self.in_r && self.steps[self.slot(self.in_o)] as i128 <= t - w1 {
            self.remove(self.in_o, RECENT);
            self.add(self.in_o, OLD);
            self.in_o += 1;
        }
        while self.head < self.in_o && self.steps[self.slot(self.head)] as i128 <= t - 2 * w1 {
            self.remove(self.head, OLD);
            self.evict_head();
        }
    }

    /// Recompute every floating sum from the ring (counts are exact integers and stay).
    pub fn recompute_float_sums(&mut self) {
        for acc in &mut self.accs {
            acc.sum_r = [0.0; 2];
            acc.sum_rr = [0.0; 2];
            acc.sum_phi2 = [0.0; 2];
        }
        self.phi_sums.fill(0.0);
        let width = self.width;
        for seq in self.head..self.in_r {
            let w = if seq < self.in_o { OLD } else { RECENT };
            let row = self.slot(seq);
            let k = self.keys[row] as usize;
            let r = self.rewards[row];
            let acc = &mut self.accs[k];
            acc.sum_r[w] += r;
            acc.sum_rr[w] += r * r;
            if !self.tabular {
                let phi = &self.phi[row * width..(row + 1) * width];
                let base = k * 2 * width + w * width;
                let mut norm2 = 0.0;
                for (s, &x) in self.phi_sums[base..base + width].iter_mut().zip(phi) {
                    *s += x;
                    norm2 += x * x;
                }
                self.accs[k].sum_phi2[w] += norm2;
            }
        }
    }

    /// B_t: the distinct eligible keys (≥ `min_samples` in both windows) among the recent-window
    /// transitions at the given positions, in first-seen order. `positions = None` takes every
    /// recent transition (minibatch 0). `stamp` must differ from every earlier call's.
    pub fn eligible_keys(
        &mut self,
        positions: Option<&[u64]>,
        min_samples: u64,
        stamp: u64,
    ) -> Vec<u32> {
        let mut out = Vec::new();
        let mut visit = |this: &mut Windows, seq: u64| {
            let k = this.keys[this.slot(seq)];
            let acc = &mut this.accs[k as usize];
            if acc.mark != stamp {
                acc.mark = stamp;
                if acc.n[RECENT] >= min_samples && acc.n[OLD] >= min_samples {
                    out.push(k);
                }
            }
        };
        match positions {
            Some(ps) => {
                for &p in ps {
                    visit(self, self.in_o + p);
                }
            }
            None => {
                for seq in self.in_o..self.in_r {
                    visit(self, seq);
                }
            }
        }
        out
    }

    /// The raw moments of one key in both windows: what every drift estimator reads.
    pub fn key_stats(&self, k: u32) -> KeyStats {
        let acc = &self.accs[k as usize];
        let (n_r, n_o) = (acc.n[RECENT] as f64, acc.n[OLD] as f64);
        let mean_r = acc.sum_r[RECENT] / n_r;
        let mean_o = acc.sum_r[OLD] / n_o;
        // ‖μ_R − μ_O‖² and the traces of the per-window covariances of φ.
        let (dp2, tr_r, tr_o) = if self.tabular {
            // ‖μ_R − μ_O‖² = (Σc_R²·n_O² − 2Σc_R·c_O·n_R·n_O + Σc_O²·n_R²) / (n_R²·n_O²): the
            // numerator in exact integers, so equal distributions read exactly 0 (the expanded
            // form in floating point would leave a rounding error whose √ is ~1e-9).
            let [rr, ro, oo] = acc.s2;
            let (nr, no) = (acc.n[RECENT], acc.n[OLD]);
            let exact = || -> Option<f64> {
                // With counts below 2^31 every product is below 2^124 and the sum fits i128;
                // plain i128 multiplication avoids the slow overflow-checked routine.
                if nr >= 1 << 31 || no >= 1 << 31 {
                    return None;
                }
                let (rr, ro, oo) = (rr as i128, ro as i128, oo as i128);
                let (nr, no) = (nr as i128, no as i128);
                let num = rr * (no * no) - 2 * ro * (nr * no) + oo * (nr * nr);
                Some(num as f64 / ((nr * nr) as f64 * (no * no) as f64))
            };
            let dp2 = exact().unwrap_or_else(|| {
                let [rr, ro, oo] = [rr, ro, oo].map(|v| v as f64);
                rr / (n_r * n_r) - 2.0 * ro / (n_r * n_o) + oo / (n_o * n_o)
            });
            // One-hot rows: Σ‖φ_i − μ‖² = n − Σc²/n, so tr Σ = (n² − Σc²) / (n(n − 1)).
            let tr = |n: u64, sq: u64| {
                if n >= 2 {
                    let n128 = n as u128;
                    (n128 * n128).saturating_sub(sq as u128) as f64 / (n as f64 * (n - 1) as f64)
                } else {
                    0.0
                }
            };
            (dp2, tr(nr, rr), tr(no, oo))
        } else {
            let w = self.width;
            let base = k as usize * 2 * w;
            let sr = &self.phi_sums[base..base + w];
            let so = &self.phi_sums[base + w..base + 2 * w];
            let mut dp2 = 0.0;
            let mut mr2 = 0.0;
            let mut mo2 = 0.0;
            for (a, b) in sr.iter().zip(so) {
                let (ma, mb) = (a / n_r, b / n_o);
                dp2 += (ma - mb) * (ma - mb);
                mr2 += ma * ma;
                mo2 += mb * mb;
            }
            let tr = |n: f64, s2: f64, m2: f64| {
                if n >= 2.0 {
                    ((s2 - n * m2) / (n - 1.0)).max(0.0)
                } else {
                    0.0
                }
            };
            (
                dp2,
                tr(n_r, acc.sum_phi2[RECENT], mr2),
                tr(n_o, acc.sum_phi2[OLD], mo2),
            )
        };
        let var = |n: f64, s: f64, ss: f64| {
            if n >= 2.0 {
                ((ss - s * s / n) / (n - 1.0)).max(0.0)
            } else {
                0.0
            }
        };
        KeyStats {
            key: acc.key,
            n_r,
            n_o,
            mean_r,
            mean_o,
            var_r: var(n_r, acc.sum_r[RECENT], acc.sum_rr[RECENT]),
            var_o: var(n_o, acc.sum_r[OLD], acc.sum_rr[OLD]),
            dp2: dp2.max(0.0),
            tr_r,
            tr_o,
        }
    }

    /// The drift of one key between the windows (SPEC §1.3, `drift_estimator`).
    pub fn key_drift(&self, k: u32, debiased: bool) -> KeyDrift {
        let st = self.key_stats(k);
        let d = st.mean_r - st.mean_o;
        let (dr, dp) = if debiased {
            (
                (d * d - st.var_r / st.n_r - st.var_o / st.n_o)
                    .max(0.0)
                    .sqrt(),
                (st.dp2 - st.tr_r / st.n_r - st.tr_o / st.n_o)
                    .max(0.0)
                    .sqrt(),
            )
        } else {
            (d.abs(), st.dp2.sqrt())
        };
        KeyDrift {
            dr,
            dp,
            visits: st.n_r + st.n_o,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_split_steps_into_recent_old_and_pending() {
        let mut w = Windows::new(true, 0, 1 << 20);
        for step in 1..=25 {
            w.push_tabular(step, 7, step as f64, step % 3);
        }
        w.advance(20, 10);
        // R = (10, 20], O = (0, 10], pending = 21..=25.
        let k = w.key_index[&7] as usize;
        assert_eq!(w.accs[k].n, [10, 10]);
        assert_eq!(w.accs[k].sum_r, [155.0, 55.0]);
        assert_eq!(w.len(), 25);
        assert_eq!(w.window_len(), 20);
        w.advance(25, 10);
        // R = (15, 25], O = (5, 15]; steps 1..=5 left the ring.
        assert_eq!(w.accs[k].n, [10, 10]);
        assert_eq!(w.len(), 20);
        assert_eq!(w.accs[k].sum_r, [205.0, 105.0]);
    }

    #[test]
    fn tabular_next_state_sums_match_a_direct_count() {
        let mut w = Windows::new(true, 0, 1 << 20);
        // key 1: old window next states [0,0,1,2], recent [1,1,1,2].
        let nexts = [0u64, 0, 1, 2, 1, 1, 1, 2];
        for (i, &nx) in nexts.iter().enumerate() {
            w.push_tabular(i as u64 + 1, 1, 0.0, nx);
        }
        w.advance(8, 4);
        let k = w.key_index[&1];
        let d = w.key_drift(k, false);
        // μ_O = (1/2, 1/4, 1/4), μ_R = (0, 3/4, 1/4): ‖Δ‖² = 1/4 + 1/4 = 1/2.
        assert!((d.dp - 0.5f64.sqrt()).abs() < 1e-15);
        assert_eq!(d.dr, 0.0);
        assert_eq!(d.visits, 8.0);
    }

    #[test]
    fn keys_are_released_when_their_last_transition_leaves() {
        let mut w = Windows::new(true, 0, 1 << 20);
        for step in 1..=5000 {
            w.push_tabular(step, step, 1.0, 0);
            w.advance(step, 10);
        }
        assert_eq!(w.live_keys(), 20);
        assert!(w.accs.len() <= 21);
        assert!(w.steps.len() <= 1024);
    }

    #[test]
    fn the_ring_stops_growing_at_its_capacity_and_wraps_correctly() {
        // Windows of 2·w1 = 20 steps plus h = 5 pending: at most 25 rows.
        let mut w = Windows::new(true, 0, 25);
        let mut sum = 0.0;
        for step in 1..=1000u64 {
            w.push_tabular(step, step % 3, step as f64, 0);
            if step % 5 == 0 {
                w.advance(step, 10);
                sum = w.accs.iter().map(|a| a.sum_r[0] + a.sum_r[1]).sum::<f64>();
                assert!(w.len() <= 25);
            }
        }
        assert_eq!(w.steps.len(), 25);
        // The windows hold steps 981..=1000.
        assert_eq!(sum, (981..=1000).sum::<u64>() as f64);
    }

    #[test]
    fn the_ring_grows_and_keeps_every_row() {
        let mut w = Windows::new(false, 2, 1 << 20);
        for step in 0..3000u64 {
            w.push_vector(step, step % 5, step as f64, &[step as f64, 1.0]);
        }
        w.advance(3000, 10_000);
        let total: f64 = w.accs.iter().map(|a| a.sum_r[0]).sum();
        assert_eq!(total, (0..3000).sum::<u64>() as f64);
        let phi0: f64 = (0..5).map(|k| w.phi_sums[k * 4]).sum();
        assert_eq!(phi0, total);
    }

    #[test]
    fn recomputing_floating_sums_reproduces_the_incremental_ones_on_exact_data() {
        let mut w = Windows::new(false, 3, 1 << 20);
        for step in 1..=200u64 {
            let x = (step % 7) as f64;
            w.push_vector(step, step % 4, x, &[x, -x, 0.5]);
            if step % 10 == 0 {
                w.advance(step, 30);
            }
        }
        let before = w.clone();
        w.recompute_float_sums();
        assert_eq!(before, w);
    }
}
