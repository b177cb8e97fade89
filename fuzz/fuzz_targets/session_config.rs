//! Fuzz target `session_config`: see `htsched::fuzzing::session_config`, which the replay of kept inputs
//! (`tests/fuzz_regressions.rs`) runs too.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = htsched::fuzzing::session_config(data);
});
