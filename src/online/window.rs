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

use std::ops::Range;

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
    /// Vector sessions, per window, over the key's clusters c (its transitions in one block of
    /// `block_steps` steps): their count G, Σn_c², Σs_c², Σn_c·s_c (s_c the cluster's reward
    /// sum) and Σ‖S_c‖² (S_c its φ sum); Σn_c·S_c lives in `phi_nc_sums`.
    pub clusters: [u64; 2],
    pub nc2: [u64; 2],
    pub sc2: [f64; 2],
    pub nc_sc: [f64; 2],
    pub phi_sc2: [f64; 2],
}

impl KeyAcc {
    /// Reward `r` has left window `w` (the count already lowered): the floating sums follow it,
    /// or all of the window's are reset to exactly 0 when it emptied.
    #[inline(always)]
    fn release_reward(&mut self, w: usize, r: f64) {
        if self.n[w] == 0 {
            self.sum_r[w] = 0.0;
            self.sum_rr[w] = 0.0;
            self.sum_phi2[w] = 0.0;
            self.sc2[w] = 0.0;
            self.nc_sc[w] = 0.0;
            self.phi_sc2[w] = 0.0;
        } else {
            self.sum_r[w] -= r;
            self.sum_rr[w] -= r * r;
        }
    }
}

/// One cluster's running sums in one window (vector sessions); its φ sum lives in
/// `Windows::cluster_phi`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct ClusterAcc {
    pub n: u64,
    pub s_r: f64,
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
    /// Variance of each window's mean reward and the trace of that of its mean φ, with the
    /// degrees of freedom behind them: var/n and n − 1 for tabular sessions (transitions of one
    /// state-action pair are independent), cluster-robust over blocks of `block_steps` steps for
    /// vector sessions (a trajectory crossing one cell of a continuous state is autocorrelated).
    pub vm_r: f64,
    pub vm_o: f64,
    pub vmp_r: f64,
    pub vmp_o: f64,
    pub dof_r: f64,
    pub dof_o: f64,
}

/// One key's drift between the windows, as the estimator reads it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyDrift {
    pub dr: f64,
    pub dp: f64,
    /// Visits in both windows (the weight of `key_aggregate = mean`).
    pub visits: f64,
}

/// A tabular session's windows as an empirical model (what `bellman` solves): per key slot its
/// key and per-window counts and reward sums (None for a free slot), and every live (key, next
/// state) pair with its per-window counts.
#[derive(Clone, Debug, Default)]
pub struct ModelView {
    pub keys: Vec<Option<ModelKey>>,
    pub pairs: Vec<ModelPair>,
}

#[derive(Clone, Copy, Debug)]
pub struct ModelKey {
    pub key: u64,
    pub n: [u64; 2],
    pub sum_r: [f64; 2],
    pub sum_rr: [f64; 2],
}

#[derive(Clone, Copy, Debug)]
pub struct ModelPair {
    pub key_slot: u32,
    pub next: u64,
    pub c: [u64; 2],
}

/// (key, next state) → (key slot, next-state slot) of a tabular session's live pairs: a cache in
/// front of `key_index` and `next_index`, so that appending a transition of a pair already in
/// the ring takes one look-up instead of two. It holds no state of its own: it is not
/// serialized (after a restore it refills as transitions are appended, through the two tables)
/// and not compared, and an entry leaves when its next-state slot is released, so every entry
/// names the slots the two tables would give.
///
/// An open-addressing table with linear probing and backward-shift deletion, at most half
/// full: a hit costs a multiplication and, mostly, one entry's compare (a general hash map's
/// probe cost about three times that, and appending was a third of the domain ingest).
#[derive(Clone, Debug, Default)]
struct PairCache {
    /// A power-of-two number of entries (none before the first pair).
    entries: Vec<PairEntry>,
    /// 64 − log2(entries), the shift that takes a hash to its home entry.
    shift: u32,
    len: usize,
}

#[derive(Clone, Copy, Debug, Default)]
struct PairEntry {
    key: u64,
    /// The next state + 1; 0 marks a free entry.
    tag: u64,
    slots: (u32, u32),
}

/// The home entry of (key, next) in a table of 2^(64 − `shift`) entries: the key multiplied
/// through, the next state mixed in, and Fibonacci hashing of that, so every input bit reaches
/// the high bits that pick the entry.
#[inline(always)]
fn home(key: u64, next: u64, shift: u32) -> usize {
    let h = key.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ next;
    (h.wrapping_mul(0xbf58_476d_1ce4_e5b9) >> shift) as usize
}

/// A [`PairCache`] with entries, read-only.
#[derive(Clone, Copy)]
struct PairLookup<'a> {
    entries: &'a [PairEntry],
    shift: u32,
}

impl PairLookup<'_> {
    #[inline(always)]
    fn get(self, key: u64, next: u64) -> Option<(u32, u32)> {
        let mask = self.entries.len() - 1;
        let tag = next + 1;
        let mut i = home(key, next, self.shift);
        loop {
            let e = &self.entries[i];
            if e.tag == tag && e.key == key {
                return Some(e.slots);
            }
            if e.tag == 0 {
                return None;
            }
            i = (i + 1) & mask;
        }
    }
}

impl PartialEq for PairCache {
    fn eq(&self, _: &PairCache) -> bool {
        true
    }
}

impl PairCache {
    /// The home entry of (key, next) (entries must not be empty).
    #[inline(always)]
    fn home(&self, key: u64, next: u64) -> usize {
        home(key, next, self.shift)
    }

    #[inline(always)]
    fn get(&self, key: u64, next: u64) -> Option<(u32, u32)> {
        self.lookup()?.get(key, next)
    }

