//! Certificate benchmarks (criterion, short measurement times: the machine is shared).
//! - ring n = 20, K = 101, full certificate with refinement (default refine 16);
//! - dense S = 1000, A = 4, 11 knots, grid 8 (81 points), default refine for that size;
//! - sparse ring-structured S = 20,000, 10 non-zeros per row, 5 knots.
//!
//! `cargo bench --bench certify` (add a filter such as `dense` to run one).

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use htsched::certify::testing::{random_dense_path, random_sparse_ring_path};
use htsched::certify::{certify, ring_example, NoProgress, RingRegime};

fn ring(c: &mut Criterion) {
    let mut g = c.benchmark_group("certify");
    g.measurement_time(Duration::from_secs(3)).sample_size(10);
    for (name, regime) in [
        ("ring_length_n20_k101", RingRegime::Length),
        ("ring_curvature_n20_k101", RingRegime::Curvature),
        ("ring_kink_n20_k101", RingRegime::Kink),
    ] {
        let p = ring_example(regime, 20, 101).expect("ring");
        g.bench_function(name, |b| b.iter(|| certify(&p, &NoProgress).unwrap()));
    }
    g.finish();
}

fn dense(c: &mut Criterion) {
    let p = random_dense_path(1, 1000, 4, 11);
    let mut g = c.benchmark_group("certify");
    g.measurement_time(Duration::from_secs(3)).sample_size(10);
    g.bench_function("dense_s1000_a4_k11_grid8", |b| {
        b.iter(|| certify(&p, &NoProgress).unwrap())
    });
    g.finish();
}

fn sparse(c: &mut Criterion) {
    let p = random_sparse_ring_path(1, 20_000, 10, 5);
    let mut g = c.benchmark_group("certify");
    g.measurement_time(Duration::from_secs(3)).sample_size(10);
    g.bench_function("sparse_s20000_nnz10_k5", |b| {
        b.iter(|| certify(&p, &NoProgress).unwrap())
    });
    g.finish();
}

criterion_group!(benches, ring, dense, sparse);
criterion_main!(benches);
