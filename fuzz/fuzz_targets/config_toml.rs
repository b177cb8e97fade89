//! Fuzz target `config_toml`: see `htsched::fuzzing::config_toml`, which the replay of kept inputs
//! (`tests/fuzz_regressions.rs`) runs too.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = htsched::fuzzing::config_toml(data);
});
