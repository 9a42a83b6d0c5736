//! Projecting a 150-step episode and comparing traces, at the sizes LLARVA uses.
#![allow(clippy::unwrap_used)]
// `criterion_group!` defines an undocumented public function.
#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use llarva_trace::{episode_traces, metrics, Camera, Trace};
use ndarray::Array2;

fn episode(steps: usize, wobble: f64) -> Vec<[f64; 3]> {
    (0..steps)
        .map(|i| {
            let s = i as f64 / (steps - 1) as f64;
            [
                0.35 + 0.2 * s,
                -0.2 + 0.35 * s + wobble * (9.0 * s).sin(),
                1.1 - 0.3 * (std::f64::consts::PI * s).sin(),
            ]
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let cam = Camera::look_at(
        [1.3, 0.0, 1.6],
        [0.3, 0.0, 0.8],
        [0.0, 0.0, 1.0],
        45.0,
        128,
        128,
    )
    .unwrap();
    let positions = episode(150, 0.0);
    let array = Array2::from_shape_fn((150, 3), |(i, j)| positions[i][j]);
    let gt = Trace::from_positions(&cam, &positions).unwrap();
    let pred = Trace::from_positions(&cam, &episode(150, 0.02)).unwrap();
    let gt30 = gt.subsample_release(30).unwrap();
    let pred30 = pred.subsample_release(30).unwrap();

    c.bench_function("project 150 steps (Trace::from_positions)", |b| {
        b.iter(|| Trace::from_positions(&cam, black_box(&positions)).unwrap())
    });
    c.bench_function("project_many 150x3", |b| {
        b.iter(|| cam.project_many(black_box(array.view())).unwrap())
    });
    c.bench_function("episode_traces 150 steps, k=30", |b| {
        b.iter(|| episode_traces(&cam, black_box(array.view()), 30).unwrap())
    });
    c.bench_function("resample_arc_length 150 -> 30", |b| {
        b.iter(|| black_box(&gt).resample_arc_length(30).unwrap())
    });
    c.bench_function("metrics 150 vs 150 (ADE+FDE+Frechet+DTW)", |b| {
        b.iter(|| metrics::TraceMetrics::compute(black_box(&pred), black_box(&gt)).unwrap())
    });
    c.bench_function("metrics 30 vs 30 (ADE+FDE+Frechet+DTW)", |b| {
        b.iter(|| metrics::TraceMetrics::compute(black_box(&pred30), black_box(&gt30)).unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
