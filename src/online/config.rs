//! Session configuration (SPEC §1.1): the optional input a trainer sends, the preset that fills
//! it, and the resolved, validated config a session runs with.
//!
//! CONTRACT (skeleton): the online-core owner completes every field of SPEC §1.1 here.

use serde::{Deserialize, Serialize};

/// What a trainer sends at session creation: every field optional (SPEC §1.1).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SessionConfigInput {
    pub w1: Option<u64>,
    pub w2: Option<u64>,
    pub h: Option<u64>,
    // … every other field of SPEC §1.1, all `Option`.
}

/// The resolved config: defaults and preset applied, validated.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct SessionConfig {
    pub w1: u64,
    pub w2: u64,
    pub h: u64,
    // … every field of SPEC §1.1, resolved.
}

impl SessionConfig {
    /// Apply the preset, then explicit fields, then validate (naming the field on failure).
    pub fn resolve(input: &SessionConfigInput) -> crate::online::Result<Self> {
        let _ = input;
        todo!("online core")
    }

    /// Estimated bytes of state this session can hold at full windows, for the per-session cap.
    pub fn memory_estimate_bytes(&self) -> u64 {
        todo!("online core")
    }
}