    /// The entries and shift as plain values (none before the first pair), for a loop of
    /// look-ups that also writes through other fields of the windows: read through `self`,
    /// they were loaded again on every row.
    #[inline(always)]
    fn lookup(&self) -> Option<PairLookup<'_>> {
        (!self.entries.is_empty()).then_some(PairLookup {
            entries: &self.entries,
            shift: self.shift,
        })
    }

    /// Add a pair that is not in the table.
    fn insert(&mut self, key: u64, next: u64, slots: (u32, u32)) {
        if 2 * (self.len + 1) > self.entries.len() {
            let cap = (2 * self.entries.len()).max(64);
            let old = std::mem::replace(&mut self.entries, vec![PairEntry::default(); cap]);
            self.shift = 64 - cap.trailing_zeros();
            for e in old.into_iter().filter(|e| e.tag != 0) {
                self.place(e);
            }
        }
        self.place(PairEntry {
            key,
            tag: next + 1,
            slots,
        });
        self.len += 1;
    }

    fn place(&mut self, e: PairEntry) {
        let mask = self.entries.len() - 1;
        let mut i = self.home(e.key, e.tag - 1);
        while self.entries[i].tag != 0 {
            i = (i + 1) & mask;
        }
        self.entries[i] = e;
    }

    /// Drop the pair if it is there, shifting the entries after it back so that no probe
    /// sequence is cut.
    fn remove(&mut self, key: u64, next: u64) {
        if self.entries.is_empty() {
            return;
        }
        let mask = self.entries.len() - 1;
        let tag = next + 1;
        let mut hole = self.home(key, next);
        loop {
            let e = &self.entries[hole];
            if e.tag == 0 {
                return;
            }
            if e.tag == tag && e.key == key {
                break;
            }
            hole = (hole + 1) & mask;
        }
        let mut j = hole;
        loop {
            j = (j + 1) & mask;
            let e = self.entries[j];
            if e.tag == 0 {
                break;
            }
            // The entry at j may move to the hole when the hole lies on its probe sequence,
            // i.e. cyclically in [home, j).
            let home = self.home(e.key, e.tag - 1);
            if hole.wrapping_sub(home) & mask < j.wrapping_sub(home) & mask {
                self.entries[hole] = e;
                hole = j;
            }
        }
        self.entries[hole] = PairEntry::default();
        self.len -= 1;
    }

    fn heap_bytes(&self) -> u64 {
        (self.entries.capacity() * std::mem::size_of::<PairEntry>()) as u64
    }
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
    /// Vector sessions: steps per block of the cluster-robust variance (≥ 1).
    block_steps: u64,
    /// (key slot, window, block) → cluster slot.
    cluster_index: FxHashMap<(u32, u8, u64), u32>,
    cluster_accs: Vec<ClusterAcc>,
    /// Σφ per cluster slot (`width` values).
    cluster_phi: Vec<f64>,
    free_clusters: Vec<u32>,
    /// Σn_c·S_c per key slot: `2·width` values, R then O.
    phi_nc_sums: Vec<f64>,
    #[serde(skip)]
    pairs: PairCache,
}

const INITIAL_ROWS: usize = 1024;

