//! Keys and next-state features of vector sessions (SPEC §1.2): the grid and simhash
//! quantisers that turn a state (and a continuous action) into a discrete key, and the fixed
//! seeded random-feature map φ(x) = tanh(W x + b).
//!
//! Everything here is a pure function of the config (and its `seed`), so the same stream gives
//! the same keys and features in every session with the same config. The quantisers are public
//! so a trainer (or a test) can compute the key the service would make and send it explicitly.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::online::config::{Features, Keying, PhiMap, VectorFeatures};

/// Streams of the seeded generators, so the quantiser and the feature map draw independently.
const STREAM_STATE_PROJ: u64 = 0x5157_0001;
const STREAM_ACTION_PROJ: u64 = 0x5157_0002;
const STREAM_RANDOM_FEATURES: u64 = 0x5157_0003;

/// A 64-bit finaliser (splitmix64): spreads cell coordinates into well-mixed key bits.
#[inline]
pub fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// The key of a (state key, action id) pair: used for every vector session that has an action.
#[inline]
pub fn combine_key(state_key: u64, action_id: u64) -> u64 {
    mix64(state_key ^ mix64(action_id).rotate_left(29))
}

fn gaussian_matrix(rows: usize, cols: usize, seed: u64, stream: u64, scale: f64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    (0..rows * cols)
        .map(|_| scale * rng.sample::<f64, _>(StandardNormal))
        .collect()
}

/// A quantiser for one vector length (state or action).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub enum Quantiser {
    Grid {
        cell_width: f64,
    },
    Simhash {
        bits: u32,
        dim: usize,
        projections: Vec<f64>,
    },
}

impl Quantiser {
    fn new(keying: Keying, dim: usize, seed: u64, stream: u64) -> Quantiser {
        match keying {
            Keying::Grid(cell_width) => Quantiser::Grid { cell_width },
            Keying::Simhash(bits) => Quantiser::Simhash {
                bits,
                dim,
                projections: gaussian_matrix(bits as usize, dim, seed, stream, 1.0),
            },
        }
    }

    /// The cell of `x`: ⌊x_i / w⌋ folded into 64 bits, or the simhash sign pattern.
    pub fn key(&self, x: &[f64]) -> u64 {
        match self {
            Quantiser::Grid { cell_width } => {
                let mut h = 0x243F_6A88_85A3_08D3u64 ^ x.len() as u64;
                for &xi in x {
                    // `as` saturates, so a huge coordinate lands in an extreme cell, never UB.
                    let cell = (xi / cell_width).floor() as i64;
                    h = mix64(h ^ cell as u64);
                }
                h
            }
            Quantiser::Simhash {
                bits,
                dim,
                projections,
            } => {
                let mut key = 0u64;
                for b in 0..*bits as usize {
                    let row = &projections[b * dim..(b + 1) * dim];
                    let dot: f64 = row.iter().zip(x).map(|(w, v)| w * v).sum();
                    if dot >= 0.0 {
                        key |= 1 << b;
                    }
                }
                key
            }
        }
    }
}

/// The fixed map φ(x) = tanh(W x + b) with W_ij ~ N(0, 1/dim), b_i ~ U(−π, π).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RandomFeatures {
    pub input_dim: usize,
    pub output_dim: usize,
    weights: Vec<f64>,
    bias: Vec<f64>,
}

impl RandomFeatures {
    pub fn new(input_dim: usize, output_dim: usize, seed: u64) -> RandomFeatures {
        let weights = gaussian_matrix(
            output_dim,
            input_dim,
            seed,
            STREAM_RANDOM_FEATURES,
            1.0 / (input_dim as f64).sqrt(),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(STREAM_RANDOM_FEATURES + 1);
        let bias = (0..output_dim)
            .map(|_| rng.random_range(-std::f64::consts::PI..std::f64::consts::PI))
            .collect();
        RandomFeatures {
            input_dim,
            output_dim,
            weights,
            bias,
        }
    }

    /// Write φ(x) into `out` (length `output_dim`).
    pub fn apply(&self, x: &[f64], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate() {
            let row = &self.weights[i * self.input_dim..(i + 1) * self.input_dim];
            let z: f64 = row.iter().zip(x).map(|(w, v)| w * v).sum::<f64>() + self.bias[i];
            *o = z.tanh();
        }
    }

    pub fn bytes(&self) -> u64 {
        8 * (self.weights.len() + self.bias.len()) as u64
    }
}

/// Everything a vector session derives from its config once: quantisers and feature map.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct VectorEncoder {
    pub spec: VectorFeatures,
    pub state: Option<Quantiser>,
    pub action: Option<Quantiser>,
    pub phi_map: Option<RandomFeatures>,
}

