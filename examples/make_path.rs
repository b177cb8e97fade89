//! Dumps one of the deterministic benchmark paths as JSON on standard output, so the numpy/scipy
//! reference script solves exactly the same MDPs:
//! `cargo run --release --example make_path -- dense SEED S A KNOTS > p.json`
//! `cargo run --release --example make_path -- sparse SEED S NNZ KNOTS > p.json`
//! An optional sixth argument sets `options.refine`. With `--binary` the path is written as a
//! binary path (`certify::binary`, docs/certificates.md) instead of JSON.

use htsched::certify::testing::{random_dense_path, random_sparse_ring_path};

fn main() {
    let all: Vec<String> = std::env::args().skip(1).collect();
    let binary = all.iter().any(|a| a == "--binary");
    let args: Vec<String> = all.into_iter().filter(|a| a != "--binary").collect();
    let num = |i: usize| -> u64 {
        args.get(i)
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("usage: make_path dense|sparse SEED S A|NNZ KNOTS"))
    };
    let mut path = match args.first().map(String::as_str) {
        Some("dense") => {
            random_dense_path(num(1), num(2) as usize, num(3) as usize, num(4) as usize)
        }
        Some("sparse") => {
            random_sparse_ring_path(num(1), num(2) as usize, num(3) as usize, num(4) as usize)
        }
        _ => panic!("usage: make_path dense|sparse SEED S A|NNZ KNOTS"),
    };
    if let Some(r) = args.get(5) {
        path.options.refine = Some(r.parse().expect("refine must be a positive integer"));
    }
    if binary {
        use std::io::Write;
        let bytes = htsched::certify::binary::to_binary(&path).expect("a rectangular path");
        std::io::stdout()
            .lock()
            .write_all(&bytes)
            .expect("write the binary path");
    } else {
        serde_json::to_writer(std::io::stdout().lock(), &path).expect("write JSON");
    }
}