impl Windows {
    /// `max_rows` is the config's `window_capacity()`; validation keeps the ring within it.
    /// `block_steps` (≥ 1) sets the clusters of a vector session's variance.
    pub fn new(tabular: bool, width: usize, max_rows: u64, block_steps: u64) -> Windows {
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
            block_steps: block_steps.max(1),
            cluster_index: FxHashMap::default(),
            cluster_accs: Vec::new(),
            cluster_phi: Vec::new(),
            free_clusters: Vec::new(),
            phi_nc_sums: Vec::new(),
            pairs: PairCache::default(),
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

    /// The windows as an empirical model (index 0 is R, 1 is O), or None for a vector session
    /// or one with more than `max_pairs` live (key, next state) pairs.
    pub fn model_view(&self, max_pairs: usize) -> Option<ModelView> {
        if !self.tabular || self.next_index.len() > max_pairs {
            return None;
        }
        let keys = self
            .accs
            .iter()
            .map(|a| {
                (a.refs > 0).then_some(ModelKey {
                    key: a.key,
                    n: a.n,
                    sum_r: a.sum_r,
                    sum_rr: a.sum_rr,
                })
            })
            .collect();
        let pairs = self
            .next_accs
            .iter()
            .filter(|p| p.refs > 0)
            .map(|p| ModelPair {
                key_slot: (p.packed >> 32) as u32,
                next: p.packed & 0xffff_ffff,
                c: p.c,
            })
            .collect();
        Some(ModelView { keys, pairs })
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
            + 4 * self.free_nexts.capacity() as u64
            + self.pairs.heap_bytes();
        let clusters = (self.cluster_accs.capacity() * std::mem::size_of::<ClusterAcc>()) as u64
            + map(self.cluster_index.capacity(), 24)
            + 8 * self.cluster_phi.capacity() as u64
            + 4 * self.free_clusters.capacity() as u64
            + 8 * self.phi_nc_sums.capacity() as u64;
        ring + keys + nexts + clusters
    }

    /// An upper bound of [`Self::memory_bytes`] for windows of at most `rows` transitions that
    /// hold at most `keys` keys and (tabular) `pairs` (key, next state) pairs at once: the ring
    /// at `rows` (it never grows past them); a table grown by pushing at the power of two at or
    /// above its largest count (a `Vec` doubles from 4); a hash map at twice the power-of-two
    /// bucket count its largest count needs, 7/8 of them usable (a map with removals may double
    /// once more when deleted entries fill it, and from there rehashes in place); the pair
    /// table at the power of two above twice its pairs (it is at most half full); and for
    /// vector sessions one cluster a transition. A test holds it against worst-case streams.
    pub fn memory_bound(tabular: bool, width: usize, rows: u64, keys: u64, pairs: u64) -> u64 {
        let width = width as u64;
        let grown = |n: u64, bytes: u64| n.max(4).next_power_of_two() * bytes;
        let map = |n: u64, entry: u64| {
            let buckets = 2 * (n.max(1) * 8).div_ceil(7).next_power_of_two().max(4);
            buckets / 8 * 7 * (entry + 1)
        };
        let ring = rows * (8 + 4 + 8) + if tabular { 4 * rows } else { 8 * width * rows };
        // φ sums are extended by 2·width a key: at most twice their largest length.
        let key_tables = grown(keys, std::mem::size_of::<KeyAcc>() as u64)
            + map(keys, 12)
            + grown(keys, 4)
            + 2 * (2 * width * keys) * 8;
        if tabular {
            let pair_entries = (2 * pairs + 2).next_power_of_two().max(64);
            let next_tables = grown(pairs, std::mem::size_of::<NextAcc>() as u64)
                + map(pairs, 12)
                + grown(pairs, 4)
                + pair_entries * std::mem::size_of::<PairEntry>() as u64;
            return ring + key_tables + next_tables;
        }
        let clusters = rows;
        let cluster_tables = grown(clusters, std::mem::size_of::<ClusterAcc>() as u64)
            + map(clusters, 24)
            + 2 * (clusters * width) * 8
            + grown(clusters, 4)
            + 2 * (2 * width * keys) * 8;
        ring + key_tables + cluster_tables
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
                        if !self.tabular {
                            self.phi_nc_sums
                                .extend(std::iter::repeat_n(0.0, 2 * self.width));
                        }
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
                if !self.tabular {
                    self.phi_nc_sums[slot as usize * w..(slot as usize + 1) * w].fill(0.0);
                }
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

    /// The key slot and next-state slot of a tabular transition (`next` < 2^32), each with one
    /// more reference: from the pair cache when the pair is live, else through the two tables.
    #[inline(always)]
    fn intern_pair(&mut self, key: u64, next: u64) -> (u32, u32) {
        match self.pairs.get(key, next) {
            Some((k, nx)) => {
                self.accs[k as usize].refs += 1;
                self.next_accs[nx as usize].refs += 1;
                (k, nx)
            }
            None => self.intern_pair_slow(key, next),
        }
    }

    #[inline(never)]
    fn intern_pair_slow(&mut self, key: u64, next: u64) -> (u32, u32) {
        let k = self.intern_key(key);
        let nx = self.intern_next(k, next);
        self.pairs.insert(key, next, (k, nx));
        (k, nx)
    }

    /// The slots of the leading rows of `keys`/`nexts` whose pairs are in the cache (each with
    /// one more reference), written to the ring's key and next-state columns from row `row` on;
    /// returns how many rows it took. The columns and accumulators are slices here, so the loops
    /// check no column bounds. The slots are found first and referenced in a second loop: one
    /// loop for both had more live pointers than registers and spilled them on every row.
    #[inline(always)]
    fn push_cached_pairs(&mut self, row: usize, keys: &[u64], nexts: &[u64]) -> usize {
        let Some(pairs) = self.pairs.lookup() else {
            return 0;
        };
        let slots = self.keys[row..].iter_mut().zip(&mut self.nexts[row..]);
        let mut taken = 0;
        for ((key_slot, next_slot), (&key, &next)) in slots.zip(keys.iter().zip(nexts)) {
            let Some((k, nx)) = pairs.get(key, next) else {
                break;
            };
            *key_slot = k;
            *next_slot = nx;
            taken += 1;
        }
        let (accs, next_accs) = (&mut self.accs[..], &mut self.next_accs[..]);
        let rows = row..row + taken;
        for (&k, &nx) in self.keys[rows.clone()].iter().zip(&self.nexts[rows]) {
            accs[k as usize].refs += 1;
            next_accs[nx as usize].refs += 1;
        }
        taken
    }

    /// Append a tabular transition (`next` < 2^32, checked by validation).
    pub fn push_tabular(&mut self, step: u64, key: u64, reward: f64, next: u64) {
        let row = self.reserve_row();
        let (k, nx) = self.intern_pair(key, next);
        self.steps[row] = step;
        self.keys[row] = k;
        self.rewards[row] = reward;
        self.nexts[row] = nx;
        self.tail += 1;
    }

    /// Append tabular transitions (equal-length columns), as [`Self::push_tabular`] does one
    /// after the other: the ring grows to the same size (it grows while the rows do not fit,
    /// which is when the pushes one by one would grow it), the rows land in the same places and
    /// take their slots in the same order. Steps and rewards are copied as slices.
    pub fn push_tabular_rows(
        &mut self,
        steps: &[u64],
        keys: &[u64],
        rewards: &[f64],
        nexts: &[u64],
    ) {
        let n = steps.len();
        assert!(keys.len() == n && rewards.len() == n && nexts.len() == n);
        while self.tail - self.head + n as u64 > self.cap {
            self.grow();
        }
        let mut at = 0;
        for range in self.row_ranges(self.tail, n as u64) {
            let m = range.len();
            self.steps[range.clone()].copy_from_slice(&steps[at..at + m]);
            self.rewards[range.clone()].copy_from_slice(&rewards[at..at + m]);
            let (keys, nexts) = (&keys[at..at + m], &nexts[at..at + m]);
            let mut i = 0;
            while i < m {
                i += self.push_cached_pairs(range.start + i, &keys[i..], &nexts[i..]);
                if i < m {
                    let (k, nx) = self.intern_pair_slow(keys[i], nexts[i]);
                    self.keys[range.start + i] = k;
                    self.nexts[range.start + i] = nx;
                    i += 1;
                }
            }
            at += m;
        }
        self.tail += n as u64;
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
            self.cluster_add(row, w);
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
        if !self.tabular {
            self.cluster_remove(row, w);
        }
        let width = self.width;
        let acc = &mut self.accs[k];
        acc.n[w] -= 1;
        acc.release_reward(w, r);
        let base = k * 2 * width + w * width;
        if acc.n[w] == 0 {
            self.phi_sums[base..base + width].fill(0.0);
            if !self.tabular {
                self.phi_nc_sums[base..base + width].fill(0.0);
            }
        } else if !self.tabular {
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

    /// Add ring row `row` to its cluster in window `w`, updating the key's cluster sums with the
    /// exact increments ((n+1)² − n² = 2n + 1, (s + r)² − s² = 2sr + r², …).
    fn cluster_add(&mut self, row: usize, w: usize) {
        let k = self.keys[row];
        let block = self.steps[row] / self.block_steps;
        let width = self.width;
        let c = match self.cluster_index.get(&(k, w as u8, block)) {
            Some(&c) => c,
            None => {
                let c = match self.free_clusters.pop() {
                    Some(c) => c,
                    None => {
                        self.cluster_accs.push(ClusterAcc::default());
                        self.cluster_phi.extend(std::iter::repeat_n(0.0, width));
                        (self.cluster_accs.len() - 1) as u32
                    }
                };
                self.cluster_accs[c as usize] = ClusterAcc::default();
                self.cluster_phi[c as usize * width..(c as usize + 1) * width].fill(0.0);
                self.cluster_index.insert((k, w as u8, block), c);
                self.accs[k as usize].clusters[w] += 1;
                c
            }
        };
        let r = self.rewards[row];
        let cl = &mut self.cluster_accs[c as usize];
        let (n, s) = (cl.n, cl.s_r);
        cl.n += 1;
        cl.s_r += r;
        let acc = &mut self.accs[k as usize];
        acc.nc2[w] += 2 * n + 1;
        acc.sc2[w] += 2.0 * s * r + r * r;
        acc.nc_sc[w] += s + (n + 1) as f64 * r;
        let phi = &self.phi[row * width..(row + 1) * width];
        let sums = &mut self.cluster_phi[c as usize * width..(c as usize + 1) * width];
        let nc = &mut self.phi_nc_sums
            [k as usize * 2 * width + w * width..k as usize * 2 * width + (w + 1) * width];
        let mut d2 = 0.0;
        for ((sc, ncs), &x) in sums.iter_mut().zip(nc.iter_mut()).zip(phi) {
            d2 += 2.0 * *sc * x + x * x;
            *ncs += *sc + (n + 1) as f64 * x;
            *sc += x;
        }
        acc.phi_sc2[w] += d2;
    }

    /// Remove ring row `row` from its cluster in window `w` (the cluster goes when it empties).
    fn cluster_remove(&mut self, row: usize, w: usize) {
        let k = self.keys[row];
        let block = self.steps[row] / self.block_steps;
        let width = self.width;
        let c = self.cluster_index[&(k, w as u8, block)];
        let r = self.rewards[row];
        let cl = &mut self.cluster_accs[c as usize];
        let (n, s) = (cl.n, cl.s_r);
        let (n1, s1) = (n - 1, s - r);
        cl.n = n1;
        cl.s_r = s1;
        let acc = &mut self.accs[k as usize];
        acc.nc2[w] -= 2 * n - 1;
        acc.sc2[w] += s1 * s1 - s * s;
        acc.nc_sc[w] += n1 as f64 * s1 - n as f64 * s;
        let phi = &self.phi[row * width..(row + 1) * width];
        let sums = &mut self.cluster_phi[c as usize * width..(c as usize + 1) * width];
        let nc = &mut self.phi_nc_sums
            [k as usize * 2 * width + w * width..k as usize * 2 * width + (w + 1) * width];
        let mut d2 = 0.0;
        for ((sc, ncs), &x) in sums.iter_mut().zip(nc.iter_mut()).zip(phi) {
            let s1 = *sc - x;
            d2 += s1 * s1 - *sc * *sc;
            *ncs += n1 as f64 * s1 - n as f64 * *sc;
            *sc = s1;
        }
        acc.phi_sc2[w] += d2;
        if n1 == 0 {
            self.cluster_index.remove(&(k, w as u8, block));
            self.free_clusters.push(c);
            acc.clusters[w] -= 1;
        }
    }

    /// Drop the oldest ring entry and release its key (and next-state) slot.
    fn evict_head(&mut self) {
        let row = self.slot(self.head);
        let k = self.keys[row];
        if self.tabular {
            let nx = self.nexts[row];
            release_next(
                &mut self.next_index,
                &mut self.free_nexts,
                &mut self.pairs,
                &self.accs[k as usize],
                &mut self.next_accs[nx as usize],
                nx,
            );
        }
        release_key(
            &mut self.key_index,
            &mut self.free_keys,
            &mut self.accs[k as usize],
            k,
        );
        self.head += 1;
        if self.head - self.base >= self.cap {
            self.base += self.cap;
        }
    }

    /// Move the windows to tick `t`: R = (t−w1, t], O = (t−2·w1, t−w1]. Steps are signed so the
    /// early ticks (t < 2·w1) need no special case.
    pub fn advance(&mut self, t: u64, w1: u64) {
        if self.tabular {
            return self.advance_tabular(t, w1);
        }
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

    /// The ring rows of the `n` entries from sequence number `from`, in order, as two contiguous
    /// row ranges (the second is empty unless the entries wrap past the end of the columns).
    #[inline]
    fn row_ranges(&self, from: u64, n: u64) -> [Range<usize>; 2] {
        let start = self.slot(from);
        let n = n as usize;
        let first = n.min(self.cap as usize - start);
        [start..start + first, 0..n - first]
    }

    /// [`Self::advance`] for a tabular session: the same moves in the same order, through
    /// [`add_tabular`], [`move_tabular_to_old`] and [`remove_tabular`] (and the release of
    /// [`Self::evict_head`], fused into the last pass). Every transition passes through here
    /// three times (into R, R → O, out of O), which made it the largest entry of the ingest
    /// profile (docs/capacity.md, "Ingest hot path"). Each pass walks the ring's columns as
    /// slices ([`visit_rows`]), so a row costs no slot arithmetic and no bounds checks on them.
    fn advance_tabular(&mut self, t: u64, w1: u64) {
        // Into R: the pending transitions with step ≤ t.
        let cols = (
            &self.steps[..],
            &self.keys[..],
            &self.rewards[..],
            &self.nexts[..],
        );
        let ranges = self.row_ranges(self.in_r, self.tail - self.in_r);
        let (accs, next_accs) = (&mut self.accs[..], &mut self.next_accs[..]);
        self.in_r += visit_rows(cols, ranges, t, |k, r, nx| {
            add_tabular::<RECENT>(&mut accs[k], &mut next_accs[nx], r)
        });
        // R → O: step ≤ t − w1 (none while t < w1, as steps are ≥ 0).
        if let Some(limit) = t.checked_sub(w1) {
            let ranges = self.row_ranges(self.in_o, self.in_r - self.in_o);
            let (accs, next_accs) = (&mut self.accs[..], &mut self.next_accs[..]);
            self.in_o += visit_rows(cols, ranges, limit, |k, r, nx| {
                move_tabular_to_old(&mut accs[k], &mut next_accs[nx], r)
            });
        }
        // Out of O and out of the ring: step ≤ t − 2·w1.
        let Some(limit) = w1.checked_mul(2).and_then(|w2| t.checked_sub(w2)) else {
            return;
        };
        let ranges = self.row_ranges(self.head, self.in_o - self.head);
        let (accs, next_accs) = (&mut self.accs[..], &mut self.next_accs[..]);
        let (key_index, free_keys) = (&mut self.key_index, &mut self.free_keys);
        let (next_index, free_nexts) = (&mut self.next_index, &mut self.free_nexts);
        let pairs = &mut self.pairs;
        let evicted = visit_rows(cols, ranges, limit, |k, r, nx| {
            let (acc, nacc) = (&mut accs[k], &mut next_accs[nx]);
            remove_tabular::<OLD>(acc, nacc, r);
            // What `evict_head` does, in its order: the next-state slot, then the key's.
            release_next(next_index, free_nexts, pairs, acc, nacc, nx as u32);
            release_key(key_index, free_keys, acc, k as u32);
        });
        // head − base < cap before and at most cap rows left: one wrap, as `evict_head` does it.
        self.head += evicted;
        if self.head - self.base >= self.cap {
            self.base += self.cap;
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
        if self.tabular {
            // O's rows then R's, each in sequence order: every sum takes its rows in the order
            // of the general loop below, which walks them in one pass.
            let cols = (
                &self.steps[..],
                &self.keys[..],
                &self.rewards[..],
                &self.nexts[..],
            );
            for (w, from, to) in [(OLD, self.head, self.in_o), (RECENT, self.in_o, self.in_r)] {
                let ranges = self.row_ranges(from, to - from);
                let accs = &mut self.accs[..];
                visit_rows(cols, ranges, u64::MAX, |k, r, _| {
                    let acc = &mut accs[k];
                    acc.sum_r[w] += r;
                    acc.sum_rr[w] += r * r;
                });
            }
            return;
        }
        self.phi_nc_sums.fill(0.0);
        self.cluster_phi.fill(0.0);
        for cl in &mut self.cluster_accs {
            cl.s_r = 0.0;
        }
        for acc in &mut self.accs {
            acc.sc2 = [0.0; 2];
            acc.nc_sc = [0.0; 2];
            acc.phi_sc2 = [0.0; 2];
        }
        let width = self.width;
        for seq in self.head..self.in_r {
            let w = if seq < self.in_o { OLD } else { RECENT };
            let row = self.slot(seq);
            let k = self.keys[row] as usize;
            let r = self.rewards[row];
            let acc = &mut self.accs[k];
            acc.sum_r[w] += r;
            acc.sum_rr[w] += r * r;
            let phi = &self.phi[row * width..(row + 1) * width];
            let base = k * 2 * width + w * width;
            let mut norm2 = 0.0;
            for (s, &x) in self.phi_sums[base..base + width].iter_mut().zip(phi) {
                *s += x;
                norm2 += x * x;
            }
            self.accs[k].sum_phi2[w] += norm2;
            let c = self.cluster_index[&(k as u32, w as u8, self.steps[row] / self.block_steps)];
            self.cluster_accs[c as usize].s_r += r;
            for (s, &x) in self.cluster_phi[c as usize * width..(c as usize + 1) * width]
                .iter_mut()
                .zip(phi)
            {
                *s += x;
            }
        }
        // The key totals from the clusters, in a fixed (sorted) order.
        let mut clusters: Vec<_> = self.cluster_index.iter().map(|(&id, &c)| (id, c)).collect();
        clusters.sort_unstable();
        for ((k, w, _), c) in clusters {
            let (k, w, c) = (k as usize, w as usize, c as usize);
            let cl = &self.cluster_accs[c];
            let acc = &mut self.accs[k];
            acc.sc2[w] += cl.s_r * cl.s_r;
            acc.nc_sc[w] += cl.n as f64 * cl.s_r;
            let sums = &self.cluster_phi[c * width..(c + 1) * width];
            let nc =
                &mut self.phi_nc_sums[k * 2 * width + w * width..k * 2 * width + (w + 1) * width];
            let mut s2 = 0.0;
            for (ncs, &x) in nc.iter_mut().zip(sums) {
                s2 += x * x;
                *ncs += cl.n as f64 * x;
            }
            acc.phi_sc2[w] += s2;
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
        // At most one entry per candidate and per live key: no growth on the way.
        let candidates = positions.map_or(self.recent_len(), |ps| ps.len() as u64);
        let mut out = Vec::with_capacity(candidates.min(self.live_keys()) as usize);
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
                // With counts below 2^15 every term is below 2^61 and the sum fits i64, which
                // converts to f64 in one instruction (i128 needs a library call): the same
                // integers, so the same result.
                if nr < 1 << 15 && no < 1 << 15 {
                    let (rr, ro, oo) = (rr as i64, ro as i64, oo as i64);
                    let (nr, no) = (nr as i64, no as i64);
                    let num = rr * (no * no) - 2 * ro * (nr * no) + oo * (nr * nr);
                    return Some(num as f64 / ((nr * nr) as f64 * (no * no) as f64));
                }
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
                if (2..1 << 32).contains(&n) {
                    // n² fits u64 (and Σc² ≤ n²): u128 as below, without its library call.
                    (n * n).saturating_sub(sq) as f64 / (n as f64 * (n - 1) as f64)
                } else if n >= 2 {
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
        let (var_r, var_o) = (
            var(n_r, acc.sum_r[RECENT], acc.sum_rr[RECENT]),
            var(n_o, acc.sum_r[OLD], acc.sum_rr[OLD]),
        );
        let ([vm_r, vm_o], [vmp_r, vmp_o], [dof_r, dof_o]) = if self.tabular {
            let per = |v: f64, n: f64| if n >= 1.0 { v / n } else { 0.0 };
            (
                [per(var_r, n_r), per(var_o, n_o)],
                [per(tr_r, n_r), per(tr_o, n_o)],
                [(n_r - 1.0).max(0.0), (n_o - 1.0).max(0.0)],
            )
        } else {
            let [r, o] = [RECENT, OLD].map(|w| self.clustered_variances(k, w));
            ([r.0, o.0], [r.1, o.1], [r.2, o.2])
        };
        KeyStats {
            key: acc.key,
            n_r,
            n_o,
            mean_r,
            mean_o,
            var_r,
            var_o,
            dp2: dp2.max(0.0),
            tr_r,
            tr_o,
            vm_r,
            vm_o,
            vmp_r,
            vmp_o,
            dof_r,
            dof_o,
        }
    }

    /// Cluster-robust variances of key `k`'s mean reward and mean φ (trace) in window `w`, with
    /// G − 1 degrees of freedom: Σ_c (s_c − n_c·ȳ)² · G/(G − 1) / n², expanded over the running
    /// sums (0, 0, 0 below two clusters).
    fn clustered_variances(&self, k: u32, w: usize) -> (f64, f64, f64) {
        let acc = &self.accs[k as usize];
        let g = acc.clusters[w];
        if g < 2 {
            return (0.0, 0.0, 0.0);
        }
        let n = acc.n[w] as f64;
        let scale = g as f64 / ((g - 1) as f64 * n * n);
        let nc2 = acc.nc2[w] as f64;
        let mean = acc.sum_r[w] / n;
        let vm = (acc.sc2[w] - 2.0 * mean * acc.nc_sc[w] + mean * mean * nc2).max(0.0) * scale;
        let width = self.width;
        let base = k as usize * 2 * width + w * width;
        let sums = &self.phi_sums[base..base + width];
        let nc = &self.phi_nc_sums[base..base + width];
        let (mut cross, mut m2) = (0.0, 0.0);
        for (&s, &x) in sums.iter().zip(nc) {
            let mu = s / n;
            cross += mu * x;
            m2 += mu * mu;
        }
        let vmp = (acc.phi_sc2[w] - 2.0 * cross + m2 * nc2).max(0.0) * scale;
        (vm, vmp, (g - 1) as f64)
    }

    /// The drift of one key between the windows (SPEC §1.3, `drift_estimator`).
    pub fn key_drift(&self, k: u32, debiased: bool) -> KeyDrift {
        self.key_stats(k).drift(debiased)
    }
}

/// Call `f(key slot, reward, next slot)` for the ring rows of `ranges` in order while their step
/// is at most `limit`; returns how many rows it took. The columns are (steps, keys, rewards,
/// next states). Steps never decrease along the ring (validation keeps a stream's steps in
/// order), so those rows are a prefix of the ranges, found by binary search: the loop then
/// reads no step, and zips the other columns as slices, without bounds checks on them.
#[inline(always)]
fn visit_rows(
    (steps, keys, rewards, nexts): (&[u64], &[u32], &[f64], &[u32]),
    ranges: [Range<usize>; 2],
    limit: u64,
    mut f: impl FnMut(usize, f64, usize),
) -> u64 {
    let mut taken = 0;
    for range in ranges {
        let due = steps[range.clone()].partition_point(|&step| step <= limit);
        let rows = range.start..range.start + due;
        let cols = keys[rows.clone()]
            .iter()
            .zip(&rewards[rows.clone()])
            .zip(&nexts[rows]);
        for ((&k, &r), &nx) in cols {
            f(k as usize, r, nx as usize);
        }
        taken += due as u64;
        if due < range.len() {
            break;
        }
    }
    taken
}

/// One reference less to next-state slot `nx` of key `acc`; the slot is freed (and its pair
/// leaves the pair table) when it was the last.
#[inline(always)]
fn release_next(
    next_index: &mut FxHashMap<u64, u32>,
    free_nexts: &mut Vec<u32>,
    pairs: &mut PairCache,
    acc: &KeyAcc,
    nacc: &mut NextAcc,
    nx: u32,
) {
    nacc.refs -= 1;
    if nacc.refs == 0 {
        next_index.remove(&nacc.packed);
        free_nexts.push(nx);
        pairs.remove(acc.key, nacc.packed & 0xffff_ffff);
    }
}

/// One reference less to key slot `k`; the slot is freed when it was the last.
#[inline(always)]
fn release_key(
    key_index: &mut FxHashMap<u64, u32>,
    free_keys: &mut Vec<u32>,
    acc: &mut KeyAcc,
    k: u32,
) {
    acc.refs -= 1;
    if acc.refs == 0 {
        key_index.remove(&acc.key);
        free_keys.push(k);
    }
}

/// [`Windows::add`] of a tabular row (reward `r`, its key's and its next state's accumulators)
/// to window `W`: the same integer and floating-point operations in the same order, without the
/// φ and cluster branches and with the window fixed at compile time.
#[inline(always)]
fn add_tabular<const W: usize>(acc: &mut KeyAcc, nx: &mut NextAcc, r: f64) {
    let old = nx.c[W];
    nx.c[W] += 1;
    let other = nx.c[1 - W];
    acc.s2[2 * W] += 2 * old + 1;
    acc.s2[1] += other;
    acc.n[W] += 1;
    acc.sum_r[W] += r;
    acc.sum_rr[W] += r * r;
}

/// [`remove_tabular`] from R then [`add_tabular`] to O of a tabular row, fused: the same integer
/// results and the same floating-point operations on each sum, with the row's accumulators
/// looked up once instead of twice.
#[inline(always)]
fn move_tabular_to_old(acc: &mut KeyAcc, nx: &mut NextAcc, r: f64) {
    let [c_r, c_o] = nx.c;
    nx.c = [c_r - 1, c_o + 1];
    // Out of R (the other count is c_o), then into O (the other count is now c_r − 1).
    // Σc_R·c_O ≥ c_R·c_O ≥ c_o while the row is in R, so the subtraction cannot wrap.
    acc.s2[0] -= 2 * c_r - 1;
    acc.s2[1] = acc.s2[1] - c_o + (c_r - 1);
    acc.s2[2] += 2 * c_o + 1;
    acc.n[RECENT] -= 1;
    acc.release_reward(RECENT, r);
    acc.n[OLD] += 1;
    acc.sum_r[OLD] += r;
    acc.sum_rr[OLD] += r * r;
}

/// [`Windows::remove`] of a tabular row from window `W` (see [`add_tabular`]); a window that
/// empties has its sums reset to 0.
#[inline(always)]
fn remove_tabular<const W: usize>(acc: &mut KeyAcc, nx: &mut NextAcc, r: f64) {
    let old = nx.c[W];
    nx.c[W] -= 1;
    let other = nx.c[1 - W];
    acc.s2[2 * W] -= 2 * old - 1;
    acc.s2[1] -= other;
    acc.n[W] -= 1;
    acc.release_reward(W, r);
}

impl KeyStats {
    /// The key's drift between the windows as the `drift_estimator` reads it.
    pub fn drift(&self, debiased: bool) -> KeyDrift {
        let st = self;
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
    use std::collections::BTreeMap;

    use super::*;

    #[test]
    fn windows_split_steps_into_recent_old_and_pending() {
        let mut w = Windows::new(true, 0, 1 << 20, 1);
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
        let mut w = Windows::new(true, 0, 1 << 20, 1);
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

    /// The generic moves of [`Windows::advance`], which tabular sessions no longer take.
    fn advance_generic(w: &mut Windows, t: u64, w1: u64) {
        let (t, w1) = (t as i128, w1 as i128);
        while w.in_r < w.tail && w.steps[w.slot(w.in_r)] as i128 <= t {
            w.add(w.in_r, RECENT);
            w.in_r += 1;
        }
        while w.in_o < w.in_r && w.steps[w.slot(w.in_o)] as i128 <= t - w1 {
            w.remove(w.in_o, RECENT);
            w.add(w.in_o, OLD);
            w.in_o += 1;
        }
        while w.head < w.in_o && w.steps[w.slot(w.head)] as i128 <= t - 2 * w1 {
            w.remove(w.head, OLD);
            w.evict_head();
        }
    }

    /// The one-pass recomputation of a tabular session's floating sums, which
    /// [`Windows::recompute_float_sums`] no longer takes (it walks O, then R).
    fn recompute_generic(w: &mut Windows) {
        for acc in &mut w.accs {
            acc.sum_r = [0.0; 2];
            acc.sum_rr = [0.0; 2];
            acc.sum_phi2 = [0.0; 2];
        }
        for seq in w.head..w.in_r {
            let win = if seq < w.in_o { OLD } else { RECENT };
            let row = w.slot(seq);
            let r = w.rewards[row];
            let acc = &mut w.accs[w.keys[row] as usize];
            acc.sum_r[win] += r;
            acc.sum_rr[win] += r * r;
        }
    }

    #[test]
    fn tabular_key_stats_take_the_i128_formulas_bit_for_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut w = Windows::new(true, 0, 1 << 20, 1);
        for step in 1..=20_000u64 {
            let key = rng.random_range(0..40u64);
            let next = rng.random_range(0..(1 + key % 9));
            w.push_tabular(step, key, 0.0, next);
        }
        w.advance(20_000, 8_000);
        let mut checked = 0;
        for (&key, &k) in &w.key_index {
            let acc = &w.accs[k as usize];
            let [rr, ro, oo] = acc.s2.map(|v| v as i128);
            let [nr, no] = acc.n.map(|v| v as i128);
            let st = w.key_stats(k);
            if nr > 0 && no > 0 {
                let num = rr * (no * no) - 2 * ro * (nr * no) + oo * (nr * nr);
                let dp2 = num as f64 / ((nr * nr) as f64 * (no * no) as f64);
                assert_eq!(st.dp2.to_bits(), dp2.to_bits(), "key {key}");
                checked += 1;
            }
            let tr = |n: i128, sq: i128| (n * n - sq) as f64 / (n as f64 * (n - 1) as f64);
            if nr >= 2 {
                assert_eq!(st.tr_r.to_bits(), tr(nr, rr).to_bits(), "key {key}");
            }
            if no >= 2 {
                assert_eq!(st.tr_o.to_bits(), tr(no, oo).to_bits(), "key {key}");
            }
        }
        assert!(checked >= 30, "{checked} keys in both windows");
    }

    #[test]
    fn the_tabular_advance_leaves_the_same_bits_as_the_generic_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (mut fast, mut generic) = (
            Windows::new(true, 0, 1 << 20, 1),
            Windows::new(true, 0, 1 << 20, 1),
        );
        let mut step = 0u64;
        for tick in 1..=60u64 {
            // Bursts and gaps, so keys and windows empty and refill.
            let rows = rng.random_range(0..400u64);
            for _ in 0..rows {
                step += rng.random_range(0..2u64);
                let (key, next) = (rng.random_range(0..30u64), rng.random_range(0..6u64));
                let r = rng.random_range(-1.0..1.0f64);
                fast.push_tabular(step, key, r, next);
                generic.push_tabular(step, key, r, next);
            }
            let t = step.max(tick * 50);
            fast.advance(t, 120);
            advance_generic(&mut generic, t, 120);
            if tick % 5 == 0 {
                fast.recompute_float_sums();
                recompute_generic(&mut generic);
            }
            step = t;
            assert_eq!(fast, generic, "tick {tick}");
            assert_pairs_match_the_tables(&fast);
            for (a, b) in fast.accs.iter().zip(&generic.accs) {
                assert_eq!(a.sum_r.map(f64::to_bits), b.sum_r.map(f64::to_bits));
                assert_eq!(a.sum_rr.map(f64::to_bits), b.sum_rr.map(f64::to_bits));
            }
        }
        assert!(fast.live_keys() > 0);
    }

    /// Every entry of the pair cache names the slots that `key_index` and `next_index` give.
    fn assert_pairs_match_the_tables(w: &Windows) {
        let live = w.pairs.entries.iter().filter(|e| e.tag != 0);
        assert_eq!(live.clone().count(), w.pairs.len);
        for &PairEntry { key, tag, slots } in live {
            let (next, (k, nx)) = (tag - 1, slots);
            assert_eq!(w.pairs.get(key, next), Some(slots), "key {key} next {next}");
            assert_eq!(w.key_index.get(&key), Some(&k), "key {key}");
            let packed = ((k as u64) << 32) | next;
            assert_eq!(
                w.next_index.get(&packed),
                Some(&nx),
                "key {key} next {next}"
            );
        }
    }

    /// The pair table against a plain map, through inserts and removals that make long
    /// clusters (and wrap around the end of the entries) and through growth.
    #[test]
    fn the_pair_table_agrees_with_a_map() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut table = PairCache::default();
        let mut model = std::collections::HashMap::new();
        for round in 0..20_000u32 {
            let (key, next) = (rng.random_range(0..60u64) << 32, rng.random_range(0..12u64));
            let present = model.contains_key(&(key, next));
            if present {
                if rng.random_bool(0.6) {
                    table.remove(key, next);
                    model.remove(&(key, next));
                }
            } else if rng.random_bool(0.5) {
                table.insert(key, next, (round, round + 1));
                model.insert((key, next), (round, round + 1));
            } else {
                table.remove(key, next);
            }
            if round % 97 == 0 {
                assert_eq!(table.len, model.len());
                for key in 0..60u64 {
                    for next in 0..12u64 {
                        let key = key << 32;
                        assert_eq!(table.get(key, next), model.get(&(key, next)).copied());
                    }
                }
            }
        }
        assert!(table.len > 100);
    }

    /// A session image restored mid-stream (its pair cache empty) goes on exactly as the live
    /// windows do: the same slots, accumulators and bits, and the same image.
    #[test]
    fn restored_windows_go_on_as_the_live_ones_with_an_empty_pair_cache() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut live = Windows::new(true, 0, 1 << 20, 1);
        let mut restored: Option<Windows> = None;
        let mut step = 0u64;
        for tick in 1..=80u64 {
            let rows = rng.random_range(0..300u64);
            for _ in 0..rows {
                step += rng.random_range(0..2u64);
                let (key, next) = (rng.random_range(0..25u64), rng.random_range(0..5u64));
                let r = rng.random_range(-1.0..1.0f64);
                live.push_tabular(step, key, r, next);
                if let Some(w) = restored.as_mut() {
                    w.push_tabular(step, key, r, next);
                }
            }
            let t = step.max(tick * 40);
            live.advance(t, 100);
            if tick % 7 == 0 {
                live.recompute_float_sums();
            }
            if let Some(w) = restored.as_mut() {
                w.advance(t, 100);
                if tick % 7 == 0 {
                    w.recompute_float_sums();
                }
            }
            step = t;
            if tick == 30 {
                let mut image = Vec::new();
                ciborium::into_writer(&live, &mut image).unwrap();
                let back: Windows = ciborium::from_reader(&image[..]).unwrap();
                assert_eq!(back.pairs.len, 0);
                restored = Some(back);
            }
            assert_pairs_match_the_tables(&live);
            if let Some(w) = &restored {
                assert_pairs_match_the_tables(w);
                assert_eq!(w, &live, "tick {tick}");
                let (mut a, mut b) = (Vec::new(), Vec::new());
                ciborium::into_writer(w, &mut a).unwrap();
                ciborium::into_writer(&live, &mut b).unwrap();
                assert_eq!(a, b, "tick {tick}");
            }
        }
        assert!(live.live_keys() > 0 && live.pairs.len > 0);
    }

    /// Runs appended with `push_tabular_rows` leave the ring exactly as row-by-row appends do:
    /// the same growth (from the first 1,024 rows up to a capacity that is not a power of two),
    /// wrap-around, slots and accumulators.
    #[test]
    fn appending_runs_is_appending_rows_one_by_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (mut rows, mut runs) = (
            Windows::new(true, 0, 3_000, 1),
            Windows::new(true, 0, 3_000, 1),
        );
        let mut step = 0u64;
        for tick in 1..=120u64 {
            let n = rng.random_range(0..900usize);
            let mut cols = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for _ in 0..n {
                step += rng.random_range(0..2u64);
                cols.0.push(step);
                cols.1.push(rng.random_range(0..40u64));
                cols.2.push(rng.random_range(-1.0..1.0f64));
                cols.3.push(rng.random_range(0..7u64));
            }
            for i in 0..n {
                rows.push_tabular(cols.0[i], cols.1[i], cols.2[i], cols.3[i]);
            }
            runs.push_tabular_rows(&cols.0, &cols.1, &cols.2, &cols.3);
            assert_eq!(rows, runs, "tick {tick}");
            let t = step.max(tick * 200);
            rows.advance(t, 500);
            runs.advance(t, 500);
            step = t;
            assert_eq!(rows, runs, "tick {tick}");
            assert_pairs_match_the_tables(&runs);
        }
        assert!(runs.cap > 1024 && runs.base > 0);
    }

    #[test]
    fn keys_are_released_when_their_last_transition_leaves() {
        let mut w = Windows::new(true, 0, 1 << 20, 1);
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
        let mut w = Windows::new(true, 0, 25, 1);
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
        let mut w = Windows::new(false, 2, 1 << 20, 1);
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
        let mut w = Windows::new(false, 3, 1 << 20, 1);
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

    /// The cluster-robust moments of a vector session against a direct computation from the
    /// rows, after the windows slid and again after the floating sums were recomputed.
    #[test]
    fn vector_cluster_variances_match_a_direct_computation() {
        let mut seed: u64 = 12345;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let (block, w1) = (5, 60);
        let mut w = Windows::new(false, 2, 1 << 20, block);
        let mut rows = Vec::new();
        for step in 1..=300u64 {
            // Runs of the same key, so that clusters hold several rows.
            let key = (step / 3) % 3;
            let (r, phi) = (rnd() * 2.0 - 0.5, [rnd(), 3.0 * rnd()]);
            w.push_vector(step, key, r, &phi);
            rows.push((step, key, r, phi));
            if step % 20 == 0 {
                w.advance(step, w1);
            }
        }
        let check = |w: &Windows| {
            let t = 300;
            for (&key, &slot) in &w.key_index {
                let st = w.key_stats(slot);
                for (lo, hi, vm, vmp, dof) in [
                    (t - w1, t, st.vm_r, st.vmp_r, st.dof_r),
                    (t - 2 * w1, t - w1, st.vm_o, st.vmp_o, st.dof_o),
                ] {
                    let mine: Vec<_> = rows
                        .iter()
                        .filter(|x| x.1 == key && x.0 > lo && x.0 <= hi)
                        .collect();
                    let n = mine.len() as f64;
                    let mean = mine.iter().map(|x| x.2).sum::<f64>() / n;
                    let mu = [0, 1].map(|i| mine.iter().map(|x| x.3[i]).sum::<f64>() / n);
                    let mut blocks: BTreeMap<u64, (f64, [f64; 2])> = BTreeMap::new();
                    for x in &mine {
                        let e = blocks.entry(x.0 / block).or_default();
                        e.0 += x.2 - mean;
                        e.1[0] += x.3[0] - mu[0];
                        e.1[1] += x.3[1] - mu[1];
                    }
                    let g = blocks.len() as f64;
                    let scale = g / ((g - 1.0) * n * n);
                    let want_vm = blocks.values().map(|b| b.0 * b.0).sum::<f64>() * scale;
                    let want_vmp = blocks
                        .values()
                        .map(|b| b.1[0] * b.1[0] + b.1[1] * b.1[1])
                        .sum::<f64>()
                        * scale;
                    assert_eq!(dof, g - 1.0, "key {key}");
                    assert!(
                        (vm - want_vm).abs() <= 1e-12 * (1.0 + want_vm),
                        "{vm} {want_vm}"
                    );
                    assert!((vmp - want_vmp).abs() <= 1e-12 * (1.0 + want_vmp));
                }
            }
        };
        check(&w);
        w.recompute_float_sums();
        check(&w);
    }
}
