//! Fuzz target `certificate_path`: see `htsched::fuzzing::certificate_path`, which the replay of kept inputs
//! (`tests/fuzz_regressions.rs`) runs too.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = htsched::fuzzing::certificate_path(data);
});