impl VectorEncoder {
    pub fn new(spec: &VectorFeatures, seed: u64) -> VectorEncoder {
        let state = spec
            .keying
            .map(|k| Quantiser::new(k, spec.state_dim(), seed, STREAM_STATE_PROJ));
        let action = match (spec.keying, spec.action_dim) {
            (Some(k), Some(d)) => Some(Quantiser::new(k, d, seed, STREAM_ACTION_PROJ)),
            _ => None,
        };
        let phi_map = spec
            .phi_map
            .map(|PhiMap::RandomFeatures(m)| RandomFeatures::new(spec.dim, m, seed));
        VectorEncoder {
            spec: spec.clone(),
            state,
            action,
            phi_map,
        }
    }

    /// The key the service makes for a state vector (before combining with the action).
    pub fn state_key(&self, state: &[f64]) -> Option<u64> {
        self.state.as_ref().map(|q| q.key(state))
    }

    /// The id of a continuous action vector.
    pub fn action_key(&self, action: &[f64]) -> Option<u64> {
        self.action.as_ref().map(|q| q.key(action))
    }

    pub fn bytes(&self) -> u64 {
        let q = |q: &Option<Quantiser>| match q {
            Some(Quantiser::Simhash { projections, .. }) => 8 * projections.len() as u64,
            _ => 0,
        };
        q(&self.state) + q(&self.action) + self.phi_map.as_ref().map_or(0, |m| m.bytes())
    }
}

/// The encoder of a session's features, if it is a vector session.
pub fn encoder_for(features: &Features, seed: u64) -> Option<VectorEncoder> {
    match features {
        Features::Tabular(_) => None,
        Features::Vector(v) => Some(VectorEncoder::new(v, seed)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_keys_agree_inside_a_cell_and_differ_across_cells() {
        let q = Quantiser::Grid { cell_width: 0.5 };
        assert_eq!(q.key(&[0.1, 0.2]), q.key(&[0.4, 0.49]));
        assert_ne!(q.key(&[0.1, 0.2]), q.key(&[0.6, 0.2]));
        assert_ne!(q.key(&[-0.1, 0.2]), q.key(&[0.1, 0.2]));
    }

    #[test]
    fn simhash_keys_use_only_the_requested_bits_and_respect_scale() {
        let q = Quantiser::new(Keying::Simhash(6), 3, 7, STREAM_STATE_PROJ);
        let k = q.key(&[1.0, -2.0, 0.5]);
        assert!(k < 64);
        // A sign pattern does not change when the vector is scaled by a positive factor.
        assert_eq!(k, q.key(&[3.0, -6.0, 1.5]));
        // Opposite vectors flip every bit whose projection is non-zero.
        assert_eq!(k ^ q.key(&[-1.0, 2.0, -0.5]), 63);
    }

    #[test]
    fn random_features_are_seeded_bounded_and_deterministic() {
        let a = RandomFeatures::new(4, 8, 1);
        let b = RandomFeatures::new(4, 8, 1);
        let c = RandomFeatures::new(4, 8, 2);
        let x = [0.3, -1.0, 2.0, 0.0];
        let (mut ya, mut yb, mut yc) = ([0.0; 8], [0.0; 8], [0.0; 8]);
        a.apply(&x, &mut ya);
        b.apply(&x, &mut yb);
        c.apply(&x, &mut yc);
        assert_eq!(ya, yb);
        assert_ne!(ya, yc);
        assert!(ya.iter().all(|v| v.abs() < 1.0));
        // Check one coordinate by hand against its definition.
        let z: f64 = (0..4).map(|j| a.weights[j] * x[j]).sum::<f64>() + a.bias[0];
        assert_eq!(ya[0], z.tanh());
    }
}
