//! Times one certificate of a benchmark path and prints its metadata and summary, and on
//! standard error the engine's estimate of its size (what a server checks against its
//! `certify.max_*` limits; compare `bytes` with the peak RSS of `/usr/bin/time -v`):
//! `cargo run --release --example time_certify -- dense SEED S A KNOTS [refine [grid]]`
//! `cargo run --release --example time_certify -- sparse SEED S NNZ KNOTS [refine [grid]]`
//! faer uses every core unless `FAER_THREADS` says otherwise (1 is the server's default).

use htsched::certify::testing::{random_dense_path, random_sparse_ring_path};
use htsched::certify::{assess, certify, NoProgress};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let num = |i: usize| -> u64 {
        args.get(i)
            .and_then(|s| s.parse().ok())
            .expect("usage: time_certify dense|sparse SEED S A|NNZ KNOTS [refine]")
    };
    let mut path = match args.first().map(String::as_str) {
        Some("dense") => {
            random_dense_path(num(1), num(2) as usize, num(3) as usize, num(4) as usize)
        }
        Some("sparse") => {
            random_sparse_ring_path(num(1), num(2) as usize, num(3) as usize, num(4) as usize)
        }
        _ => panic!("usage: time_certify dense|sparse SEED S A|NNZ KNOTS [refine]"),
    };
    if let Some(r) = args.get(5) {
        path.options.refine = Some(r.parse().expect("refine"));
    }
    if let Some(g) = args.get(6) {
        path.options.grid = Some(g.parse().expect("grid"));
    }
    let estimate = assess(&path).expect("a valid path");
    eprintln!(
        "estimate: {} points, {} solves, work {}, {:.1} MiB, cost {:.2e}",
        estimate.points,
        estimate.solves,
        estimate.work,
        estimate.bytes as f64 / (1 << 20) as f64,
        estimate.cost
    );
    if let Some(n) = std::env::var("FAER_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        faer::set_global_parallelism(match n {
            0 | 1 => faer::Par::Seq,
            n => faer::Par::rayon(n),
        });
    }
    let t = std::time::Instant::now();
    let c = certify(&path, &NoProgress).expect("certificate");
    eprintln!("wall {:.3} s", t.elapsed().as_secs_f64());
    println!("{}", serde_json::to_string_pretty(&c.meta).unwrap());
    println!("{}", serde_json::to_string_pretty(&c.summary).unwrap());
    println!("findings: {:?}", c.findings);
}
